"""Procedural multi-agent indoor RGB-D scenes with exact ground truth.

A scene (`build_scene`) is a triangle mesh of walls, floors, ceilings and
furniture (boxes, tables, chairs, shelves, cabinets, sofas, cylinders,
lamps, spheres, pictures), each surface with a procedural texture: a sum of
sinusoids of the world position (multi-frequency noise, stripes, checkers),
band-limited per hit point by the pixel footprint so nothing aliases at low
resolution. Shading is Lambert from point lights near the ceiling plus
ambient, view-independent, so brightness constancy holds.

Scenes carry a *tour*: a smooth path of camera poses through free space
(kept clear of furniture), parametrised by "effort" (one unit = 1.5 cm of
travel or 1.5 degrees of rotation, whichever is larger). Every agent sweeps
its own section of the tour out and back (a closed loop in pose space, so
it returns to its start); neighbouring sections are shifted so that the
area the two agents see overlaps by the asked fraction (measured on
rendered depth and calibrated by bisection).

World frame: z up, floor at z = 0. Poses are camera-to-world, OpenCV axes
(x right, y down, z forward). Depth is z-depth in metres (0 = no hit).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mcnd.errors import InputError
from mcnd.types import Frame, Intrinsics

SCENES = ("room", "apartment", "corridor")
NOISES = ("none", "kinect", "strong")
PATHS = ("out-and-back", "loop")

EFFORT_M = 0.015  # one effort unit of travel (m)
EFFORT_RAD = np.deg2rad(1.5)  # one effort unit of rotation
MAX_STEP_M = 0.02  # hard per-frame bounds the trajectories are checked against
MAX_STEP_RAD = np.deg2rad(2.0)
MAX_DEPTH_M = 10.0  # beyond this a ray counts as no return
FPS = 30.0
PARALLEL_MIN_PIXELS = 3_000_000  # frames x pixels an agent from which generate() uses workers
CELL_M = 0.1  # mesh tessellation of planar surfaces
N_WAVES = 16  # sinusoid components per material
OVERLAP_VOXEL_M = 0.02  # surface sampling for the overlap measure
OVERLAP_RADIUS_M = 0.05  # a point is shared when the other agent saw surface this close


@dataclass(frozen=True)
class SynthSpec:
    """What to generate. overlap: fraction of viewed area shared by neighbouring agents."""

    agents: int = 2
    frames: int = 100
    scene: str = "room"
    width: int = 320
    height: int = 240
    noise: str = "none"
    overlap: float = 0.3
    seed: int = 0
    fov_deg: float = 70.0
    path: str = "out-and-back"  # or "loop": once around a closed tour, back to the start
    texture: float = 1.0  # contrast of every surface texture (1 rich .. 0.1 weak, 0 blank)
    # test-sequence perturbations, [start, stop) in frames of the planned trajectory:
    blank: tuple[int, int] | None = None  # texture gone (RGB keeps only smooth shading)
    zero_depth: tuple[int, int] | None = None  # depth all zeros (sensor dropout)
    cut: tuple[int, int] | None = None  # frames removed: the camera jumps across them
    speed_cm: float = 0.0  # mean camera travel a frame (out-and-back); 0 = slowest within bounds
    room_m: tuple[float, ...] = ()  # room scene: (width, depth[, height]) metres; () = random
    corridor_m: float = 0.0  # corridor scene: length in metres (5..60); 0 = random 9-11 m

    def validate(self) -> SynthSpec:
        if self.scene not in SCENES:
            raise InputError(
                "--scene", f"unknown scene {self.scene!r} (known: {', '.join(SCENES)})"
            )
        if self.noise not in NOISES:
            raise InputError(
                "--noise", f"unknown noise {self.noise!r} (known: {', '.join(NOISES)})"
            )
        if self.path not in PATHS:
            raise InputError("--path", f"unknown path {self.path!r} (known: {', '.join(PATHS)})")
        if not 1 <= self.agents <= 16:
            raise InputError("--agents", f"must be in 1..16, got {self.agents}")
        if self.frames < 8:
            raise InputError("--frames", f"must be at least 8, got {self.frames}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise InputError("--size", f"{self.width}x{self.height} is out of 16..4096")
        if not 0.0 <= self.overlap < 1.0:
            raise InputError("--overlap", f"must be in [0, 1), got {self.overlap}")
        if not 20.0 <= self.fov_deg <= 120.0:
            raise InputError("fov_deg", f"must be in 20..120, got {self.fov_deg}")
        if not 0.0 <= self.texture <= 4.0:
            raise InputError("--texture", f"must be in [0, 4], got {self.texture}")
        for name, r in (("--blank", self.blank), ("--zero-depth", self.zero_depth)):
            if r is not None and not 0 <= r[0] < r[1] <= self.frames:
                raise InputError(name, f"range {r[0]}:{r[1]} is not inside 0:{self.frames}")
        if self.cut is not None and not 0 < self.cut[0] < self.cut[1] < self.frames:
            raise InputError(
                "--cut", f"range {self.cut[0]}:{self.cut[1]} must be inside 1:{self.frames - 1}"
            )
        self._validate_speed_and_room()
        return self

    def _validate_speed_and_room(self) -> None:
        if self.speed_cm and not 0.1 <= self.speed_cm <= 20.0:
            raise InputError(
                "--speed", f"must be 0 (default) or in 0.1..20 cm a frame, got {self.speed_cm}"
            )
        if self.speed_cm and self.path != "out-and-back":
            raise InputError("--speed", "applies to --path out-and-back only")
        if self.room_m:
            if self.scene != "room":
                raise InputError("--room", f"applies to --scene room only, not {self.scene}")
            if len(self.room_m) not in (2, 3):
                raise InputError("--room", f"expected WxD or WxDxH metres, got {self.room_m}")
            w, d = self.room_m[:2]
            h = self.room_m[2] if len(self.room_m) == 3 else 2.8
            if not (3.0 <= w <= 12.0 and 3.0 <= d <= 12.0 and 2.2 <= h <= 4.0):
                raise InputError(
                    "--room",
                    f"width and depth must be in 3..12 m, height in 2.2..4 m, got {self.room_m}",
                )
        if self.corridor_m:
            if self.scene != "corridor":
                raise InputError("--length", f"applies to --scene corridor only, not {self.scene}")
            if not 5.0 <= self.corridor_m <= 60.0:
                raise InputError("--length", f"must be in 5..60 m, got {self.corridor_m}")

    def intrinsics(self) -> Intrinsics:
        """Square-pixel pinhole with the given horizontal field of view, centred."""
        f = 0.5 * self.width / np.tan(np.deg2rad(self.fov_deg) / 2)
        return Intrinsics(
            self.width, self.height, float(f), float(f), (self.width - 1) / 2, (self.height - 1) / 2
        )


# --------------------------------------------------------------------------- materials


@dataclass
class Materials:
    """Procedural textures: albedo(p) = base + sum_j amp_j * sin(k_j . p + phase_j).

    base: (M, 3); k: (M, J, 3) wave vectors (rad/m); phase: (M, J); amp: (M, J, 3).
    """

    base: np.ndarray
    k: np.ndarray
    phase: np.ndarray
    amp: np.ndarray


class _MaterialBank:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def new(self, style: str = "noise", plane: tuple[int, int] | None = None, light=False) -> int:
        """A new material id. style: noise | stripes | checker | wood; plane: two world axes."""
        rng = self.rng
        h = rng.uniform(0, 1)
        s = rng.uniform(0.15, 0.6)
        v = rng.uniform(0.55, 0.8) if light else rng.uniform(0.35, 0.7)
        base = _hsv_to_rgb(h, s, v)
        ks, amps = [], []

        def wave(kvec, a):
            tint = 1.0 + 0.3 * rng.normal(size=3)
            ks.append(kvec)
            amps.append(a * tint)

        def axis_dir(ax):
            d = np.zeros(3)
            d[ax] = 1.0
            return d

        if plane is None:
            plane = tuple(rng.choice(3, size=2, replace=False))
        contrast = rng.uniform(0.12, 0.22)
        if style == "stripes" or style == "wood":
            ax = plane[0] if rng.uniform() < 0.5 else plane[1]
            lam = rng.uniform(0.08, 0.3) if style == "stripes" else rng.uniform(0.12, 0.25)
            d = axis_dir(ax)
            for n in (1, 3, 5):
                wave(d * 2 * np.pi * n / lam, contrast * 1.2 / n)
        elif style == "checker":
            lam = rng.uniform(0.15, 0.5)
            d1, d2 = axis_dir(plane[0]), axis_dir(plane[1])
            for m in (1, 3):
                for n in (1, 3):
                    for sgn in (1, -1):
                        wave((m * d1 + sgn * n * d2) * 2 * np.pi / lam, contrast * 1.3 / (m * n))
        while len(ks) < N_WAVES:  # multi-frequency noise fills the rest
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            lam = np.exp(rng.uniform(np.log(0.025), np.log(0.9)))
            scale = 0.6 if style == "noise" else 0.3
            wave(d * 2 * np.pi / lam, scale * contrast * (lam / 0.9) ** 0.35)
        k = np.array(ks[:N_WAVES])
        amp = np.array(amps[:N_WAVES])
        phase = rng.uniform(0, 2 * np.pi, size=N_WAVES)
        self.rows.append((base, k, phase, amp))
        return len(self.rows) - 1

    def freeze(self) -> Materials:
        b, k, p, a = (np.array(x) for x in zip(*self.rows, strict=True))
        return Materials(b, k, p, a)


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


ALBEDO_BLOCK = 4096  # rows of albedo's (rows, waves) temporaries at a time


def mul3(x: np.ndarray, M: np.ndarray) -> np.ndarray:
    """x @ M.T for x (..., 3) and M (J, 3), as three broadcast products.

    Not BLAS on purpose: OpenBLAS threads spin on these skinny products and,
    on a few shared cores, double the CPU time of rendering (albedo's matrix
    products run on one BLAS thread instead (_render_agent)).
    """
    out = x[..., 0:1] * M[:, 0]
    out += x[..., 1:2] * M[:, 1]
    out += x[..., 2:3] * M[:, 2]
    return out


def albedo(mats: Materials, mat_id: np.ndarray, p: np.ndarray, n: np.ndarray, footprint):
    """Band-limited albedo at surface points.

    mat_id: (N,) int; p, n: (N, 3) world points and unit normals; footprint:
    (N,) or scalar, the surface length one pixel covers (m). Each wave is
    attenuated by exp(-0.5 (|k_t| * 0.5 footprint)^2), k_t its component
    along the surface, i.e. the texture is Gaussian-prefiltered at pixel
    scale. Returns (N, 3) float in [0, 1].
    """
    out = np.empty((len(p), 3), np.float32)
    fp = np.broadcast_to(np.asarray(footprint, dtype=np.float32), (len(p),))
    p32, n32 = p.astype(np.float32), n.astype(np.float32)
    order = np.argsort(mat_id, kind="stable")
    ids, starts = np.unique(mat_id[order], return_index=True)
    bounds = list(starts[1:]) + [len(order)]
    for m, a, b in zip(ids, starts, bounds, strict=True):
        k = mats.k[m].astype(np.float32)  # (J, 3)
        k2 = (k * k).sum(1)[None, :]
        phase = mats.phase[m].astype(np.float32)[None, :]
        amp = mats.amp[m].astype(np.float32)
        # blocks of rows: the (rows, J) temporaries stay in cache and are reused in place
        for c in range(a, b, ALBEDO_BLOCK):
            idx = order[c : min(c + ALBEDO_BLOCK, b)]
            kp = p32[idx] @ k.T  # (n, J)
            kt2 = n32[idx] @ k.T  # k.n, then |k_t|^2 = max(|k|^2 - (k.n)^2, 0)
            np.multiply(kt2, kt2, out=kt2)
            np.subtract(k2, kt2, out=kt2)
            att = np.maximum(kt2, 0.0, out=kt2)
            # exp(-0.5 |k_t|^2 (0.5 footprint)^2), in place
            np.multiply(att, -0.5, out=att)
            np.multiply(att, (0.5 * fp[idx, None]) ** 2, out=att)
            np.exp(att, out=att)
            # sin(k.p + phase) * att, in place
            np.add(kp, phase, out=kp)
            np.sin(kp, out=kp)
            np.multiply(kp, att, out=kp)
            out[idx] = mats.base[m][None, :] + kp @ amp
    return np.clip(out, 0.0, 1.0)


# --------------------------------------------------------------------------- geometry


class _MeshBuilder:
    """Accumulates triangles with one material id per triangle."""

    def __init__(self):
        self.verts: list[np.ndarray] = []
        self.tris: list[np.ndarray] = []
        self.mats: list[np.ndarray] = []
        self.nv = 0

    def add(self, v: np.ndarray, t: np.ndarray, mat: int) -> None:
        self.verts.append(np.asarray(v, np.float64))
        self.tris.append(np.asarray(t, np.int64) + self.nv)
        self.mats.append(np.full(len(t), mat, np.int32))
        self.nv += len(v)

    def quad(self, origin, u, v, mat: int) -> None:
        """Rectangle origin + a u + b v, a, b in [0, 1], tessellated; normal along u x v."""
        origin, u, v = (np.asarray(x, np.float64) for x in (origin, u, v))
        nu = max(1, int(np.ceil(np.linalg.norm(u) / CELL_M)))
        nv = max(1, int(np.ceil(np.linalg.norm(v) / CELL_M)))
        a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
        pts = origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
        i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
        v00 = (i * (nv + 1) + j).reshape(-1)
        v10, v01, v11 = v00 + nv + 1, v00 + 1, v00 + nv + 2
        t = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
        self.add(pts, t, mat)

    def box(self, lo, hi, mat: int, skip: tuple[str, ...] = ()) -> None:
        """Axis-aligned box, outward normals; skip faces named like '-z', '+x'."""
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
        faces = {
            "-z": ((x0, y0, z0), (0, dy, 0), (dx, 0, 0)),
            "+z": ((x0, y0, z1), (dx, 0, 0), (0, dy, 0)),
            "-y": ((x0, y0, z0), (dx, 0, 0), (0, 0, dz)),
            "+y": ((x0, y1, z0), (0, 0, dz), (dx, 0, 0)),
            "-x": ((x0, y0, z0), (0, 0, dz), (0, dy, 0)),
            "+x": ((x1, y0, z0), (0, dy, 0), (0, 0, dz)),
        }
        for name, (o, u, v) in faces.items():
            if name not in skip:
                self.quad(o, u, v, mat)

    def o3d_shape(self, mesh, mat: int, translate) -> None:
        self.add(np.asarray(mesh.vertices) + np.asarray(translate), np.asarray(mesh.triangles), mat)

    def cylinder(self, x, y, z0, r, h, mat: int) -> None:
        import open3d as o3d

        m = o3d.geometry.TriangleMesh.create_cylinder(
            radius=r, height=h, resolution=max(16, int(2 * np.pi * r / 0.03)), split=4
        )
        self.o3d_shape(m, mat, (x, y, z0 + h / 2))

    def cone(self, x, y, z0, r, h, mat: int) -> None:
        import open3d as o3d

        m = o3d.geometry.TriangleMesh.create_cone(radius=r, height=h, resolution=32, split=2)
        self.o3d_shape(m, mat, (x, y, z0))

    def sphere(self, x, y, z, r, mat: int) -> None:
        import open3d as o3d

        m = o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=12)
        self.o3d_shape(m, mat, (x, y, z))


@dataclass
class Room:
    """Interior box of one room: [x0, x1] x [y0, y1] x [0, height]."""

    x0: float
    y0: float
    x1: float
    y1: float
    height: float

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])


@dataclass
class Tour:
    """Dense camera path through free space, sampled every 0.25 effort units.

    pos: (M, 3) world positions; yaw, pitch: (M,) radians (yaw about world z
    from +x; pitch up positive); closed: the path is a loop (wraps around).
    """

    pos: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    closed: bool
    yaw_period: float = 0.0  # yaw gained over one loop of a closed tour (2 pi k)
    step: float = 0.25

    @property
    def length(self) -> float:
        """Total effort; for a closed tour, the period."""
        n = len(self.pos)
        return self.step * (n if self.closed else n - 1)

    def at(self, e: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Linear interpolation at effort values e (N,) -> pos (N, 3), yaw (N,), pitch (N,)."""
        n = len(self.pos)
        x = np.asarray(e, np.float64) / self.step
        if self.closed:
            i0 = np.floor(x).astype(np.int64)
            w = x - i0
            turns = np.floor_divide(i0, n)
            i0 = i0 - turns * n
            i1 = (i0 + 1) % n
            wrap = (i1 == 0).astype(np.float64)  # crossing the seam: yaw continues by 2 pi k
            y1 = self.yaw[i1] + wrap * self.yaw_period
            yaw = (1 - w) * self.yaw[i0] + w * y1 + turns * self.yaw_period
        else:
            x = np.clip(x, 0, n - 1)
            i0 = np.minimum(np.floor(x).astype(np.int64), n - 2)
            w = x - i0
            i1 = i0 + 1
            yaw = (1 - w) * self.yaw[i0] + w * self.yaw[i1]
        pos = (1 - w)[:, None] * self.pos[i0] + w[:, None] * self.pos[i1]
        pitch = (1 - w) * self.pitch[i0] + w * self.pitch[i1]
        return pos, yaw, pitch


@dataclass
class Scene:
    """A built scene: triangles with per-triangle material, lights, rooms, tour, raycaster."""

    kind: str
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int64
    tri_material: np.ndarray  # (T,) int32
    materials: Materials
    lights: np.ndarray  # (L, 3) positions
    light_rooms: list[Room]  # the room each light shines into
    rooms: list[Room]
    tour: Tour
    raycaster: object = field(repr=False, default=None)

    def __post_init__(self):
        if self.raycaster is None:
            import open3d as o3d

            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(
                o3d.core.Tensor(self.vertices.astype(np.float32)),
                o3d.core.Tensor(self.triangles.astype(np.uint32)),
            )
            self.raycaster = rc

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(0), self.vertices.max(0)

    def shade(self, p: np.ndarray, n: np.ndarray, alb: np.ndarray) -> np.ndarray:
        """Lambert from the room lights plus ambient; n faces the viewer. (N, 3) in [0, 1]."""
        p = p.astype(np.float32)
        n = n.astype(np.float32)
        light = 0.32 + 0.08 * n[:, 2]
        for pos, room in zip(self.lights, self.light_rooms, strict=True):
            x, y = p[:, 0], p[:, 1]
            inside = (x > room.x0 - 0.05) & (x < room.x1 + 0.05)
            inside &= (y > room.y0 - 0.05) & (y < room.y1 + 0.05)
            d = pos.astype(np.float32)[None, :] - p
            dist2 = np.einsum("nc,nc->n", d, d)
            cos = np.maximum(np.einsum("nc,nc->n", d, n) / np.sqrt(dist2 + 1e-12), 0.0)
            light += inside * (0.75 * cos / (1.0 + dist2 / 6.0))
        return np.clip(alb * light[:, None], 0.0, 1.0)

    def mesh(self):
        """The GT mesh as an open3d legacy TriangleMesh with shaded vertex colours."""
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.triangles)
        )
        m.compute_vertex_normals()
        n = np.asarray(m.vertex_normals)
        vmat = np.zeros(len(self.vertices), np.int64)
        vmat[self.triangles.reshape(-1)] = np.repeat(self.tri_material, 3)
        col = self.shade(self.vertices, n, albedo(self.materials, vmat, self.vertices, n, 0.03))
        m.vertex_colors = o3d.utility.Vector3dVector(col)
        return m


# --------------------------------------------------------------------------- scene layouts


class _Furnisher:
    """Places furniture in a room away from the tour (camera clearance) and each other."""

    CLEARANCE = 0.7

    def __init__(self, b: _MeshBuilder, mats: _MaterialBank, rng, tour_xy: np.ndarray):
        self.b, self.mats, self.rng, self.tour_xy = b, mats, rng, tour_xy
        self.taken: list[tuple[float, float, float, float]] = []

    def free(self, rect, room: Room, clearance: float | None = None) -> bool:
        x0, y0, x1, y1 = rect
        if x0 < room.x0 - 1e-9 or y0 < room.y0 - 1e-9 or x1 > room.x1 + 1e-9 or y1 > room.y1 + 1e-9:
            return False
        c = self.CLEARANCE if clearance is None else clearance
        t = self.tour_xy
        near = (t[:, 0] > x0 - c) & (t[:, 0] < x1 + c) & (t[:, 1] > y0 - c) & (t[:, 1] < y1 + c)
        if near.any():
            return False
        for a0, b0, a1, b1 in self.taken:
            if x0 < a1 + 0.1 and a0 < x1 + 0.1 and y0 < b1 + 0.1 and b0 < y1 + 0.1:
                return False
        return True

    def spot(self, room: Room, w: float, d: float, wall: bool, tries: int = 40):
        """A free footprint (x0, y0, x1, y1, side) of width w (along the wall) and depth d."""
        rng = self.rng
        for _ in range(tries):
            if wall:
                side = int(rng.integers(4))
                if side in (0, 1):  # walls at y0 / y1, width along x
                    x0 = rng.uniform(room.x0, room.x1 - w)
                    rect = (
                        (x0, room.y0, x0 + w, room.y0 + d)
                        if side == 0
                        else (x0, room.y1 - d, x0 + w, room.y1)
                    )
                else:  # walls at x0 / x1, width along y
                    y0 = rng.uniform(room.y0, room.y1 - w)
                    rect = (
                        (room.x0, y0, room.x0 + d, y0 + w)
                        if side == 2
                        else (room.x1 - d, y0, room.x1, y0 + w)
                    )
            else:
                side = -1
                if rng.uniform() < 0.5:
                    w, d = d, w
                x0 = rng.uniform(room.x0 + 0.3, room.x1 - 0.3 - w)
                y0 = rng.uniform(room.y0 + 0.3, room.y1 - 0.3 - d)
                rect = (x0, y0, x0 + w, y0 + d)
            if self.free(rect, room):
                self.taken.append(rect)
                return (*rect, side)
        return None

    # each piece: footprint, then geometry inside it
    def table(self, room: Room) -> None:
        rng, b = self.rng, self.b
        s = self.spot(room, rng.uniform(0.8, 1.4), rng.uniform(0.6, 0.9), wall=False)
        if s is None:
            return
        x0, y0, x1, y1, _ = s
        h = rng.uniform(0.7, 0.78)
        m = self.mats.new("wood" if rng.uniform() < 0.5 else "noise", plane=(0, 1))
        b.box((x0, y0, h - 0.04), (x1, y1, h), m)
        legs = self.mats.new("noise")
        for lx, ly in ((x0 + 0.04, y0 + 0.04), (x1 - 0.09, y0 + 0.04), (x0 + 0.04, y1 - 0.09)):
            b.box((lx, ly, 0), (lx + 0.05, ly + 0.05, h - 0.04), legs, skip=("-z", "+z"))
        b.box((x1 - 0.09, y1 - 0.09, 0), (x1 - 0.04, y1 - 0.04, h - 0.04), legs, skip=("-z", "+z"))
        self.small_items(x0, y0, x1, y1, h, int(rng.integers(1, 4)))

    def small_items(self, x0, y0, x1, y1, z, n) -> None:
        rng, b = self.rng, self.b
        for _ in range(n):
            kind = rng.integers(3)
            cx, cy = rng.uniform(x0 + 0.15, x1 - 0.15), rng.uniform(y0 + 0.15, y1 - 0.15)
            m = self.mats.new("noise")
            if kind == 0:
                b.sphere(cx, cy, z + 0.1, rng.uniform(0.06, 0.1), m)
            elif kind == 1:
                b.cylinder(cx, cy, z, rng.uniform(0.04, 0.08), rng.uniform(0.1, 0.3), m)
            else:
                w, d, h = rng.uniform(0.1, 0.25, size=3)
                b.box((cx - w / 2, cy - d / 2, z), (cx + w / 2, cy + d / 2, z + h), m, skip=("-z",))

    def chair(self, room: Room) -> None:
        rng, b = self.rng, self.b
        s = self.spot(room, 0.45, 0.45, wall=False)
        if s is None:
            return
        x0, y0, x1, y1, _ = s
        m = self.mats.new("noise")
        seat = 0.45
        b.box((x0, y0, seat - 0.04), (x1, y1, seat), m)
        for lx, ly in ((x0, y0), (x1 - 0.04, y0), (x0, y1 - 0.04), (x1 - 0.04, y1 - 0.04)):
            b.box((lx, ly, 0), (lx + 0.04, ly + 0.04, seat - 0.04), m, skip=("-z", "+z"))
        side = rng.integers(4)
        back = [
            ((x0, y0, seat), (x1, y0 + 0.04, seat + 0.45)),
            ((x0, y1 - 0.04, seat), (x1, y1, seat + 0.45)),
            ((x0, y0, seat), (x0 + 0.04, y1, seat + 0.45)),
            ((x1 - 0.04, y0, seat), (x1, y1, seat + 0.45)),
        ][side]
        b.box(*back, m, skip=("-z",))

    def shelf(self, room: Room) -> None:
        rng, b = self.rng, self.b
        d = rng.uniform(0.3, 0.4)
        s = self.spot(room, rng.uniform(0.8, 1.6), d, wall=True)
        if s is None:
            return
        x0, y0, x1, y1, side = s
        h = rng.uniform(1.2, 2.0)
        m = self.mats.new("wood" if rng.uniform() < 0.6 else "noise")
        t = 0.025
        along_x = side in (0, 1)
        n_boards = int(rng.integers(3, 6))
        zs = np.linspace(0.05, h - t, n_boards)
        if along_x:
            b.box((x0, y0, 0), (x0 + t, y1, h), m, skip=("-z",))
            b.box((x1 - t, y0, 0), (x1, y1, h), m, skip=("-z",))
            for z in zs:
                b.box((x0 + t, y0, z), (x1 - t, y1, z + t), m)
                if z < h - 0.3:
                    self.shelf_items(x0 + t, y0, x1 - t, y1, z + t, along_x)
        else:
            b.box((x0, y0, 0), (x1, y0 + t, h), m, skip=("-z",))
            b.box((x0, y1 - t, 0), (x1, y1, h), m, skip=("-z",))
            for z in zs:
                b.box((x0, y0 + t, z), (x1, y1 - t, z + t), m)
                if z < h - 0.3:
                    self.shelf_items(x0, y0 + t, x1, y1 - t, z + t, along_x)

    def shelf_items(self, x0, y0, x1, y1, z, along_x) -> None:
        rng, b = self.rng, self.b
        u = x0 + 0.02 if along_x else y0 + 0.02
        end = x1 if along_x else y1
        while True:
            w = rng.uniform(0.06, 0.25)
            if u + w > end - 0.02:
                break
            if rng.uniform() < 0.7:
                h = rng.uniform(0.1, 0.25)
                m = self.mats.new("stripes" if rng.uniform() < 0.3 else "noise")
                if along_x:
                    b.box((u, y0 + 0.03, z), (u + w, y1 - 0.03, z + h), m, skip=("-z",))
                else:
                    b.box((x0 + 0.03, u, z), (x1 - 0.03, u + w, z + h), m, skip=("-z",))
            u += w + rng.uniform(0.01, 0.12)

    def cabinet(self, room: Room) -> None:
        rng, b = self.rng, self.b
        s = self.spot(room, rng.uniform(0.6, 1.3), rng.uniform(0.4, 0.6), wall=True)
        if s is None:
            return
        x0, y0, x1, y1, _ = s
        h = rng.uniform(0.6, 1.1)
        b.box(
            (x0, y0, 0),
            (x1, y1, h),
            self.mats.new("checker" if rng.uniform() < 0.3 else "noise"),
            skip=("-z",),
        )
        self.small_items(x0, y0, x1, y1, h, int(rng.integers(0, 3)))

    def sofa(self, room: Room) -> None:
        rng, b = self.rng, self.b
        s = self.spot(room, rng.uniform(1.4, 2.0), 0.85, wall=True)
        if s is None:
            return
        x0, y0, x1, y1, side = s
        m = self.mats.new("noise")
        b.box((x0, y0, 0), (x1, y1, 0.42), m, skip=("-z",))
        back = {
            0: ((x0, y0, 0.42), (x1, y0 + 0.2, 0.85)),
            1: ((x0, y1 - 0.2, 0.42), (x1, y1, 0.85)),
            2: ((x0, y0, 0.42), (x0 + 0.2, y1, 0.85)),
            3: ((x1 - 0.2, y0, 0.42), (x1, y1, 0.85)),
        }[side]
        b.box(*back, self.mats.new("stripes"), skip=("-z",))

    def column(self, room: Room) -> None:
        rng, b = self.rng, self.b
        r = rng.uniform(0.15, 0.3)
        s = self.spot(room, 2 * r, 2 * r, wall=False)
        if s is None:
            return
        x0, y0, x1, y1, _ = s
        m = self.mats.new("stripes" if rng.uniform() < 0.4 else "noise")
        h = room.height if rng.uniform() < 0.3 else rng.uniform(0.5, 1.0)
        b.cylinder((x0 + x1) / 2, (y0 + y1) / 2, 0, r, h, m)
        if h < room.height and rng.uniform() < 0.6:
            b.sphere((x0 + x1) / 2, (y0 + y1) / 2, h + 0.12, 0.12, self.mats.new("noise"))

    def lamp(self, room: Room) -> None:
        b = self.b
        s = self.spot(room, 0.4, 0.4, wall=False)
        if s is None:
            return
        x0, y0, x1, y1, _ = s
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        m = self.mats.new("noise")
        b.cylinder(cx, cy, 0, 0.18, 0.04, m)
        b.cylinder(cx, cy, 0.04, 0.02, 1.3, m)
        b.cone(cx, cy, 1.25, 0.2, 0.3, self.mats.new("noise", light=True))

    def pictures(self, room: Room, n: int) -> None:
        """Thin framed panels on the walls at eye height (high-contrast texture).

        Kept off doorways and wall furniture: a panel's footprint must be free
        like any piece's, with 0.4 m clearance from the tour.
        """
        rng, b = self.rng, self.b
        t = 0.02
        for _ in range(n):
            w, h = rng.uniform(0.4, 1.2), rng.uniform(0.3, 0.8)
            z0 = rng.uniform(1.0, max(1.05, room.height - h - 0.3))
            side = int(rng.integers(4))
            m = self.mats.new(["noise", "checker", "stripes"][int(rng.integers(3))])
            if side in (0, 1):
                x = rng.uniform(room.x0 + 0.1, room.x1 - w - 0.1)
                y = room.y0 if side == 0 else room.y1 - t
                lo, hi = (x, y, z0), (x + w, y + t, z0 + h)
            else:
                y = rng.uniform(room.y0 + 0.1, room.y1 - w - 0.1)
                x = room.x0 if side == 2 else room.x1 - t
                lo, hi = (x, y, z0), (x + t, y + w, z0 + h)
            rect = (lo[0], lo[1], hi[0], hi[1])
            if self.free(rect, room, clearance=0.4):
                self.taken.append(rect)
                b.box(lo, hi, m)

    def furnish(self, room: Room, n: int) -> None:
        pieces = [
            self.table,
            self.chair,
            self.shelf,
            self.cabinet,
            self.sofa,
            self.column,
            self.lamp,
        ]
        extra = self.rng.integers(len(pieces), size=max(0, n - len(pieces)))
        order = list(self.rng.permutation(len(pieces))) + list(extra)
        for i in order[:n]:
            pieces[i](room)
        self.pictures(room, int(self.rng.integers(2, 5)))


def _walls(
    b: _MeshBuilder,
    mats: _MaterialBank,
    rooms: list[Room],
    doors: list[tuple[float, float]],
) -> None:
    """Floors, ceilings, outer walls (inward quads) and shared walls with doorways.

    rooms are in a row along x with equal y extents; doors[i] = (y_lo, y_hi)
    of the doorway between room i and i + 1 (2.1 m high); the shared wall fills
    the gap between the rooms' x extents.
    """
    door_h = 2.1
    for r in rooms:
        dx, dy = r.x1 - r.x0, r.y1 - r.y0
        b.quad(
            (r.x0, r.y0, 0),
            (dx, 0, 0),
            (0, dy, 0),
            mats.new(["wood", "checker", "noise"][int(mats.rng.integers(3))], plane=(0, 1)),
        )
        b.quad(
            (r.x0, r.y0, r.height),
            (0, dy, 0),
            (dx, 0, 0),
            mats.new("noise", plane=(0, 1), light=True),
        )
        b.quad(
            (r.x0, r.y0, 0),
            (0, 0, r.height),
            (dx, 0, 0),
            mats.new("noise", plane=(0, 2), light=True),
        )
        b.quad(
            (r.x0, r.y1, 0),
            (dx, 0, 0),
            (0, 0, r.height),
            mats.new("stripes" if mats.rng.uniform() < 0.4 else "noise", plane=(0, 2), light=True),
        )
    first, last = rooms[0], rooms[-1]
    b.quad(
        (first.x0, first.y0, 0),
        (0, first.y1 - first.y0, 0),
        (0, 0, first.height),
        mats.new("noise", plane=(1, 2), light=True),
    )
    b.quad(
        (last.x1, last.y0, 0),
        (0, 0, last.height),
        (0, last.y1 - last.y0, 0),
        mats.new("noise", plane=(1, 2), light=True),
    )
    for i, (ylo, yhi) in enumerate(doors):
        a, c = rooms[i], rooms[i + 1]
        h = min(a.height, c.height)
        wx0, wx1 = a.x1, c.x0
        m = mats.new("noise", plane=(1, 2), light=True)
        b.box((wx0, a.y0, 0), (wx1, ylo, h), m, skip=("-z", "+z", "-y"))
        b.box((wx0, yhi, 0), (wx1, a.y1, h), m, skip=("-z", "+z", "+y"))
        b.box((wx0, ylo, door_h), (wx1, yhi, h), m, skip=("+z", "-y", "+y"))
        dy = (0, a.y1 - a.y0, 0)
        if a.height > c.height:  # the taller room sees the step in the ceiling
            b.quad((a.x1, a.y0, h), (0, 0, a.height - h), dy, m)
        elif c.height > a.height:
            b.quad((c.x0, a.y0, h), dy, (0, 0, c.height - h), m)


# --------------------------------------------------------------------------- tours


def _segment_line(p0, p1, yaw0, yaw1) -> tuple[np.ndarray, np.ndarray]:
    """Samples every 0.25 effort from p0 to p1 (2D) with yaw from yaw0 to yaw1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    eff = max(np.linalg.norm(p1 - p0) / EFFORT_M, abs(yaw1 - yaw0) / EFFORT_RAD)
    n = max(2, int(np.ceil(eff / 0.25)))
    s = np.linspace(0, 1, n, endpoint=False)
    return p0 + s[:, None] * (p1 - p0), yaw0 + s * (yaw1 - yaw0)


def _segment_ellipse(c, a, b, phi0, phi1, bias) -> tuple[np.ndarray, np.ndarray]:
    """Samples along an ellipse arc (2D), camera looking outward rotated by bias."""
    phi = np.linspace(phi0, phi1, 20000)
    xy = np.asarray(c, float) + np.stack([a * np.cos(phi), b * np.sin(phi)], 1)
    d = np.r_[
        0,
        np.cumsum(
            np.maximum(
                np.linalg.norm(np.diff(xy, axis=0), axis=1) / EFFORT_M,
                np.abs(np.diff(phi)) / EFFORT_RAD,
            )
        ),
    ]
    n = max(2, int(np.ceil(d[-1] / 0.25)))
    target = np.linspace(0, d[-1], n, endpoint=False)
    ph = np.interp(target, d, phi)
    xy = np.asarray(c, float) + np.stack([a * np.cos(ph), b * np.sin(ph)], 1)
    return xy, ph + bias


def _finish_tour(parts, closed: bool, rng, base_h: float) -> Tour:
    """Concatenate 2D segments, unwrap yaw, smooth, resample uniformly in effort, add height/pitch."""
    from scipy.ndimage import gaussian_filter1d

    xy = np.concatenate([p for p, _ in parts])
    yaws = []
    prev = None
    for _, y in parts:
        if prev is not None:
            y = y + 2 * np.pi * np.round((prev - y[0]) / (2 * np.pi))
        yaws.append(y)
        prev = y[-1]
    yaw = np.concatenate(yaws)
    mode = "wrap" if closed else "nearest"
    sig = 12.0
    yaw_period = 0.0
    if closed:
        yaw_period = 2 * np.pi * np.round((yaw[-1] - yaw[0]) / (2 * np.pi))
        trend = np.linspace(0, yaw_period, len(yaw), endpoint=False)
        yaw = gaussian_filter1d(yaw - trend, sig, mode=mode) + trend
    else:
        yaw = gaussian_filter1d(yaw, sig, mode=mode)
    xy = gaussian_filter1d(xy, sig, axis=0, mode=mode)
    # resample so consecutive samples are exactly 0.25 effort apart
    if closed:  # close the loop so the seam is resampled like any other step
        xy = np.concatenate([xy, xy[:1]])
        yaw = np.r_[yaw, yaw[0] + yaw_period]
    step = np.maximum(
        np.linalg.norm(np.diff(xy, axis=0), axis=1) / EFFORT_M, np.abs(np.diff(yaw)) / EFFORT_RAD
    )
    d = np.r_[0, np.cumsum(step)]
    n = max(2, int(round(d[-1] / 0.25)) + (0 if closed else 1))
    target = np.arange(n) * (d[-1] / (n if closed else n - 1))
    xy = np.stack([np.interp(target, d, xy[:, 0]), np.interp(target, d, xy[:, 1])], 1)
    yaw = np.interp(target, d, yaw)
    e = np.arange(n) * 0.25
    period = e[-1] + 0.25 if closed else None
    h = base_h + _slow(e, period, 160.0, 0.08, rng)
    pitch = np.deg2rad(-12.0) + _slow(e, period, 110.0, np.deg2rad(7.0), rng)
    return Tour(np.concatenate([xy, h[:, None]], 1), yaw, pitch, closed, yaw_period)


def _slow(e, period, wavelength, amp, rng) -> np.ndarray:
    """A slow sinusoid of effort e (periodic with `period` when given)."""
    if period is not None:
        cycles = max(1, int(round(period / wavelength)))
        wavelength = period / cycles
    return amp * np.sin(2 * np.pi * e / wavelength + rng.uniform(0, 2 * np.pi))


def _layout_room(rng, mats, b, size: tuple[float, ...] = ()):
    W, D, H = rng.uniform(5.0, 7.0), rng.uniform(4.0, 5.5), rng.uniform(2.6, 3.0)
    if size:  # drawn first either way, so the rest of the seed's scene stays the same
        W, D = size[:2]
        H = size[2] if len(size) == 3 else H
    room = Room(-W / 2, -D / 2, W / 2, D / 2, H)
    c = room.center + rng.uniform(-0.3, 0.3, size=2)
    a, bb = rng.uniform(0.45, 0.65), rng.uniform(0.35, 0.5)
    if size:  # a sized room gets a tour that scales with it (about 1.6 deg a 3.6 cm step)
        a, bb = a / 0.55 * 0.18 * W, bb / 0.43 * 0.18 * D
    bias = np.deg2rad(rng.uniform(15, 30))
    tour = _finish_tour([_segment_ellipse(c, a, bb, 0.0, 2 * np.pi, bias)], True, rng, 1.45)
    _walls(b, mats, [room], [])
    f = _Furnisher(b, mats, rng, tour.pos[:, :2])
    f.furnish(room, int(rng.integers(8, 12)))
    return [room], tour


def _layout_apartment(rng, mats, b):
    n = int(rng.integers(2, 4))
    D = rng.uniform(4.0, 5.0)
    t = 0.12
    rooms, x = [], 0.0
    for _ in range(n):
        W = rng.uniform(4.0, 5.5)
        rooms.append(Room(x, 0.0, x + W, D, rng.uniform(2.6, 2.9)))
        x += W + t
    doors = []
    for _ in range(n - 1):
        lo = rng.uniform(0.9, D - 0.9 - 1.1)
        doors.append((lo, lo + 1.1))
    parts = []
    bias = np.deg2rad(rng.uniform(15, 30))
    centers = [r.center + rng.uniform(-0.25, 0.25, size=2) for r in rooms]
    ax, ay = 0.5, 0.4
    for i, r in enumerate(rooms):
        c = centers[i]
        if i > 0:  # walk in from the doorway to the loop's +x point
            ylo, yhi = doors[i - 1]
            yd = (ylo + yhi) / 2
            entry = np.array([r.x0 + 0.8, yd])
            parts.append(_segment_line(entry, c + [ax, 0], 0.0, bias))
        parts.append(_segment_ellipse(c, ax, ay, 0.0, 2 * np.pi, bias))
        if i + 1 < n:  # to the doorway and through it
            ylo, yhi = doors[i]
            yd = (ylo + yhi) / 2
            p_loop = c + [ax, 0]
            p_pre = np.array([r.x1 - 0.8, yd])
            heading = np.arctan2(p_pre[1] - p_loop[1], p_pre[0] - p_loop[0])
            parts.append(_segment_line(p_loop, p_pre, bias, heading))
            parts.append(_segment_line(p_pre, np.array([rooms[i + 1].x0 + 0.8, yd]), heading, 0.0))
    tour = _finish_tour(parts, False, rng, 1.45)
    _walls(b, mats, rooms, doors)
    f = _Furnisher(b, mats, rng, tour.pos[:, :2])
    for r in rooms:
        f.furnish(r, int(rng.integers(5, 8)))
    return rooms, tour


def _layout_corridor(rng, mats, b, length: float = 0.0):
    L, Wd, H = rng.uniform(9.0, 11.0), rng.uniform(2.3, 2.7), rng.uniform(2.6, 2.9)
    # a given length: drawn first either way; the furniture and pictures scale with it
    per = length / 10.0 if length else 1.0
    L = length or L
    room = Room(0.0, 0.0, L, Wd, H)
    yc = Wd / 2
    amp = np.deg2rad(rng.uniform(30, 40))
    xs = np.array([1.3, L - 1.3])
    parts = []
    # out along -y side looking at the +y wall, turn, back looking at the -y wall
    out_xy, _ = _segment_line((xs[0], yc - 0.2), (xs[1], yc - 0.2), 0, 0)
    yaw_out = np.pi / 2 + amp * np.sin(2 * np.pi * out_xy[:, 0] / 3.0)
    parts.append((out_xy, yaw_out))
    parts.append(
        _segment_line((xs[1], yc - 0.2), (xs[1] + 0.2, yc), yaw_out[-1], yaw_out[-1] - np.pi / 2)
    )
    parts.append(
        _segment_line((xs[1] + 0.2, yc), (xs[1], yc + 0.2), yaw_out[-1] - np.pi / 2, -np.pi / 2)
    )
    back_xy, _ = _segment_line((xs[1], yc + 0.2), (xs[0], yc + 0.2), 0, 0)
    yaw_back = -np.pi / 2 + amp * np.sin(2 * np.pi * back_xy[:, 0] / 3.0)
    parts.append((back_xy, yaw_back))
    y0 = yaw_back[-1]
    parts.append(_segment_line((xs[0], yc + 0.2), (xs[0] - 0.2, yc), y0, y0 - np.pi / 2))
    parts.append(
        _segment_line((xs[0] - 0.2, yc), (xs[0], yc - 0.2), y0 - np.pi / 2, yaw_out[0] - 2 * np.pi)
    )
    tour = _finish_tour(parts, True, rng, 1.45)
    _walls(b, mats, [room], [])
    f = _Furnisher(b, mats, rng, tour.pos[:, :2])
    f.CLEARANCE = 0.55
    # shallow pieces along the walls: shelves, cabinets, columns; many pictures
    for _ in range(_scaled(int(rng.integers(8, 12)), per)):
        [f.shelf, f.cabinet, f.column, f.cabinet][int(rng.integers(4))](room)
    f.pictures(room, _scaled(int(rng.integers(6, 10)), per))
    return [room], tour


def _scaled(n: int, per: float) -> int:
    """n pieces per 10 m of corridor, for `per` x 10 m (n itself at per = 1)."""
    return n if per == 1.0 else max(1, int(round(n * per)))


def build_scene(spec: SynthSpec) -> Scene:
    """The scene of a spec (depends on scene kind and seed only)."""
    spec.validate()
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, SCENES.index(spec.scene), 1]))
    mats = _MaterialBank(rng)
    b = _MeshBuilder()
    layout = {"room": _layout_room, "apartment": _layout_apartment, "corridor": _layout_corridor}
    if spec.room_m:
        rooms, tour = _layout_room(rng, mats, b, spec.room_m)
    elif spec.corridor_m:
        rooms, tour = _layout_corridor(rng, mats, b, spec.corridor_m)
    else:
        rooms, tour = layout[spec.scene](rng, mats, b)
    lights, light_rooms = [], []
    for r in rooms:
        # two lights a room; a corridor of a given length one in each 5 m stretch (at least 2)
        n_lights = max(2, int(round((r.x1 - r.x0) / 5.0))) if spec.corridor_m else 2
        for i in range(n_lights):
            x0, x1 = r.x0 + 0.5, r.x1 - 0.5
            if spec.corridor_m:
                x0, x1 = (
                    r.x0 + (r.x1 - r.x0) * i / n_lights,
                    r.x0 + (r.x1 - r.x0) * (i + 1) / n_lights,
                )
                x0, x1 = max(x0, r.x0 + 0.5), min(x1, r.x1 - 0.5)
            lights.append(
                [
                    rng.uniform(x0, x1),
                    rng.uniform(r.y0 + 0.5, r.y1 - 0.5),
                    r.height - 0.4,
                ]
            )
            light_rooms.append(r)
    verts, tris = _weld(np.concatenate(b.verts), np.concatenate(b.tris))
    materials = mats.freeze()
    materials.amp = materials.amp * spec.texture
    return Scene(
        kind=spec.scene,
        vertices=verts,
        triangles=tris,
        tri_material=np.concatenate(b.mats),
        materials=materials,
        lights=np.array(lights),
        light_rooms=light_rooms,
        rooms=rooms,
        tour=tour,
    )


def _weld(v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge duplicate vertices (tessellated quads share their borders)."""
    key = np.round(v / 1e-6).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep first-seen order for determinism and readability
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return v[first[order]], rank[inv.reshape(-1)][t]


# --------------------------------------------------------------------------- rendering


def camera_dirs(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) float64 K^-1 [u, v, 1]: the camera-frame ray of every pixel."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    return np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)


def pixel_rays(intr: Intrinsics, pose: np.ndarray, dirs: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 6) float32 rays: origin, direction R K^-1 [u, v, 1] (z-component 1 in camera).

    dirs: camera_dirs(intr), when the caller keeps it for many poses."""
    d = camera_dirs(intr) if dirs is None else dirs
    rays = np.empty(d.shape[:2] + (6,), np.float32)
    rays[..., :3] = pose[:3, 3]
    rays[..., 3:] = mul3(d, pose[:3, :3])
    return rays


def _cast(scene: Scene, intr: Intrinsics, pose: np.ndarray, dirs: np.ndarray | None = None):
    import open3d as o3d

    rays = pixel_rays(intr, pose, dirs)
    ans = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t) & (t < MAX_DEPTH_M)
    return rays, t, hit, ans


def render_depth(
    scene: Scene, intr: Intrinsics, pose: np.ndarray, dirs: np.ndarray | None = None
) -> np.ndarray:
    """(H, W) float32 z-depth in metres, 0 where nothing is hit within 10 m (dirs: as
    render's)."""
    _, t, hit, _ = _cast(scene, intr, pose, dirs)
    return np.where(hit, t, 0.0).astype(np.float32)


def render(
    scene: Scene, intr: Intrinsics, pose: np.ndarray, dirs: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free RGB (H, W, 3) uint8 and z-depth (H, W) float32 of a camera-to-world pose.

    dirs: camera_dirs(intr), when the caller keeps it for many poses."""
    rays, t, hit, ans = _cast(scene, intr, pose, dirs)
    H, W = t.shape
    rgb = np.zeros((H, W, 3), np.uint8)
    idx = np.flatnonzero(hit.reshape(-1))
    every = len(idx) == H * W  # inside a room: no gathers then
    r = (rays.reshape(-1, 6) if every else rays.reshape(-1, 6)[idx]).astype(np.float64)
    z = (t.reshape(-1) if every else t.reshape(-1)[idx]).astype(np.float64)
    p = r[:, :3] + z[:, None] * r[:, 3:]
    n = ans["primitive_normals"].numpy().reshape(-1, 3)
    n = (n if every else n[idx]).astype(np.float64)
    # |d| and n . d / |d| as numpy's norm(axis=1) and sum(1) add 3 terms: (a + b) + c
    d = r[:, 3:]
    sq = d[:, 0] * d[:, 0]
    sq += d[:, 1] * d[:, 1]
    sq += d[:, 2] * d[:, 2]
    dnorm = d / np.sqrt(sq)[:, None]
    cos = n[:, 0] * dnorm[:, 0]
    cos += n[:, 1] * dnorm[:, 1]
    cos += n[:, 2] * dnorm[:, 2]
    n[cos > 0] *= -1  # face the viewer
    tri = ans["primitive_ids"].numpy().reshape(-1)
    tri = (tri if every else tri[idx]).astype(np.int64)
    footprint = z / intr.fx / np.maximum(np.abs(cos), 0.25)
    col = scene.shade(p, n, albedo(scene.materials, scene.tri_material[tri], p, n, footprint))
    val = np.round(col.astype(np.float64) * 255)
    if every:
        rgb.reshape(-1, 3)[:] = val
    else:
        rgb.reshape(-1, 3)[idx] = val  # 0 where no hit
    depth = np.where(hit, t, 0.0).astype(np.float32)
    return rgb, depth


def kinect_noise(
    rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Kinect-like corruption: depth sigma 0.0012 + 0.0019 (z - 0.4)^2 m, holes at depth
    edges (jump > 4 cm + 3 % of z, dilated by a pixel, 80 % dropped), 0.3 % random
    dropouts, nothing under 0.3 m; RGB gets Gaussian noise of 2 levels."""
    import cv2

    z = depth.astype(np.float64)
    valid = z > 0
    sigma = z - 0.4  # 0.0012 + 0.0019 (z - 0.4)^2, in place
    np.square(sigma, out=sigma)
    sigma *= 0.0019
    sigma += 0.0012
    zn = rng.normal(size=z.shape)  # z + noise * sigma, in place
    zn *= sigma
    zn += z
    pad = np.pad(z, 1, mode="edge")
    jump = np.zeros_like(z)
    step = np.empty_like(z)
    for dy, dx in ((0, 1), (1, 0), (2, 1), (1, 2)):
        np.subtract(pad[dy : dy + z.shape[0], dx : dx + z.shape[1]], z, out=step)
        np.maximum(jump, np.abs(step, out=step), out=jump)
    edge = (jump > 0.04 + 0.03 * z) | ~valid
    edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    drop = (edge & (rng.uniform(size=z.shape) < 0.8)) | (rng.uniform(size=z.shape) < 0.003)
    zn = np.where(valid & ~drop & (zn > 0.3), zn, 0.0).astype(np.float32)
    noisy = rng.normal(0, 2.0, rgb.shape)
    noisy += rgb  # in place: round(rgb + noise) clipped to [0, 255]
    np.clip(np.round(noisy, out=noisy), 0, 255, out=noisy)
    return noisy.astype(np.uint8), zn


def strong_noise(
    rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Kinect noise, then worse: depth sigma tripled (0.0036 + 0.0057 (z - 0.4)^2 m in all),
    2 % more random dropouts, 6 blob holes of 4-16 px radius at 320 px wide (specular /
    dark patches),
    and RGB noise of 5 levels."""
    import cv2

    rgb, zn = kinect_noise(rgb, depth, rng)
    z = zn.astype(np.float64)
    extra = np.sqrt(8.0) * (0.0012 + 0.0019 * (z - 0.4) ** 2)  # kinect's + this = 3x sigma
    z = np.where(z > 0, z + rng.normal(size=z.shape) * extra, 0.0)
    holes = np.zeros(z.shape, np.uint8)
    H, W = z.shape
    for _ in range(6):
        c = (int(rng.integers(W)), int(rng.integers(H)))
        cv2.circle(holes, c, max(1, round(int(rng.integers(4, 17)) * W / 320)), 1, -1)
    z[(holes > 0) | (rng.uniform(size=z.shape) < 0.02)] = 0.0
    noisy = np.clip(np.round(rgb.astype(np.float64) + rng.normal(0, 4.6, rgb.shape)), 0, 255)
    return noisy.astype(np.uint8), np.where(z > 0.3, z, 0.0).astype(np.float32)


def blank_texture(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> the same view with its texture gone: a wide blur keeps only
    the smooth shading (a blank wall), plus 2 levels of sensor noise (fixed seed)."""
    import cv2

    H, W = rgb.shape[:2]
    s = 0.15 * max(H, W)
    flat = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), s, borderType=cv2.BORDER_REFLECT)
    noise = np.random.default_rng(0).normal(0, 2.0, rgb.shape)
    return np.clip(np.round(flat + noise), 0, 255).astype(np.uint8)


def _in(i: int, r: tuple[int, int] | None) -> bool:
    return r is not None and r[0] <= i < r[1]


# --------------------------------------------------------------------------- trajectories


def look_pose(pos: np.ndarray, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world (4, 4), OpenCV axes, looking along (yaw, pitch) in a z-up world."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    c, s = np.cos(roll), np.sin(roll)
    r, d = c * r + s * d, -s * r + c * d
    T = np.eye(4)
    T[:3, :3] = np.stack([r, d, f], 1)
    T[:3, 3] = pos
    return T


def look_poses(pos: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(F, 4, 4) look_pose of each row (pos (F, 3); yaw, pitch, roll (F,)), to the bit: the
    same elementwise operations on arrays."""
    cp = np.cos(pitch)
    f = np.stack([cp * np.cos(yaw), cp * np.sin(yaw), np.sin(pitch)], 1)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    d = np.cross(f, r)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r, d = c * r + s * d, -s * r + c * d
    T = np.tile(np.eye(4), (len(f), 1, 1))
    T[:, :3, :3] = np.stack([r, d, f], 2)
    T[:, :3, 3] = pos
    return T


@dataclass
class _Motion:
    """Per-agent hand-held motion parameters (fixed per seed; calibration moves sections only)."""

    dh: float
    dyaw: float
    dpitch: float
    jitter_amp: np.ndarray  # (6, 2) x y z yaw pitch roll for harmonics 2 and 3
    jitter_phase: np.ndarray  # (6, 2)


def _agent_poses(
    tour: Tour, start: float, span: float, frames: int, mo: _Motion, around: bool = False
) -> np.ndarray:
    """Out along [start, start + span] of the tour and back, as a closed loop; (F, 4, 4).

    around: instead go once around the tour (closed, span = its length) at constant speed,
    so the camera comes back to its start only at the end: drift builds up over the
    whole loop (what loop closure is for)."""
    theta = 2 * np.pi * np.arange(frames) / frames
    e = start + (span * theta / (2 * np.pi) if around else span * (1 - np.cos(theta)) / 2)
    pos, yaw, pitch = tour.at(e)
    sin = np.sin(theta)
    jit = np.zeros((frames, 6))
    for h, n in enumerate((2, 3)):
        jit += mo.jitter_amp[:, h] * np.sin(n * theta[:, None] + mo.jitter_phase[:, h])
    pos = pos + jit[:, :3]
    pos[:, 2] += mo.dh * sin
    yaw = yaw + mo.dyaw * sin + jit[:, 3]
    pitch = pitch + mo.dpitch * sin + jit[:, 4]
    return look_poses(pos, yaw, pitch, jit[:, 5])


def motion_steps(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame translation (m) and rotation angle (rad) between consecutive poses."""
    dt = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return dt, np.arccos(cos)


def _surface(scene: Scene, intr: Intrinsics, poses: np.ndarray) -> np.ndarray:
    """(P, 3) surface points the poses see, one per 2 cm voxel (first hit kept)."""
    pts = []
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    dirs = camera_dirs(intr)
    for T in poses:
        z = render_depth(scene, intr, T, dirs)
        m = z > 0
        pc = np.stack(
            [(u[m] - intr.cx) / intr.fx * z[m], (v[m] - intr.cy) / intr.fy * z[m], z[m]], 1
        )
        pts.append(mul3(pc, T[:3, :3]) + T[:3, 3])
    if not pts:
        return np.zeros((0, 3))
    p = np.concatenate(pts)
    return p[np.sort(voxel_first(p, OVERLAP_VOXEL_M))]


def voxel_first(p: np.ndarray, size: float) -> np.ndarray:
    """Indices of the first point in every occupied voxel of edge `size` (p: (N, 3), |p| < 20 km)."""
    q = np.floor(p / size).astype(np.int64) + (1 << 20)
    key = (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]
    return np.unique(key, return_index=True)[1]


def _overlap_intrinsics() -> Intrinsics:
    f = 0.5 * 120 / np.tan(np.deg2rad(35.0))
    return Intrinsics(120, 90, f, f, 59.5, 44.5)


def _views(poses: np.ndarray, max_views: int) -> np.ndarray:
    return poses[:: max(1, int(np.ceil(len(poses) / max_views)))]


def _pair_overlap(a: np.ndarray, b: np.ndarray, tree_a=None) -> float:
    """Mean over both directions of the fraction of one surface within 5 cm of the other.
    tree_a: a cKDTree of a, when the caller holds one (the bisection compares one a with
    many b)."""
    from scipy.spatial import cKDTree

    if len(a) == 0 or len(b) == 0:
        return 0.0
    r = OVERLAP_RADIUS_M
    # trees built unbalanced (2x faster, the same nearest distances)
    ab = np.mean(cKDTree(b, balanced_tree=False).query(a, distance_upper_bound=r)[0] < r)
    tree_a = cKDTree(a, balanced_tree=False) if tree_a is None else tree_a
    ba = np.mean(tree_a.query(b, distance_upper_bound=r)[0] < r)
    return float((ab + ba) / 2)


def measure_overlap(
    scene: Scene,
    trajectories: list[np.ndarray],
    intr: Intrinsics | None = None,
    max_views: int = 20,
) -> list[float]:
    """Shared viewed surface of neighbouring agents (k, k+1), one value per pair.

    The fraction of one agent's surface (points one per 2 cm voxel) that lies
    within 5 cm of the other agent's surface, averaged over both directions.
    Surfaces are sampled by rendering depth of every few poses (at most
    max_views per agent) at 120x90, 70 degrees (or intr).
    """
    intr = intr or _overlap_intrinsics()
    surf = [_surface(scene, intr, _views(P, max_views)) for P in trajectories]
    return [_pair_overlap(a, b) for a, b in zip(surf[:-1], surf[1:], strict=True)]


def agent_trajectories(scene: Scene, spec: SynthSpec) -> list[np.ndarray]:
    """Camera-to-world poses (F, 4, 4) of every agent: motion bounded by 2 cm and 2 degrees
    a frame, each a loop, neighbours' viewed areas overlapping by about spec.overlap."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, SCENES.index(spec.scene), 2]))
    F, N = spec.frames, spec.agents
    span0 = F / np.pi  # peak rate of the cosine profile is pi * span / F effort units a frame
    scale = min(1.0, span0 / 30.0)
    motions = [
        _Motion(
            dh=0.04 * scale * rng.uniform(0.7, 1.0),
            dyaw=np.deg2rad(4.0) * scale * rng.uniform(-1, 1),
            dpitch=np.deg2rad(3.0) * scale * rng.uniform(-1, 1),
            jitter_amp=np.array([0.004, 0.004, 0.003, 0.005, 0.005, 0.005])[:, None]
            * min(1.0, F / 60)
            * rng.uniform(0.5, 1.0, size=(6, 2))
            / np.array([[2.0, 3.0]]),
            jitter_phase=rng.uniform(0, 2 * np.pi, size=(6, 2)),
        )
        for _ in range(N)
    ]
    u0 = rng.uniform()
    tour = scene.tour

    def poses(k: int, start: float, span: float) -> np.ndarray:
        return _agent_poses(tour, start, span, F, motions[k], around=spec.path == "loop")

    if spec.path == "loop":
        return _loop_trajectories(spec, tour, poses, u0)
    if spec.speed_cm:
        return _speed_trajectories(spec, tour, poses, u0)

    # slowest common speed that keeps every agent inside the per-frame bounds
    span = span0 if tour.closed else min(span0, tour.length / max(1.0, (N + 1) / 2))
    for _ in range(30):
        worst = 0.0
        for k in range(N):
            dt, dr = motion_steps(poses(k, k * span, span))
            worst = max(worst, dt.max() / (0.95 * MAX_STEP_M), dr.max() / (0.95 * MAX_STEP_RAD))
        if worst <= 1.0:
            break
        span *= 0.97 / worst
    centre = span / 2 + u0 * max(0.0, tour.length - span)
    if N == 1:
        return [poses(0, centre - span / 2, span)]
    # place agents one after the other, each shifted along the tour from the previous one by
    # bisection so that the pair overlaps as asked; then centre the group and do it again
    intr = _overlap_intrinsics()
    total = N * span  # first guess: sections end to end
    for _ in range(2):
        s0 = centre - total / 2
        if not tour.closed:
            s0 = min(max(s0, 0.0), max(0.0, tour.length - total))
        starts = [s0]
        for k in range(1, N):
            prev = _surface(scene, intr, _views(poses(k - 1, starts[-1], span), 10))
            # built once for the bisection (unbalanced as in _pair_overlap)
            prev_tree = cKDTree(prev, balanced_tree=False) if len(prev) else None
            if tour.closed:  # at most an even spread around the loop
                hi = max(1.0, tour.length / (N * span))
            else:
                hi = max(0.0, (tour.length - span - starts[-1]) / span)
            lo, best = 0.0, (np.inf, hi)
            for _ in range(10):
                mid = (lo + hi) / 2
                cur = _surface(scene, intr, _views(poses(k, starts[-1] + mid * span, span), 10))
                ov = _pair_overlap(prev, cur, prev_tree)
                best = min(best, (abs(ov - spec.overlap), mid))
                lo, hi = (mid, hi) if ov > spec.overlap else (lo, mid)
            starts.append(starts[-1] + best[1] * span)
        new_total = starts[-1] + span - starts[0]
        if abs(new_total - total) < 0.25 * span:
            break
        total = new_total
    return [poses(k, st, span) for k, st in enumerate(starts)]


def _speed_trajectories(spec: SynthSpec, tour: Tour, poses, u0: float) -> list[np.ndarray]:
    """Out-and-back sections whose mean travel a frame is spec.speed_cm (the per-frame bounds
    do not apply: this is how fast the camera is asked to go); sections end to end."""
    target = spec.speed_cm / 100.0
    span = spec.frames / np.pi
    for _ in range(8):  # travel is close to linear in the span; a few fixed-point steps
        mean = float(np.mean(motion_steps(poses(0, 0.0, span))[0]))
        if mean <= 0 or abs(mean / target - 1) < 0.01:
            break
        span *= target / mean
    start = u0 * max(0.0, tour.length - span) if not tour.closed else u0 * tour.length
    if not tour.closed and spec.agents * span > tour.length:
        raise InputError(
            "--speed", f"the {spec.scene} tour is too short for {spec.agents} agents at this speed"
        )
    return [poses(k, start + k * span, span) for k in range(spec.agents)]


def _loop_trajectories(spec: SynthSpec, tour: Tour, poses, u0: float) -> list[np.ndarray]:
    """Every agent once around the closed tour, starts spread evenly (overlap not planned)."""
    if not tour.closed:
        raise InputError("--path", f"the {spec.scene} tour is open; a loop needs room or corridor")
    starts = [(u0 + k / spec.agents) * tour.length for k in range(spec.agents)]
    trajs = [poses(k, st, tour.length) for k, st in enumerate(starts)]
    worst = 0.0
    for P in trajs:
        dt, dr = motion_steps(np.concatenate([P, P[:1]]))  # the step back to the start too
        worst = max(worst, dt.max() / MAX_STEP_M, dr.max() / MAX_STEP_RAD)
    if worst > 1.0:
        need = int(np.ceil(spec.frames * worst / 0.95))
        raise InputError(
            "--frames", f"one loop of the {spec.scene} tour needs at least {need} frames"
        )
    return trajs


# --------------------------------------------------------------------------- writing


@dataclass
class SynthResult:
    """What generate() wrote and measured."""

    out_dir: Path
    agent_dirs: list[Path]
    frames: int
    intrinsics: Intrinsics
    overlaps: list[float]  # neighbour pairs (k, k+1), see measure_overlap
    mean_step_cm: float
    max_step_cm: float
    mean_step_deg: float
    max_step_deg: float
    depth_range_m: tuple[float, float]  # 5th and 95th percentile of valid depth
    triangles: int
    seconds: float


def _clear_previous_output(out: Path) -> None:
    """Make `out` ready: absent, empty, or an earlier synth output (whose files are removed).

    Anything else is an InputError: nothing but what generate() writes is deleted.
    """
    import re
    import shutil

    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(out, "output exists and is not a folder")
    ours = {"mesh.ply", "cam.json"}
    agent_files = {"results", "traj.txt", "cam.json"}
    entries = list(out.iterdir())
    for e in entries:
        if e.name in ours and e.is_file():
            continue
        if re.fullmatch(r"agent\d+", e.name) and e.is_dir():
            if {c.name for c in e.iterdir()} <= agent_files:
                continue
        raise InputError(out, f"not empty and {e.name} is not from mcnd synth; use a new folder")
    for e in entries:
        if e.is_dir():
            shutil.rmtree(e)
        else:
            e.unlink()


def _render_agent(
    spec: SynthSpec,
    out: Path,
    poses: np.ndarray,
    seed: np.random.SeedSequence,
    scene: Scene | None = None,
) -> list[np.ndarray]:
    """Render one agent's frames (poses (F, 4, 4)) with its noise seed into `out` (Replica
    layout); returns depth samples of every 5th frame. scene None: build it from spec
    (a worker process). BLAS runs one thread here: albedo's skinny matrix products
    (N x 3 by 3 x 16) cost 10x more CPU with OpenBLAS's threads spinning on shared cores."""
    from threadpoolctl import threadpool_limits

    from mcnd.data.replica import REPLICA_DEPTH_SCALE, ReplicaWriter
    from mcnd.o3d import skip_open3d_ml

    skip_open3d_ml()
    if scene is None:
        scene = _worker_scene(spec)
    intr = spec.intrinsics()
    rng = np.random.default_rng(seed)
    depths = []
    dirs = camera_dirs(intr)
    with threadpool_limits(1, user_api="blas"), ReplicaWriter(out, intr, REPLICA_DEPTH_SCALE) as w:
        n = 0
        for i, T in enumerate(poses):
            if _in(i, spec.cut):
                continue
            rgb, depth = render(scene, intr, T, dirs)
            if spec.noise == "kinect":
                rgb, depth = kinect_noise(rgb, depth, rng)
            elif spec.noise == "strong":
                rgb, depth = strong_noise(rgb, depth, rng)
            if _in(i, spec.blank):
                rgb = blank_texture(rgb)
            if _in(i, spec.zero_depth):
                depth = np.zeros_like(depth)
            if i % 5 == 0:
                depths.append(depth[depth > 0][::7])
            w.write(Frame(n, n / FPS, rgb, depth, T))
            n += 1
    return depths


_WORKER_SCENE: tuple[bytes, Scene] | None = None  # a worker process's scene, by pickled spec


def _worker_scene(spec: SynthSpec) -> Scene:
    """build_scene(spec), kept for the next call with the same spec (a worker process:
    _warm_worker made it while the parent planned the trajectories)."""
    import pickle

    global _WORKER_SCENE
    key = pickle.dumps(spec)
    if _WORKER_SCENE is None or _WORKER_SCENE[0] != key:
        _WORKER_SCENE = (key, build_scene(spec))
    return _WORKER_SCENE[1]


def _warm_worker(spec: SynthSpec) -> None:
    """A worker's start-up (imports, its scene) done while the parent plans the trajectories
    on one core: the other core is idle then."""
    import threadpoolctl  # noqa: F401  (what _render_agent imports)

    from mcnd.data import replica  # noqa: F401
    from mcnd.o3d import skip_open3d_ml

    skip_open3d_ml()
    _worker_scene(spec)


def generate(out_dir: str | Path, spec: SynthSpec, workers: int | None = None) -> SynthResult:
    """Build the scene, plan the agents, render and write every agent in the Replica layout,
    the GT mesh (mesh.ply, vertex colours) and cam.json into out_dir.

    out_dir must be new, empty, or an earlier synth output (which is replaced). workers:
    processes rendering the agents side by side (None: one an agent, at most the CPUs
    and 4, when an agent has PARALLEL_MIN_PIXELS to render; 1: all in this process);
    the files are the same either way."""
    import open3d as o3d

    from mcnd.data.replica import REPLICA_DEPTH_SCALE, write_cam_json

    t0 = time.perf_counter()
    spec.validate()
    out = Path(out_dir)
    _clear_previous_output(out)
    out.mkdir(parents=True, exist_ok=True)
    if workers is None:  # a worker costs about 1.5 s CPU to start: only for long renders
        big = spec.frames * spec.width * spec.height >= PARALLEL_MIN_PIXELS
        workers = min(spec.agents, os.cpu_count() or 1, 4) if big else 1
    pool = None
    if workers > 1 and spec.agents > 1:
        # each agent's frames depend only on its poses and its own seed: one process an
        # agent (spawned: a fresh open3d; a worker builds the same scene again) gives the
        # same files as one after the other, in about 1/workers of the wall time. The
        # workers start (imports, their scene) while this process plans the trajectories
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
        for _ in range(workers):
            pool.submit(_warm_worker, spec)
    try:
        scene = build_scene(spec)
        trajs = agent_trajectories(scene, spec)
        intr = spec.intrinsics()
        seeds = np.random.SeedSequence([spec.seed, SCENES.index(spec.scene), 3]).spawn(spec.agents)
        dirs = [out / f"agent{k + 1}" for k in range(spec.agents)]
        jobs = [(spec, dirs[k], trajs[k], seeds[k]) for k in range(spec.agents)]
        # the workers render (map submits every job now) while this process writes the GT
        # mesh and measures the overlaps (0.3-0.5 s it used to spend after the workers)
        rendering = None if pool is None else pool.map(_render_agent, *zip(*jobs, strict=True))
        write_cam_json(out / "cam.json", intr, REPLICA_DEPTH_SCALE)
        o3d.io.write_triangle_mesh(str(out / "mesh.ply"), scene.mesh(), write_ascii=False)
        overlaps = measure_overlap(scene, trajs) if spec.agents > 1 else []
        if rendering is not None:
            parts = list(rendering)
        else:
            parts = [_render_agent(*job, scene=scene) for job in jobs]
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    depths = [d for part in parts for d in part]
    steps = [motion_steps(P) for P in trajs]
    dt = np.concatenate([s[0] for s in steps])
    dr = np.rad2deg(np.concatenate([s[1] for s in steps]))
    alld = np.concatenate(depths) if depths else np.zeros(1)
    return SynthResult(
        out_dir=out,
        agent_dirs=dirs,
        frames=spec.frames - (spec.cut[1] - spec.cut[0] if spec.cut else 0),
        intrinsics=intr,
        overlaps=overlaps,
        mean_step_cm=float(dt.mean() * 100),
        max_step_cm=float(dt.max() * 100),
        mean_step_deg=float(dr.mean()),
        max_step_deg=float(dr.max()),
        depth_range_m=(float(np.percentile(alld, 5)), float(np.percentile(alld, 95))),
        triangles=len(scene.triangles),
        seconds=time.perf_counter() - t0,
    )
