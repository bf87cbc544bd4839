"""The camera tracker: DIS flow + dense bundle adjustment over a keyframe
graph, with intra-agent loop closure. Implements mcnd.types.PoseSource.

Per frame: flow between the reference keyframe and the frame (initialised by
the rigid flow of the predicted pose), a motion-only solve of the frame's pose,
and a keyframe decision (mean flow >= kf_flow_px). At a decision an older
keyframe that already sees the view (the camera came back: rigid flow below
revisit_flow x kf_flow_px, its own motion-only pose ok and within
revisit_max_shift of the reference's) becomes the reference instead of a new
keyframe (`_revisit`). A new keyframe gets flow edges to the reference and its
covisible window neighbours, a window BA (oldest window keyframe fixed), and a
loop check against historical keyframes.

The flow (DIS, then Lucas-Kanade on the grid) underestimates motion by
about 0.5 % on smooth textures, which biased translation by 1-1.5 %; a
dense photometric term (depth fixed at the sensor's, pose block only, so
the Schur elimination is unchanged) rides along in the motion-only and
window solves (photo_weight; 0 turns it off) and removes that bias; the
global BA after a loop closure carries it too (without it, the global BA
pulls the poses back to the flow's bias).

Loop edges are kept sparse: a revisit gets one loop edge pair every
loop_spacing keyframes (at both ends), so the bounded loop-edge budget
(max_loop_edges) lasts for long sequences instead of filling up on the
first revisit.

Frames are stored relative to their reference keyframe, so `trajectory()`
follows every later keyframe refinement (re-anchoring). The first camera is
the origin (identity), unless init="gt" asks for the first frame's GT pose
(for comparisons in the GT frame; the evaluation's alignment makes it
irrelevant otherwise).

Memory: every keyframe is kept (loops, the global BA, relocalisation), no cap;
revisits keep their number to what covers the views at revisit_flow x
kf_flow_px: a camera touring one room adds fewer on each lap (at revisit_flow 3
none after the first on bench/soak.py's tours, but the mapper's keyframe store,
which holds the tracker's keyframes, then covers less: map completion 1.47 ->
1.77 cm on one of them; at 2, the default, 1.49). In the window a keyframe
holds its raw images and the derived float32 ones (photometric, depth term:
~0.6 MB at 160x120); once out of it, its rgb and depth (mm) as PNG, its small
float32 depth and grid arrays (~88 kB at 160x120 on the soak's scene, about 4x
at 320x240; was ~140 kB), and its edges in the flow's float32 (3.6 kB an edge
at 160x120, was 7.2); what is dropped is rebuilt bit for bit when a loop, the
global BA or relocalisation needs it. With a spill file (tracking.spill, the
default) those PNGs, the small depth, the per-point arrays (z_prior /
prior_valid, the photometric points' ref / z / valid: one stack each) and the
edges' flow (target and weight, one stack) are on disk, read back bit for bit
on use: an old keyframe holds a few handles in memory, and the tracker's only
per-keyframe memory is its row of G and z (~2.5 kB at 160x120).
The records (_Keyframe, _PhotoFrame, _Edge) have __slots__ (no __dict__ each).
The derived images of the keyframes just out of the window (which the next
window BAs fix, joined by edges) stay in a small LRU (_RebuiltImages, 2 x
window images, ~9 MB at 320x240) instead of being rebuilt in every BA.

Failure detection and recovery (mcnd.tracking.recovery): every frame's pose
is judged on the flow's inlier share, the depth agreement of the warped
keyframe and a physical speed bound (max_speed_m_s, max_rot_deg_s over the
time since the last accepted pose). A frame that passes is "ok": it feeds
the constant-velocity prediction and may become a keyframe. One that does
not is retried with a second estimator on the same frame (Open3D RGB-D
odometry against the keyframe, at the flow resolution); a pose from it that
passes the depth check and the bound is "weak" (kept, never a keyframe,
never extrapolated). When that fails too the frame is relocalised against
earlier keyframes (ORB + 3-D RANSAC, refined by the odometry, checked by
depth agreement), else it is "lost" and keeps the last accepted pose. On
the first accepted frame after a lost stretch the stretch's poses are
interpolated between its two ends (TrackResult.interpolated says which).
"""

from __future__ import annotations

from array import array
from collections import OrderedDict
from dataclasses import MISSING, dataclass, field, fields, replace

import cv2
import numpy as np
import torch

from mcnd.config import TrackingConfig
from mcnd.errors import InputError
from mcnd.geometry import se3
from mcnd.tracking import dba, native_ba
from mcnd.tracking.covisibility import rigid_flow
from mcnd.tracking.flow import (
    DenseFlow,
    FlowImage,
    GridFlow,
    photometric_image,
    rigid_dense_flow,
)
from mcnd.tracking.loop import (
    appearance_candidates,
    global_solve,
    keyframe_path,
    loop_candidates,
    loop_correction,
)
from mcnd.tracking.recovery import (
    Features,
    MotionModel,
    cloud,
    depth_agreement,
    icp,
    interpolate_pose,
    match_rigid,
    orb_features,
    rgbd_odometry,
    sample_depth,
    step_within_bound,
    texture_share,
)
from mcnd.tracking.spill import Spilled, SpillFile
from mcnd.types import Frame, Intrinsics, TrackQuality, TrackResult

# tracking.kf_flow_px is in pixels of a frame this wide (the flow a keyframe needs scales
# with the image: the same camera motion at any resolution)
KF_FLOW_WIDTH = 320


_PNG_PARAMS = [
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_FILTER,
    cv2.IMWRITE_PNG_FILTER_UP,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_RLE,
]


@dataclass
class _Png:
    """An image held losslessly as PNG bytes ((H, W, 3) uint8 or (H, W) uint16; about
    2 / 3 and 3 / 5 of the raw bytes on the synthetic scenes); array() gives it back bit
    for bit."""

    data: bytes

    @classmethod
    def of(cls, a: np.ndarray) -> _Png:
        # level 1, the "up" filter on every row and zlib's RLE strategy: a 320x240 rgb + depth
        # pair of the room in 6.6 ms (decode 3.3) against 15.7 (4.8) at level 1 with libpng's
        # adaptive filters, for the same bytes (0.60 / 0.70 of raw, was 0.58 / 0.73); level 0
        # would be 0.6 ms for all the raw bytes
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(a), _PNG_PARAMS)
        if not ok:
            raise ValueError(f"cannot PNG-encode a {a.dtype} {a.shape} image")
        return cls(buf.tobytes())

    def array(self) -> np.ndarray:
        return cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_UNCHANGED)


def _unpacked(a):
    return a.array() if isinstance(a, _Png | Spilled) else a


def _nbytes(a) -> int:
    if isinstance(a, _Png):
        return len(a.data)
    if isinstance(a, Spilled):  # on disk, not in memory
        return 0
    if isinstance(a, torch.Tensor):
        return a.numel() * a.element_size()
    return 0 if a is None else int(a.nbytes)


def _slots_setstate(obj, state) -> None:
    """__setstate__ of the slotted records below: a pickle of this version ((None, slots))
    or of one before __slots__ (a plain __dict__ dict: a resume state written by an older
    mcnd); fields it lacks keep their defaults."""
    if isinstance(state, tuple) and len(state) == 2 and state[0] is None:
        state = state[1]
    if not isinstance(state, dict):
        raise TypeError(f"{type(obj).__name__}: unknown pickled state {type(state).__name__}")
    for f in fields(obj):
        if f.name in state:
            setattr(obj, f.name, state[f.name])
        elif f.default is not MISSING:
            setattr(obj, f.name, f.default)
        else:
            raise TypeError(f"{type(obj).__name__}: pickled state without {f.name}")


def _rows(x, dev, n: int) -> tuple[torch.Tensor, ...]:
    """The n rows of a spilled (or restored, in memory) stack of per-point arrays, on dev."""
    t = x.value() if isinstance(x, Spilled) else x
    t = t.to(dev)
    return tuple(t[i] for i in range(n))


@dataclass(slots=True)
class _Keyframe:
    """A keyframe of the tracker. Out of the window (`pack`) it keeps only what loops, the
    global BA and relocalisation read, in compact form: no flow images (rebuilt from rgb),
    rgb and depth_mm as PNG, no derived images (see _PhotoFrame), no ICP cloud; with a
    spill file those PNGs, depth_small and its per-point arrays (z_prior, prior_valid, the
    photometric points) are on disk (spill.Spilled), read back bit for bit on use: what
    such a keyframe holds in memory is a few small handles, whatever the resolution."""

    frame_index: int
    image: FlowImage | None  # grey images for flow (None out of the window: Tracker._image)
    depth_small: np.ndarray | Spilled  # (h, w) float32 m at flow resolution (`depth()`)
    z_prior: torch.Tensor | None  # (M,) inverse depth from the sensor (None spilled: `prior`)
    prior_valid: torch.Tensor | None  # (M,) bool (None when spilled)
    photo: _PhotoFrame | None = None
    orb: Features | None = None  # relocalisation features, made on first use
    cloud: object | None = None  # open3d cloud for the ICP fallback, made on first use
    texture: float = 1.0  # recovery.texture_share of its image
    spilled_prior: Spilled | torch.Tensor | None = None  # (2, M) [z_prior; prior_valid]

    __setstate__ = _slots_setstate

    def pack(self, spill: SpillFile | None = None) -> None:
        """It left the window: drop what is rebuilt, identical, on use; PNG its images
        (only with a photometric frame: the flow images come from its rgb); with a spill
        file, move those PNGs, depth_small and the per-point arrays there (read back bit
        for bit on use)."""
        if self.photo is not None:
            self.photo.pack(spill)
            self.image = None
        self.cloud = None
        if spill is None:
            return
        if isinstance(self.depth_small, np.ndarray):
            self.depth_small = Spilled.raw(spill, self.depth_small)
        if self.z_prior is not None:  # float64 rows: the bools as 0 / 1, exact
            zp = self.z_prior
            self.spilled_prior = torch.stack([zp, self.prior_valid.to(zp.dtype)])
            self.z_prior = self.prior_valid = None
        if isinstance(self.spilled_prior, torch.Tensor):
            self.spilled_prior = Spilled.raw(spill, self.spilled_prior)

    def prior(self, dev) -> tuple[torch.Tensor, torch.Tensor]:
        """(z_prior (M,), prior_valid (M,) bool) on dev (read back when spilled)."""
        if self.z_prior is not None:
            return self.z_prior, self.prior_valid
        zp, pv = _rows(self.spilled_prior, dev, 2)
        return zp, pv != 0

    def depth(self) -> np.ndarray:
        """depth_small as an array (read back when spilled)."""
        return _unpacked(self.depth_small)

    def nbytes(self) -> int:
        """Bytes of the images and arrays it holds in memory (its edges are the tracker's)."""
        n = _nbytes(self.depth_small) + _nbytes(self.z_prior) + _nbytes(self.prior_valid)
        n += _nbytes(self.spilled_prior)
        if self.image is not None:
            n += _nbytes(self.image.small) + (
                0 if self.image.full is self.image.small else _nbytes(self.image.full)
            )
        if self.photo is not None:
            n += self.photo.nbytes()
        return n


@dataclass(slots=True)
class _PhotoFrame:
    """A frame's data for the photometric term: rgb (H, W, 3) uint8, from which
    `image` (3, H * W) float32 [grey, du, dv] planes are derived (kept only while the
    keyframe is in the window: 4x the bytes of rgb; rebuilt, identical, when
    a loop or the global BA needs it); ref, z: (P,) grey and sensor inverse
    depth at the photometric points; valid (P,). Out of the window rgb and
    depth_mm are PNG bytes (`pack`; `rgb_image()` reads either form) and, with a spill
    file, ref, z and valid one spilled (3, P) stack (`points()` reads either form)."""

    rgb: np.ndarray | _Png | Spilled
    image: torch.Tensor | None
    ref: torch.Tensor | None  # None when spilled (`points`)
    z: torch.Tensor | None
    valid: torch.Tensor | None
    depth_mm: np.ndarray | _Png | Spilled | None = None  # (H, W) uint16 sensor depth (mm)
    geo: torch.Tensor | None = None  # its depth_gradient_image, kept like `image`
    spilled_points: Spilled | torch.Tensor | None = None  # (3, P) [ref; z; valid]

    __setstate__ = _slots_setstate

    def points(self, dev) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(ref, z, valid (bool)), each (P,), on dev (read back when spilled)."""
        if self.ref is not None:
            return self.ref, self.z, self.valid
        ref, z, valid = _rows(self.spilled_points, dev, 3)
        return ref, z, valid != 0

    def nbytes(self) -> int:
        """Bytes of the images and arrays it holds in memory."""
        parts = (self.rgb, self.image, self.ref, self.z, self.valid, self.depth_mm, self.geo)
        return sum(_nbytes(a) for a in parts) + _nbytes(self.spilled_points)

    def rgb_image(self) -> np.ndarray:
        return _unpacked(self.rgb)

    def pack(self, spill: SpillFile | None = None) -> None:
        """Drop the derived images, hold rgb and depth_mm as PNG (lossless), in the
        spill file when one is given."""
        self.image = self.geo = None
        if isinstance(self.rgb, np.ndarray):
            self.rgb = _Png.of(self.rgb)
        if isinstance(self.depth_mm, np.ndarray):
            self.depth_mm = _Png.of(self.depth_mm)
        if spill is not None:
            if isinstance(self.rgb, _Png):
                self.rgb = Spilled.png(spill, self.rgb.data)
            if isinstance(self.depth_mm, _Png):
                self.depth_mm = Spilled.png(spill, self.depth_mm.data)
            if self.ref is not None:  # float64 rows: valid as 0 / 1, exact
                r = self.ref
                self.spilled_points = torch.stack([r, self.z.to(r.dtype), self.valid.to(r.dtype)])
                self.ref = self.z = self.valid = None
            if isinstance(self.spilled_points, torch.Tensor):
                self.spilled_points = Spilled.raw(spill, self.spilled_points)

    def geo_image(self, keep: bool = True) -> torch.Tensor | None:
        """The depth term's image of this frame (None without depth); keep: hold it for the
        next use (a window keyframe) or not (the global BA over all keyframes)."""
        if self.geo is not None or self.depth_mm is None:
            return self.geo
        g = dba.depth_gradient_image(_unpacked(self.depth_mm).astype(np.float32) * 1e-3)
        if keep:
            self.geo = g
        return g


@dataclass(slots=True)
class _Edge:
    """A flow edge, target and weight in the flow's own dtype (float32 from DenseFlow:
    half the bytes of the BA's float64; _stack_edges converts, exactly); once both its
    keyframes left the window, one spilled (M, 3) [target | weight] (`tensors`)."""

    target: torch.Tensor | None  # (M, 2) (None when spilled)
    weight: torch.Tensor | None  # (M,)
    loop: bool = False
    rel: torch.Tensor | None = None  # loop edges: measured G_j G_i^-1 (4, 4)
    spilled: Spilled | torch.Tensor | None = None  # (M, 3) target and weight, side by side

    __setstate__ = _slots_setstate

    def pack(self, spill: SpillFile | None) -> None:
        """Both its keyframes left the window: target and weight to the spill file."""
        if spill is None:
            return
        if self.target is not None:  # both float32 from DenseFlow (else the wider one)
            dt = torch.promote_types(self.target.dtype, self.weight.dtype)
            self.spilled = torch.cat([self.target.to(dt), self.weight[:, None].to(dt)], 1)
            self.target = self.weight = None
        if isinstance(self.spilled, torch.Tensor):
            self.spilled = Spilled.raw(spill, self.spilled)

    def tensors(self, dev) -> tuple[torch.Tensor, torch.Tensor]:
        """(target, weight) in memory on dev (read back when spilled)."""
        if self.target is not None:
            return self.target, self.weight
        tw = (self.spilled.value() if isinstance(self.spilled, Spilled) else self.spilled).to(dev)
        return tw[:, :2], tw[:, 2]

    def nbytes(self) -> int:
        """Bytes of the tensors it holds in memory."""
        return sum(_nbytes(a) for a in (self.target, self.weight, self.rel, self.spilled))


class _RebuiltImages:
    """Derived images (photometric, depth term) of keyframes out of the window, by (kind,
    keyframe id), at most `capacity` of them (the least recently used goes): a keyframe's
    are handed over when it leaves the window, and rebuilds land here too. The keyframes
    just out of the window stay joined to it by edges and are fixed in the next window
    BAs, which rebuilt their images (PNG decode, filters) in every BA. A rebuild gives the
    same values bit for bit, so this changes no result, only the time; it holds at most
    capacity images (~0.9 MB each at 320x240). hits / misses: lookups served / rebuilt."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self._d: OrderedDict[tuple[str, int], torch.Tensor] = OrderedDict()
        self.hits = self.misses = 0

    def get(self, kind: str, kid: int | None, make) -> torch.Tensor:
        key = (kind, kid)
        if key in self._d:
            self._d.move_to_end(key)
            self.hits += 1
            return self._d[key]
        self.misses += 1
        t = make()
        if kid is not None:
            self.put(kind, kid, t)
        return t

    def put(self, kind: str, kid: int, t: torch.Tensor) -> None:
        self._d[(kind, kid)] = t
        self._d.move_to_end((kind, kid))
        while len(self._d) > self.capacity:
            self._d.popitem(last=False)

    def clear(self) -> None:
        self._d.clear()


class _FrameLog:
    """Per tracked frame: its reference keyframe and G_t G_kf^-1 (w2c relative to that
    keyframe's), in two arrays grown by doubling: (n,) int64 and (n, 4, 4) float64, no
    Python objects a frame (a list of (int, array) tuples held two for the whole run).
    log[i] -> (ref, rel) and log[i] = (ref, rel) as the list did; pickles as the arrays."""

    __slots__ = ("n", "ref", "rel")

    def __init__(self, ref: np.ndarray | None = None, rel: np.ndarray | None = None):
        self.n = 0 if ref is None else len(ref)
        self.ref = np.zeros(0, np.int64) if ref is None else np.array(ref, np.int64)
        self.rel = np.zeros((0, 4, 4)) if rel is None else np.array(rel, np.float64)

    @classmethod
    def of(cls, frames) -> _FrameLog:
        """From a _FrameLog or the list of (ref, rel) an older resume state holds."""
        if isinstance(frames, _FrameLog):
            return cls(*frames.arrays())
        if not frames:
            return cls()
        return cls([k for k, _ in frames], np.stack([r for _, r in frames]))

    def __len__(self) -> int:
        return self.n

    def _index(self, i: int) -> int:
        j = i + self.n if i < 0 else i
        if not 0 <= j < self.n:
            raise IndexError(f"frame {i} of {self.n}")
        return j

    def __getitem__(self, i: int) -> tuple[int, np.ndarray]:
        j = self._index(i)
        return int(self.ref[j]), self.rel[j]

    def __setitem__(self, i: int, v: tuple[int, np.ndarray]) -> None:
        j = self._index(i)
        self.ref[j], self.rel[j] = v

    def append(self, item: tuple[int, np.ndarray]) -> None:
        ref, rel = item
        if self.n == len(self.ref):
            cap = max(256, 2 * self.n)
            self.ref = np.resize(self.ref, cap)
            self.rel = np.concatenate([self.rel[: self.n], np.zeros((cap - self.n, 4, 4))])
        self.ref[self.n], self.rel[self.n] = ref, rel
        self.n += 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(n,) refs and (n, 4, 4) relative poses (views)."""
        return self.ref[: self.n], self.rel[: self.n]

    def nbytes(self) -> int:
        """Bytes of the frames held (not the spare capacity)."""
        return self.n * (self.ref.itemsize + 16 * self.rel.itemsize)

    def __getstate__(self):
        return self.arrays()

    def __setstate__(self, state) -> None:
        ref, rel = state
        self.n, self.ref, self.rel = len(ref), np.array(ref, np.int64), np.array(rel, np.float64)


class _Rows:
    """(K, ...) tensor rows in a buffer grown by an eighth (at least 64 rows): `view()` the
    K rows (a view: writes to it go to the buffer), `append(row)` copies one row in (the
    whole is copied only when the capacity grows: torch.cat'ing a row onto the tensor at
    every keyframe copied all K rows each time; an eighth, not a doubling, keeps the spare
    rows small: z is ~2.5 kB a keyframe at 160x120), `set(t)` replaces all rows (copied
    in, same bits)."""

    __slots__ = ("buf", "n")

    def __init__(self, t: torch.Tensor):
        self.buf, self.n = t, int(t.shape[0])

    def view(self) -> torch.Tensor:
        return self.buf[: self.n]

    def set(self, t: torch.Tensor) -> None:
        b = self.buf
        same = t.shape[1:] == b.shape[1:] and t.dtype == b.dtype and t.device == b.device
        if same and t.shape[0] <= b.shape[0]:
            b[: t.shape[0]] = t
            self.n = int(t.shape[0])
        else:
            self.buf, self.n = t, int(t.shape[0])

    def append(self, row: torch.Tensor) -> None:
        b = self.buf
        if self.n == b.shape[0]:
            cap = self.n + max(64, self.n // 8)
            nb = torch.empty((cap, *b.shape[1:]), dtype=b.dtype, device=b.device)
            nb[: self.n] = b[: self.n]
            self.buf = b = nb
        b[self.n] = row
        self.n += 1


def _cat_rows(parts, n: int, dev) -> torch.Tensor:
    """torch.cat along the last dimension of n equal-shaped (..., R) tensors (the images'
    (C, H * W) planes) from an iterator, on dev, filled one at a time: an image rebuilt for
    the global BA is dropped before the next one is made (a list and its cat held every
    frame twice: 700 MB of photometric images at 382 keyframes)."""
    out = None
    for k, t in enumerate(parts):
        R = t.shape[-1]
        if out is None:
            out = torch.empty((*t.shape[:-1], n * R), dtype=t.dtype, device=dev)
        out[..., k * R : (k + 1) * R] = t
    return out


@dataclass
class TrackerStats:
    """Counts reported by the tracker."""

    frames: int = 0
    keyframes: int = 0
    edges: int = 0
    loop_edges: int = 0
    loop_closures: int = 0
    global_solves: int = 0
    loop_log: list[tuple[int, int, float, float]] = field(default_factory=list)
    appearance_checks: int = 0  # descriptor candidates checked by ORB + RANSAC
    appearance_loops: int = 0  # loop edge pairs those checks added
    ok: int = 0
    weak: int = 0
    lost: int = 0
    fallbacks: int = 0  # frames whose pose came from the second estimator
    relocalisations: int = 0
    recoveries: int = 0  # lost stretches ended by an accepted frame
    interpolated: int = 0  # lost frames re-solved by interpolation
    longest_lost: int = 0  # frames in the longest lost stretch
    reinitialisations: int = 0  # restarts at the last accepted pose after a long loss
    revisits: int = 0  # keyframe decisions answered by an older keyframe (no new one)


def _depth_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) float depth (m; 0, nan or inf invalid) -> uint16 millimetres (0 invalid)."""
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16)


def _without_image(photo: _PhotoFrame | None) -> _PhotoFrame | None:
    """The photometric frame without its derived image (4x the bytes of rgb; rebuilt,
    identical, from rgb)."""
    return None if photo is None else replace(photo, image=None, geo=None)


@dataclass
class TrackerSnapshot:
    """The tracker's state between two frames (Tracker.snapshot / restore)."""

    kfs: list[_Keyframe]
    G: torch.Tensor  # (K, 4, 4) keyframe w2c
    z: torch.Tensor  # (K, M) keyframe inverse depths
    edges: dict[tuple[int, int], _Edge]
    frames: _FrameLog | list[tuple[int, np.ndarray]]  # (reference kf, G_t G_kf^-1) a frame
    motion: MotionModel | None
    base_frame: int
    ref: int
    lost: list[int]
    states: list[str]
    stats: TrackerStats
    anchors: set[int]
    kf_frame: list[int]
    desc: np.ndarray | None = None  # (K, D) uint8 keyframe descriptors (None: an older state)


class Tracker:
    """Flow + DBA tracker (see the module docstring). Build with `make_tracker`."""

    def __init__(
        self,
        intrinsics: Intrinsics,
        flow: DenseFlow,
        *,
        stride: int = 8,
        kf_flow_px: float = 4.0,
        window: int = 8,
        alpha: float = 0.05,
        iters: int = 4,
        motion_iters: int = 4,
        huber_px: float = 1.0,
        neighbours: int = 3,
        loop_closure: bool = True,
        loop_radius: int = 10,
        loop_max_flow_px: float = 40.0,
        loop_min_inliers: float = 0.5,
        max_loop_edges: int = 200,
        loop_spacing: int = 1,
        global_ba_iters: int = 2,
        global_ba_max_keyframes: int = 1000,
        loop_appearance: int = 2,
        loop_drift: float = 0.03,
        loop_max_angle_deg: float = 60.0,
        loop_min_similarity: float = 0.0,
        loop_min_correction: tuple[float, float] = (0.005, 0.2),
        revisit_candidates: int = 0,
        revisit_flow: float = 2.0,
        revisit_max_shift: tuple[float, float] = (0.005, 0.2),
        photo_weight: float = 0.0,
        photo_stride: int = 4,
        init: str = "identity",
        max_speed_m_s: float = 4.0,
        max_rot_deg_s: float = 360.0,
        fps: float = 30.0,
        ok_inliers: float = 0.35,
        ok_agreement: float = 0.9,
        min_depth_valid: float = 0.2,
        fallback: bool = True,
        relocalise: bool = True,
        reloc_candidates: int = 12,
        reloc_min_inliers: int = 25,
        icp_min_fitness: float = 0.6,
        icp_min_conditioning: float = 0.01,
        photo_depth_px: int = 1,
        geo_weight: float = 0.0,
        geo_sigma_m: float = 0.0,
        motion_tol: float = 1e-6,
        reinit_after: int = 15,
        min_texture: float = 0.25,
        spill: bool = False,
        spill_dir: str = "",
        device: str = "cpu",
    ):
        # out-of-window keyframes' PNGs and flow-size depth go to an unlinked file there
        self.spill = SpillFile(spill_dir) if spill else None
        self.icp_min_fitness = icp_min_fitness
        self.anchor_fitness = 0.75
        self.min_texture = min_texture
        self.icp_min_conditioning = icp_min_conditioning
        self.photo_depth_px = photo_depth_px  # photometric points' depth: a window's median
        self.geo_weight = geo_weight  # depth term of the window BA (0: off)
        self.geo_sigma_m = geo_sigma_m  # its weight is for residuals of this sigma (0: fixed)
        self.motion_tol = motion_tol  # motion-only solve: stop once a step is this small
        self.reinit_after = reinit_after
        self._anchors: set[int] = set()  # keyframes made from weak frames: fixed, not mapped
        # keyframe -> number of the frame it was made from (a column: no int object a keyframe)
        self._kf_frame = array("q")
        if init not in ("identity", "gt"):
            raise ValueError(f"init must be identity or gt, got {init!r}")
        self.init = init
        self.max_speed_m_s, self.max_rot_deg_s, self.fps = max_speed_m_s, max_rot_deg_s, fps
        self.ok_inliers, self.ok_agreement = ok_inliers, ok_agreement
        self.min_depth_valid = min_depth_valid
        self.fallback, self.relocalise = fallback, relocalise
        self.reloc_candidates, self.reloc_min_inliers = reloc_candidates, reloc_min_inliers
        self.intr = intrinsics
        self.flow = flow
        self.kf_flow_px = kf_flow_px
        self.window = window
        self.alpha = alpha
        self.iters = iters
        self.motion_iters = motion_iters
        self.huber_px = huber_px
        self.neighbours = neighbours
        self.loop_closure = loop_closure
        self.loop_radius = loop_radius
        self.loop_max_flow_px = loop_max_flow_px
        self.loop_min_inliers = loop_min_inliers
        self.max_loop_edges = max_loop_edges
        self.loop_spacing = loop_spacing
        self.global_ba_iters = global_ba_iters
        self.global_ba_max_keyframes = global_ba_max_keyframes
        self.loop_appearance = loop_appearance  # descriptor candidates a keyframe (0: off)
        self.loop_drift = loop_drift  # their reach: m per m of path travelled since them
        self.loop_max_angle_deg = loop_max_angle_deg
        self.loop_min_similarity = loop_min_similarity
        self._desc = np.zeros((0, 0), np.uint8)  # (capacity, D) keyframe descriptors
        self.loop_min_correction = loop_min_correction
        self.revisit_candidates = revisit_candidates  # older keyframes tried before adding one
        self.revisit_flow = revisit_flow  # their flow limit, x kf_flow_px
        self.revisit_max_shift = revisit_max_shift  # (m, deg) their pose vs the reference's
        self.dev = torch.device(device)
        self.dt = torch.float64
        W, H = intrinsics.width, intrinsics.height
        v, u = np.meshgrid(
            np.arange(stride // 2, H, stride), np.arange(stride // 2, W, stride), indexing="ij"
        )
        self.grid_np = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
        self.grid = torch.tensor(self.grid_np, dtype=self.dt, device=self.dev)
        self.cam = dba.Camera(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        self.rays = self.cam.rays(self.grid)
        self.photo_weight = photo_weight
        ps = photo_stride
        v, u = np.meshgrid(np.arange(ps // 2, H, ps), np.arange(ps // 2, W, ps), indexing="ij")
        self.photo_px = np.stack([u.ravel(), v.ravel()], 1).astype(np.int64)
        self.photo_rays = self.cam.rays(torch.tensor(self.photo_px, dtype=self.dt, device=self.dev))
        fw, fh = round(W * flow.scale), round(H * flow.scale)
        self.flow_size = (fw, fh)
        self.K_small = intrinsics.scaled(fw, fh).K
        self.kfs: list[_Keyframe] = []
        # keyframe w2c (K, 4, 4) and inverse depths (K, M): the G / z properties
        self._G = _Rows(torch.zeros(0, 4, 4, dtype=self.dt, device=self.dev))
        self._z = _Rows(torch.zeros(0, len(self.grid_np), dtype=self.dt, device=self.dev))
        self.edges: dict[tuple[int, int], _Edge] = {}
        self._ids: list[int] = []  # keyframe id -> the one int object edge keys hold (_key)
        self.frames = _FrameLog()  # per frame (reference kf, G_t G_kf^-1)
        self.motion: MotionModel | None = None
        self._base_frame = 0  # number of the frame that gave the motion base
        self._ref = 0  # the keyframe frames are tracked against
        self._lost: list[int] = []  # numbers of the frames lost since the last accepted one
        self.states: list[str] = []  # per frame: ok, weak or lost
        self._orb = cv2.ORB_create(nfeatures=500, fastThreshold=10)
        self._rebuilt = _RebuiltImages(2 * window)  # photometric + depth images of `window` KFs
        self.stats = TrackerStats()

    @property
    def G(self) -> torch.Tensor:
        """(K, 4, 4) keyframe w2c (a view of a buffer grown in steps, see _Rows)."""
        return self._G.view()

    @G.setter
    def G(self, t: torch.Tensor) -> None:
        self._G.set(t)

    @property
    def z(self) -> torch.Tensor:
        """(K, M) keyframe inverse depths on the grid (a view, as G)."""
        return self._z.view()

    @z.setter
    def z(self, t: torch.Tensor) -> None:
        self._z.set(t)

    # ------------------------------------------------------------------ per frame
    def track(self, frame: Frame) -> TrackResult:
        """Estimate the pose of `frame`, judge it, recover when the flow path fails;
        add a keyframe when an ok frame's flow says so."""
        image = self.flow.prepare(frame.rgb)
        z_s, z_ok = self._grid_inverse_depth(frame.depth)
        depth_small = self._small_depth(frame.depth)
        photo = self._photo_frame(frame) if self.photo_weight > 0 else None
        self.stats.frames += 1
        if not self.kfs:
            return self._first_frame(frame, image, z_s, z_ok, photo)
        k = self._ref
        G_pred = self.motion.predict()
        G_cur, f_kc, f_ck = self._motion_only(k, image, depth_small, z_s, z_ok, G_pred, photo)
        q = self._assess(k, G_cur, depth_small, frame, "flow", self._inlier_share(k, f_kc))
        texture = texture_share(image.full)
        q.texture = min(texture, self.kfs[k].texture)
        if not self._is_ok(q):
            return self._recover(frame, image, depth_small, G_pred, G_cur, q, (z_s, z_ok, photo))
        if f_kc.mean_flow(self.grid_np) < self._kf_limit():
            return self._finish(G_cur, None, {}, False, frame, q)
        revisit = self._revisit(k, G_cur, image, depth_small, z_s, z_ok, photo, frame, texture)
        if revisit is not None:  # an older keyframe sees this view: track on against it
            self._ref, G_j, q_j = revisit
            self.stats.revisits += 1
            return self._finish(G_j, None, {}, False, frame, q_j, revisit=self._ref)
        before = self.G.clone()
        kid = self._add_keyframe(frame, image, z_s, z_ok, G_cur, photo, depth_small, texture)
        if self._textured(k):  # flow to a blank anchor measures nothing
            self._put_edge(k, kid, f_kc)
            self._put_edge(kid, k, f_ck)
        self._connect_window(kid)
        loop_closed = False
        if self.loop_closure:
            loop_closed = self._close_loops(kid)
        self._window_ba(kid)
        if loop_closed:  # the last accepted pose moved with its keyframe
            ref, rel = self.frames[self._base_frame]
            self.motion.base = rel @ self.G[ref].cpu().numpy()
        changed = (self.G[: len(before)] - before).abs().amax((1, 2)) > 1e-12
        updated = {int(i): self._c2w(int(i)) for i in changed.nonzero()[:, 0]}
        return self._finish(self.G[kid].cpu().numpy().copy(), kid, updated, loop_closed, frame, q)

    def _first_frame(self, frame, image, z_s, z_ok, photo) -> TrackResult:
        """The first frame is keyframe 0 at the origin (or its GT pose with init="gt")."""
        c2w = frame.pose if self.init == "gt" and frame.pose is not None else np.eye(4)
        G0 = np.linalg.inv(np.asarray(c2w, dtype=np.float64))
        kid = self._add_keyframe(frame, image, z_s, z_ok, G0, photo)
        self.motion = MotionModel(G0, frame.timestamp)
        nan = float("nan")
        q = TrackQuality("flow", 1.0, float((frame.depth > 0).mean()), nan, 0.0, 0.0, True)
        return self._finish(G0, kid, {}, False, frame, q)

    def _finish(
        self,
        G_cur: np.ndarray,
        kid: int | None,
        updated: dict,
        loop: bool,
        frame: Frame,
        q: TrackQuality,
        state: str = "ok",
        relocalised: bool = False,
        revisit: int | None = None,
    ) -> TrackResult:
        if kid is not None:
            self._ref = kid
        ref = self._ref
        n = len(self.frames)
        self.frames.append((ref, G_cur @ np.linalg.inv(self.G[ref].cpu().numpy())))
        self.states.append(state)
        setattr(self.stats, state, getattr(self.stats, state) + 1)
        interpolated = None
        if state == "lost":
            self._lost.append(n)
            self.stats.longest_lost = max(self.stats.longest_lost, len(self._lost))
        elif self._lost:
            interpolated = self._interpolate_lost(G_cur, n)
        self.motion.update(G_cur, frame.timestamp, state)
        if state != "lost":
            self._base_frame = n
        return TrackResult(
            pose=np.linalg.inv(G_cur),
            keyframe_id=kid,
            updated_keyframes=updated or None,
            loop_closed=loop,
            state=state,
            relocalised=relocalised,
            interpolated=interpolated,
            quality=q,
            revisit=revisit,
        )

    def _kf_limit(self) -> float:
        """Mean flow from the reference at which a keyframe decision is due: kf_flow_px, or
        revisit_flow x that while the reference is an older keyframe taken on a revisit
        (the latest keyframe is the reference otherwise)."""
        reused = self._ref != len(self.kfs) - 1
        return self.kf_flow_px * (self.revisit_flow if reused else 1.0)

    def _revisit(self, k, G_cur, image, depth_small, z_s, z_ok, photo, frame, texture):
        """(keyframe j, w2c pose, quality) when another keyframe j than the reference k
        already sees this frame's view (the camera came back): the frame's pose against j
        is ok, its flow from j below revisit_flow x kf_flow_px, and it agrees with G_cur
        (tracked against k) within revisit_max_shift, so j becomes the reference and no
        keyframe is added; the next decision is due at that wider flow (`_kf_limit`).
        None: add one. In a room the camera keeps touring, the keyframes (and the memory
        they hold) grow only where no view within that spacing is held yet; a pose farther
        from j's than revisit_max_shift is left to the loop closure (a new keyframe, a
        loop edge to j).

        Candidates: the revisit_candidates keyframes of smallest rigid flow to the current
        view, both ways (loop_candidates, no neighbour suppression), below the same limit,
        among those out of the window (not anchors, textured): the window's are the path
        just come along, behind the camera moving on (taking one would track against a
        farther view than the new keyframe's, and cost accuracy on a path that never comes
        back); each costs one motion-only solve, tried best first."""
        n = len(self.kfs)
        if self.revisit_candidates <= 0:
            return None
        recent = set(self._window_ids(n - 1))  # the way just come: older views of the path
        ids = [
            i
            for i in range(n)
            if i != k and i not in recent and i not in self._anchors and self._textured(i)
        ]
        if not ids:
            return None
        c = torch.tensor(ids, device=self.dev)  # the frame as one more "keyframe", last
        G2 = torch.cat([self.G[c], torch.as_tensor(G_cur, dtype=self.dt, device=self.dev)[None]])
        z2 = torch.cat([self.z[c], z_s[None]])
        limit = self.kf_flow_px * self.revisit_flow
        order = loop_candidates(
            G2, z2, self.rays, self.grid, self.cam, len(ids), list(range(len(ids))),
            self.intr.width, self.intr.height, limit, 0, self.revisit_candidates,
        )  # fmt: skip
        max_t, max_r = self.revisit_max_shift
        for i in order:
            j = ids[i]
            G_j, f_jc, _ = self._motion_only(j, image, depth_small, z_s, z_ok, G_cur, photo)
            if f_jc.mean_flow(self.grid_np) >= limit:
                continue
            q = self._assess(j, G_j, depth_small, frame, "flow", self._inlier_share(j, f_jc))
            q.texture = min(texture, self.kfs[j].texture)
            if not self._is_ok(q):
                continue
            dt_m, dr_deg = loop_correction(
                torch.as_tensor(G_j, dtype=self.dt), torch.as_tensor(G_cur, dtype=self.dt)
            )
            if dt_m <= max_t and dr_deg <= max_r:
                return j, G_j, q
        return None

    # ------------------------------------------------------------------ failure and recovery
    def _inlier_share(self, k: int, f_kc: GridFlow) -> float:
        """Share of keyframe k's grid points with depth whose flow is confident."""
        pv = self.kfs[k].prior(self.dev)[1].cpu().numpy()
        return float((f_kc.weight[pv] > 0.5).mean()) if pv.any() else 0.0

    def _elapsed_s(self, frame: Frame) -> float:
        """Seconds since the last accepted pose (timestamps, else frames / fps)."""
        dt = frame.timestamp - self.motion.stamp
        frames = len(self.frames) - self._base_frame
        return dt if dt > 0 and np.isfinite(dt) else frames / self.fps

    def _assess(
        self, k: int, G: np.ndarray, depth_small: np.ndarray, frame, estimator: str, inliers
    ) -> TrackQuality:
        """Measure a candidate w2c pose G of this frame against keyframe k."""
        dv = float((depth_small > 0).mean())
        agree = float("nan")
        if dv >= self.min_depth_valid:
            G_ck = G @ np.linalg.inv(self.G[k].cpu().numpy())
            a = depth_agreement(self.kfs[k].depth(), depth_small, self.K_small, G_ck)
            agree = a.agree if a.n * a.overlap * a.observed >= 50 else 0.0
        ok, dm, dd = step_within_bound(
            self.motion.base, G, self._elapsed_s(frame), self.max_speed_m_s, self.max_rot_deg_s
        )
        return TrackQuality(estimator, inliers, dv, agree, dm, dd, ok)

    def _acceptable(self, q: TrackQuality) -> bool:
        """A pose that may be kept: within the bound, and its depth agrees (or, without
        depth to check, its flow is confident)."""
        if not q.within_bound:
            return False
        if q.estimator == "flow" and (
            q.inliers < 0.5 * self.ok_inliers or q.texture < self.min_texture
        ):
            return False
        if np.isnan(q.agreement):
            return q.estimator == "flow" and q.inliers >= self.ok_inliers
        return q.agreement >= self.ok_agreement

    def _is_ok(self, q: TrackQuality) -> bool:
        """Trusted: the main path, confident flow, depth present and agreeing, in bound."""
        return (
            q.estimator == "flow"
            and q.texture >= self.min_texture
            and q.inliers >= self.ok_inliers
            and not np.isnan(q.agreement)
            and self._acceptable(q)
        )

    def _recover(self, frame, image, depth_small, G_pred, G_flow, q_flow, kf_data) -> TrackResult:
        """The flow path is not ok: the best acceptable of (flow, fallback) is weak;
        else relocalise; else lost (the last accepted pose, flagged).

        A weak ICP frame becomes an anchor keyframe (fixed in every BA, never mapped)
        when its overlap with the reference runs low or the reference is an anchor a few
        frames old, so the fallback keeps overlap through a long stretch and the flow
        path can take over again on an image with texture."""
        k = self._ref
        cands = [(G_flow, q_flow)] if self._acceptable(q_flow) else []
        if self.fallback and q_flow.depth_valid >= self.min_depth_valid:
            Gk = self.G[k].cpu().numpy().copy()
            kf = self.kfs[k]
            if kf.cloud is None:
                kf.cloud = cloud(kf.depth(), self.K_small)
            r = icp(kf.cloud, cloud(depth_small, self.K_small), G_pred @ np.linalg.inv(Gk))
            if r.fitness >= self.icp_min_fitness and r.conditioning >= self.icp_min_conditioning:
                q = self._assess(k, r.G_ck @ Gk, depth_small, frame, "icp", r.fitness)
                q.conditioning = r.conditioning
                if self._acceptable(q):
                    cands.append((r.G_ck @ Gk, q))
        if cands:
            G, q = max(cands, key=lambda c: np.nan_to_num(c[1].agreement, nan=0.0))
            kid = None
            if q.estimator == "icp":
                self.stats.fallbacks += 1
                stale = k in self._anchors and len(self.frames) - self._kf_frame[k] >= 3
                if q.inliers < self.anchor_fitness or stale:
                    z_s, z_ok, photo = kf_data
                    kid = self._add_keyframe(frame, image, z_s, z_ok, G, photo, depth_small)
                    self._anchors.add(kid)
            return self._finish(G, kid, {}, False, frame, q, "weak")
        if self.relocalise and q_flow.depth_valid >= self.min_depth_valid:
            found = self._relocalise(frame, image, depth_small)
            if found is not None:
                kid, G, q = found
                self._ref = kid
                self.stats.relocalisations += 1
                # the frame becomes an anchor keyframe (fixed, never mapped): the next frame
                # tracks against it by flow again, not against an ever older keyframe that
                # relocalisation keeps matching until the overlap is gone
                z_s, z_ok, photo = kf_data
                akid = self._add_keyframe(frame, image, z_s, z_ok, G, photo, depth_small)
                self._anchors.add(akid)
                return self._finish(G, akid, {}, False, frame, q, "weak", relocalised=True)
        nan = float("nan")
        if self.reinit_after > 0 and len(self._lost) >= self.reinit_after:
            # lost too long with nothing to relocalise against: a new start here, at the
            # last accepted pose (its offset is the motion while lost), flagged weak
            q = TrackQuality("reinit", q_flow.inliers, q_flow.depth_valid, nan, 0.0, 0.0, True)
            z_s, z_ok, photo = kf_data
            G = self.motion.base
            kid = self._add_keyframe(frame, image, z_s, z_ok, G, photo, depth_small)
            self._anchors.add(kid)
            self.stats.reinitialisations += 1
            return self._finish(G, kid, {}, False, frame, q, "weak")
        q = TrackQuality("none", q_flow.inliers, q_flow.depth_valid, nan, 0.0, 0.0, True)
        return self._finish(self.motion.base, None, {}, False, frame, q, "lost")

    def _reloc_candidates(self) -> list[int]:
        """Keyframes to try: the reference and the latest, then older ones spread evenly."""
        n, m = len(self.kfs), self.reloc_candidates
        recent = list(range(n - 1, max(-1, n - 1 - m // 2), -1))
        older = np.linspace(0, max(0, n - 1 - m // 2), m - len(recent) + 1).round().astype(int)
        out = [self._ref, *recent, *older.tolist()]
        return list(dict.fromkeys(i for i in out if 0 <= i < n))[:m]

    def _relocalise(self, frame, image, depth_small):
        """(keyframe, w2c pose, quality) of this frame against an earlier keyframe, or None.

        ORB features with depth, mutual matches, RANSAC rigid fit, refined by the RGB-D
        odometry, accepted on inliers and depth agreement (no speed bound: the pose is
        verified against the map, not extrapolated)."""
        K = self.intr.K
        cur = orb_features(image.full, depth_small, K, orb=self._orb)
        best = None
        for k in self._reloc_candidates():
            kf = self.kfs[k]
            if kf.orb is None:
                kf.orb = orb_features(self._image(kf).full, kf.depth(), K, orb=self._orb)
            m = match_rigid(cur, kf.orb)
            if m is None or m.inliers < self.reloc_min_inliers:
                continue
            if best is None or m.inliers > best[1].inliers:
                best = (k, m)
        if best is None:
            return None
        k, m = best
        kf = self.kfs[k]
        Gk = self.G[k].cpu().numpy().copy()
        G_ck = np.linalg.inv(m.T)  # m.T maps current camera points into keyframe k's
        T = rgbd_odometry(
            self._image(kf).small, kf.depth(), image.small, depth_small, self.K_small, G_ck
        )
        G = (T if T is not None else G_ck) @ Gk
        q = self._assess(k, G, depth_small, frame, "reloc", m.inliers / max(1, m.matches))
        if np.isnan(q.agreement) or q.agreement < self.ok_agreement:
            return None
        return k, G, q

    def _interpolate_lost(self, G_end: np.ndarray, n_end: int) -> list[int]:
        """Re-solve the poses of the lost frames since the last accepted one: geodesic
        interpolation between that pose and this one, by frame number."""
        ref = self._ref
        G_ref_inv = np.linalg.inv(self.G[ref].cpu().numpy())
        a, span = self._base_frame, n_end - self._base_frame
        for n in self._lost:
            G = interpolate_pose(self.motion.base, G_end, (n - a) / span)
            self.frames[n] = (ref, G @ G_ref_inv)
        done, self._lost = self._lost, []
        self.stats.recoveries += 1
        self.stats.interpolated += len(done)
        return done

    def _grid_inverse_depth(self, depth: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(H, W) depth -> (M,) inverse depth at the grid (median where invalid), (M,) valid."""
        d = sample_depth(depth, self.grid_np)
        ok = np.isfinite(d) & (d > 0.05)
        fill = 1.0 / np.median(d[ok]) if ok.any() else 1.0
        z = np.where(ok, 1.0 / np.where(ok, d, 1.0), fill)
        return torch.tensor(z, dtype=self.dt, device=self.dev), torch.tensor(ok, device=self.dev)

    def _small_depth(self, depth: np.ndarray) -> np.ndarray:
        d = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0)
        return cv2.resize(d, self.flow_size, interpolation=cv2.INTER_NEAREST)

    def _flow(
        self, gi, gj, di: np.ndarray, dj: np.ndarray, Gi: np.ndarray, Gj: np.ndarray
    ) -> tuple[GridFlow, GridFlow]:
        init_ij = rigid_dense_flow(di, self.K_small, Gj @ np.linalg.inv(Gi))
        init_ji = rigid_dense_flow(dj, self.K_small, Gi @ np.linalg.inv(Gj))
        return self.flow.grid_flow(gi, gj, self.grid_np, init_ij, init_ji)

    def _photo_frame(self, frame: Frame) -> _PhotoFrame:
        img = photometric_image(frame.rgb)
        px = self.photo_px
        d = sample_depth(frame.depth, px, self.photo_depth_px)
        grad = np.hypot(img[1][px[:, 1], px[:, 0]], img[2][px[:, 1], px[:, 0]])
        ok = np.isfinite(d) & (d > 0.05) & (grad > 1.0)
        t = lambda a, dt=self.dt: torch.as_tensor(a, dtype=dt, device=self.dev)
        return _PhotoFrame(
            np.array(frame.rgb, dtype=np.uint8),  # a copy: the caller may reuse its buffer
            self._photo_image(img),
            t(img[0][px[:, 1], px[:, 0]]),
            t(1.0 / np.where(ok, d, 1.0)),
            torch.as_tensor(ok, device=self.dev),
            _depth_mm(frame.depth) if self.geo_weight > 0 else None,
        )

    def _image(self, kf: _Keyframe, kid: int | None = None) -> FlowImage:
        """A keyframe's flow images (rebuilt from its rgb out of the window, identical; kid:
        its id, which keeps the rebuild in the LRU: the reference taken on a revisit is
        tracked against for many frames)."""
        if kf.image is not None:
            return kf.image
        return self._rebuilt.get("flow", kid, lambda: self.flow.prepare(kf.photo.rgb_image()))

    def _photo_image(self, img: np.ndarray) -> torch.Tensor:
        """(3, H, W) photometric_image -> (3, H * W) float32 planes on the device."""
        t = torch.as_tensor(img.reshape(3, -1), dtype=torch.float32, device=self.dev)
        return t.contiguous()

    def _planes(self, parts, n: int) -> torch.Tensor | list[torch.Tensor]:
        """The n frames' (3, H * W) planes of a BA term, from an iterator: the list itself
        where the BA's C kernels read each frame where it is (native_ba, a CPU float64
        tracker: no copy of the window's images for every BA), else stacked (`_cat_rows`)."""
        if native_ba.usable(torch.empty(0, dtype=self.dt, device=self.dev)) is not None:
            return list(parts)
        return _cat_rows(parts, n, self.dev)

    def _photo_term(
        self, frames: list[_PhotoFrame], ii, jj, ids: list[int] | None = None
    ) -> dba.PhotoTerm:
        """The photometric term over `frames` (images rebuilt where evicted, not kept on the
        keyframe; ids: their keyframe ids, which lets recent rebuilds be reused)."""
        ids = ids if ids is not None else [None] * len(frames)
        images = (
            f.image
            if f.image is not None
            else self._rebuilt.get(
                "photo", k, lambda f=f: self._photo_image(photometric_image(f.rgb_image()))
            )
            for f, k in zip(frames, ids, strict=True)
        )
        ref, z, valid = zip(*(f.points(self.dev) for f in frames), strict=True)
        return dba.PhotoTerm(
            self._planes(images, len(frames)),
            self.intr.height,
            self.intr.width,
            self.photo_rays,
            torch.stack(z),
            torch.stack(ref),
            torch.stack(valid),
            ii,
            jj,
            self.photo_weight,
        )

    def _motion_only(self, k, image, depth_small, z_s, z_ok, G_pred, photo=None):
        """Pose of the current frame against keyframe k with depths fixed."""
        kf = self.kfs[k]
        Gk = self.G[k].cpu().numpy().copy()
        f_kc, f_ck = self._flow(self._image(kf, k), image, kf.depth(), depth_small, Gk, G_pred)
        t = lambda a: torch.as_tensor(a, dtype=self.dt, device=self.dev)
        edges = dba.Edges(
            torch.tensor([0, 1], device=self.dev),
            torch.tensor([1, 0], device=self.dev),
            torch.stack([t(f_kc.target), t(f_ck.target)]),
            torch.stack([t(f_kc.weight) * kf.prior(self.dev)[1], t(f_ck.weight) * z_ok]),
        )
        G = torch.stack([self.G[k], t(G_pred)])
        z = torch.stack([self.z[k], z_s])
        fixed = torch.tensor([True, False], device=self.dev)
        G, _, _ = dba.bundle_adjust(
            G,
            z,
            self.rays,
            self.cam,
            edges,
            z,
            z.new_zeros(z.shape, dtype=torch.bool),
            fixed,
            0.0,
            self.motion_iters,
            fixed_depths=True,
            tol=self.motion_tol,
            huber_px=self.huber_px,
            photo=None
            if photo is None
            else self._photo_term([kf.photo, photo], edges.ii, edges.jj, [k, None]),
        )
        return G[1].cpu().numpy(), f_kc, f_ck

    def _geo_term(
        self,
        frames: list[_PhotoFrame | None],
        ii,
        jj,
        keep: bool | list[bool] = True,
        ids: list[int] | None = None,
    ) -> dba.GeoTerm | None:
        """The depth term over `frames` (their photometric points against each other's
        sensor depth), or None when it is off or a frame has no depth kept. Used by the
        window BA: there it fixes what noisy flow on weak texture cannot (bench/tracking.py
        --sweep); in the per-frame motion-only solve it gained nothing for 40 % more time.
        keep: hold each frame's depth image for the next use (one bool, or one a frame):
        only the window's keyframes do, the others would hold theirs for the whole run (ids:
        the frames' keyframe ids, which lets those not kept reuse recent rebuilds)."""
        if self.geo_weight <= 0 or any(f is None or f.depth_mm is None for f in frames):
            return None
        keeps = [keep] * len(frames) if isinstance(keep, bool) else list(keep)
        ids = ids if ids is not None else [None] * len(frames)
        geo = (
            f.geo_image(True)
            if k or f.geo is not None
            else self._rebuilt.get("geo", i, lambda f=f: f.geo_image(False))
            for f, k, i in zip(frames, keeps, ids, strict=True)
        )
        _, z, valid = zip(*(f.points(self.dev) for f in frames), strict=True)
        return dba.GeoTerm(
            self._planes(geo, len(frames)),
            self.intr.height,
            self.intr.width,
            self.photo_rays,
            torch.stack(z),
            torch.stack(valid),
            ii,
            jj,
            self.geo_weight,
            sigma_ref_m=self.geo_sigma_m,
        )

    # ------------------------------------------------------------------ keyframes
    def _add_keyframe(
        self, frame, image, z_s, z_ok, G, photo=None, depth_small=None, texture=None
    ) -> int:
        """texture: texture_share(image.full) when already at hand."""
        if depth_small is None:
            depth_small = self._small_depth(frame.depth)
        kf = _Keyframe(frame.index, image, depth_small, z_s, z_ok, photo)
        kf.texture = texture_share(image.full) if texture is None else texture
        self.kfs.append(kf)
        self._kf_frame.append(len(self.frames))
        old = len(self.kfs) - self.window - 1  # just left the window: compact form
        if old >= 0:
            ph = self.kfs[old].photo
            for kind, img in (("photo", ph and ph.image), ("geo", ph and ph.geo)):
                if img is not None:  # the next window BAs fix it, joined by edges
                    self._rebuilt.put(kind, old, img)
            self.kfs[old].pack(self.spill)
            if self.spill is not None:  # the edges whose newer keyframe it is
                for (i, j), e in self.edges.items():
                    if max(i, j) == old:
                        e.pack(self.spill)
        if photo is None:  # its rgb is not kept: described now (else on first use)
            self._describe(len(self.kfs) - 1, frame.rgb)
        self._G.append(torch.as_tensor(G, dtype=self.dt, device=self.dev))
        self._z.append(z_s)
        self.stats.keyframes += 1
        return len(self.kfs) - 1

    def _describe(self, kid: int, rgb: np.ndarray) -> None:
        """Keyframe kid's global descriptor (collab.descriptors, 512 bytes) into the
        (capacity, D) array, grown by doubling (a row of 128s: not made yet); only with the
        appearance loop search."""
        if self.loop_appearance <= 0 or not self.loop_closure:
            return
        from mcnd.collab.descriptors import default_model

        self._grow_descriptors(kid + 1)
        self._desc[kid] = default_model().describe(np.asarray(rgb, dtype=np.uint8))

    def _grow_descriptors(self, n: int) -> None:
        """Room for n descriptors (new rows: 128s, none yet), by doubling."""
        from mcnd.collab.descriptors import default_model

        dim = default_model().dim
        if n <= len(self._desc) and self._desc.shape[1] == dim:
            return
        grown = np.full((max(256, 2 * n), dim), 128, np.uint8)
        if self._desc.shape[1] == dim:
            grown[: len(self._desc)] = self._desc
        self._desc = grown

    def _descriptors(self, ids: np.ndarray) -> np.ndarray:
        """(len(ids), D) descriptors of keyframes ids, made on first use from their rgb (the
        appearance search asks only for those within the drift's reach: most keyframes of a
        path that never comes back are never described; one without rgb kept and without a
        descriptor stays at 128s, similarity 0)."""
        self._grow_descriptors(len(self.kfs))
        for i in ids.tolist():
            photo = self.kfs[i].photo
            if photo is not None and (self._desc[i] == 128).all():
                self._describe(i, photo.rgb_image())
        return self._desc[ids]

    def _key(self, i: int, j: int) -> tuple[int, int]:
        """The edge key (i, j) of one shared int object a keyframe id: ids past 256 are
        int objects, and each key held 2 of its own for the run (~4.5 edges a keyframe:
        small long-lived objects that pin heap arenas, issue #11)."""
        ids = self._ids
        while len(ids) <= max(i, j):
            ids.append(len(ids))
        return ids[i], ids[j]

    def _put_edge(self, i: int, j: int, f: GridFlow, loop: bool = False) -> None:
        t = lambda a: torch.as_tensor(np.asarray(a), device=self.dev)  # its dtype (see _Edge)
        key = self._key(i, j)
        prev = self.edges.get(key)
        self.edges[key] = _Edge(t(f.target), t(f.weight), loop)
        self.stats.edges = len(self.edges)
        self.stats.loop_edges += int(loop) - int(prev is not None and prev.loop)

    def _textured(self, i: int) -> bool:
        """Has keyframe i enough texture for flow edges (anchors on a blank wall do not)?"""
        return self.kfs[i].texture >= self.min_texture

    def _window_ids(self, kid: int) -> list[int]:
        return list(range(max(0, kid - self.window + 1), kid + 1))

    def _connect_window(self, kid: int) -> None:
        """Flow edges from the new keyframe to its most covisible window neighbours."""
        others = [
            i
            for i in self._window_ids(kid)[:-1]
            if (i, kid) not in self.edges and self._textured(i)
        ]
        if not others or self.neighbours <= 1:
            return
        o = torch.tensor(others, device=self.dev)
        cov = rigid_flow(
            self.G,
            self.z,
            self.rays,
            self.grid,
            self.cam,
            o,
            torch.full_like(o, kid),
            self.intr.width,
            self.intr.height,
        )
        order = [
            others[i]
            for i in torch.argsort(cov.mean_flow).tolist()
            if torch.isfinite(cov.mean_flow[i])
        ]
        for i in order[: self.neighbours - 1]:
            self._pair_edges(i, kid)

    def _pair_edges(self, i: int, j: int, loop: bool = False) -> tuple[GridFlow, GridFlow]:
        f_ij, f_ji = self._pair_edges_probe(i, j)
        self._put_edge(i, j, f_ij, loop)
        self._put_edge(j, i, f_ji, loop)
        return f_ij, f_ji

    def _edges_among(self, ids: set[int]) -> tuple[list[tuple[int, int]], dba.Edges]:
        keys = [k for k in self.edges if k[0] in ids and k[1] in ids]
        return keys, self._stack_edges(keys, {k: k for k in ids})

    def _stack_edges(self, keys, local: dict[int, int]) -> dba.Edges:
        tw = [self.edges[k].tensors(self.dev) for k in keys]
        return dba.Edges(
            torch.tensor([local[i] for i, _ in keys], device=self.dev),
            torch.tensor([local[j] for _, j in keys], device=self.dev),
            torch.stack([t for t, _ in tw]).to(self.dt),
            torch.stack([w for _, w in tw]).to(self.dt),
        )

    def _window_ba(self, kid: int) -> None:
        """BA over the window keyframes (oldest fixed) plus, fixed, historical
        keyframes joined to the window by loop edges."""
        win = self._window_ids(kid)
        hist = sorted(
            {i for (i, j) in self.edges if j in win and i not in win}
            | {j for (i, j) in self.edges if i in win and j not in win}
        )
        ids = hist + win
        local = {g: n for n, g in enumerate(ids)}
        free = set(win[1:])  # the oldest window keyframe fixes the gauge
        keys = [
            k
            for k in self.edges
            if k[0] in local and k[1] in local and (k[0] in free or k[1] in free)
        ]
        if not keys:
            return
        edges = self._stack_edges(keys, local)
        idx = torch.tensor(ids, device=self.dev)
        fixed = torch.tensor([i in self._anchors for i in ids], device=self.dev)
        fixed[: len(hist) + 1] = True
        zp, pv = self._priors(ids)
        G, z, _ = dba.bundle_adjust(
            self.G[idx],
            self.z[idx],
            self.rays,
            self.cam,
            edges,
            zp,
            pv,
            fixed,
            self.alpha,
            self.iters,
            huber_px=self.huber_px,
            photo=self._window_photo(ids, keys, local),
            geo=self._geo_term(
                [self.kfs[i].photo for i in ids],
                torch.tensor([local[i] for i, _ in keys], device=self.dev),
                torch.tensor([local[j] for _, j in keys], device=self.dev),
                keep=[i in win for i in ids],  # loop-joined historical keyframes: not kept
                ids=ids,
            ),
        )
        self.G[idx[len(hist) :]] = G[len(hist) :]
        self.z[idx] = z

    def _priors(self, ids) -> tuple[torch.Tensor, torch.Tensor]:
        """(K, M) z_prior and (K, M) prior_valid of keyframes ids (read back where spilled)."""
        zp, pv = zip(*(self.kfs[i].prior(self.dev) for i in ids), strict=True)
        return torch.stack(zp), torch.stack(pv)

    def _window_photo(self, ids, keys, local) -> dba.PhotoTerm | None:
        """Photometric edges of the window BA: the same pairs as the flow edges."""
        if self.photo_weight <= 0:
            return None
        pk = keys
        ii = torch.tensor([local[i] for i, _ in pk], device=self.dev)
        jj = torch.tensor([local[j] for _, j in pk], device=self.dev)
        return self._photo_term([self.kfs[i].photo for i in ids], ii, jj, ids)

    # ------------------------------------------------------------------ loops
    def _close_loops(self, kid: int) -> bool:
        """Loop edges to covisible historical keyframes, else to keyframes found by
        appearance (`_appearance_loops`); a global solve when one disagrees."""
        if self.stats.loop_edges >= self.max_loop_edges:
            return False
        win = set(self._window_ids(kid))
        hist = [i for i in range(kid - self.loop_radius) if i not in win and self._textured(i)]
        cands = loop_candidates(
            self.G,
            self.z,
            self.rays,
            self.grid,
            self.cam,
            kid,
            hist,
            self.intr.width,
            self.intr.height,
            self.loop_max_flow_px,
            self.loop_radius,
            limit=2,
        )
        need_global = added = False
        for h in self._unspaced(cands, kid):
            f_hk, f_kh = self._pair_edges_probe(h, kid)
            inl = min(float((f_hk.weight > 0.5).mean()), float((f_kh.weight > 0.5).mean()))
            if inl < self.loop_min_inliers:
                continue
            self._put_edge(h, kid, f_hk, loop=True)
            self._put_edge(kid, h, f_kh, loop=True)
            added = True
            # the new keyframe's pose as the loop edge alone measures it
            G_meas = self._pair_pose(h, kid)
            self.edges[(h, kid)].rel = G_meas @ se3.inv(self.G[h])
            dt_m, dr_deg = loop_correction(G_meas, self.G[kid])
            self.stats.loop_log.append((h, kid, dt_m, dr_deg))
            if dt_m > self.loop_min_correction[0] or dr_deg > self.loop_min_correction[1]:
                need_global = True
        if not added and self.loop_appearance > 0:
            tried = set(cands)
            need_global |= self._appearance_loops(kid, [h for h in hist if h not in tried])
        if need_global:
            self._global_solve()
            self.stats.loop_closures += 1
        return need_global

    def _appearance_loops(self, kid: int, hist: list[int]) -> bool:
        """Loop edges to historical keyframes whatever the drift of the current estimate
        (the covisibility search needs the predicted flow below loop_max_flow_px): the
        loop_appearance keyframes most similar by descriptor within the drift's reach
        (loop.appearance_candidates), each checked by ORB matches with depth and a RANSAC
        rigid fit (reloc_min_inliers), which measures the relative pose; the flow is then
        made from that pose and must pass loop_min_inliers like any loop edge; the pose
        the edge alone gives must agree in depth (ok_agreement) and move the keyframe by
        at most the drift's reach. True when an accepted edge asks for a global solve."""
        path = keyframe_path(self.G)
        found = appearance_candidates(
            self._descriptors,
            self.G,
            path,
            kid,
            hist,
            self.loop_drift,
            self.loop_max_angle_deg,
            self.loop_min_similarity,
            self.loop_radius,
            self.loop_appearance,
        )
        found = [(h, sim) for h, sim in found if h in self._unspaced([h], kid)]
        if not found:
            return False
        K = self.intr.K
        kf = self.kfs[kid]
        cur = orb_features(self._image(kf).full, kf.depth(), K, orb=self._orb)
        need_global = False
        for h, _sim in found:
            self.stats.appearance_checks += 1
            old = self.kfs[h]
            img_h = self._image(old)
            m = match_rigid(cur, orb_features(img_h.full, old.depth(), K, orb=self._orb))
            if m is None or m.inliers < self.reloc_min_inliers:
                continue
            reach = self.loop_drift * float(path[kid] - path[h])
            G0 = torch.as_tensor(np.linalg.inv(m.T), dtype=self.dt, device=self.dev) @ self.G[h]
            if loop_correction(G0, self.G[kid])[0] > reach:
                continue
            f_hk, f_kh = self._flow(
                img_h,
                self._image(kf),
                old.depth(),
                kf.depth(),
                self.G[h].cpu().numpy().copy(),
                G0.cpu().numpy(),
            )
            inl = min(float((f_hk.weight > 0.5).mean()), float((f_kh.weight > 0.5).mean()))
            if inl < self.loop_min_inliers:
                continue
            self._put_edge(h, kid, f_hk, loop=True)
            self._put_edge(kid, h, f_kh, loop=True)
            G_meas = self._pair_pose(h, kid, G0)
            G_kh = (G_meas @ se3.inv(self.G[h])).cpu().numpy()
            a = depth_agreement(old.depth(), kf.depth(), self.K_small, G_kh)
            agree = a.agree if a.n * a.overlap * a.observed >= 50 else 0.0
            dt_m, dr_deg = loop_correction(G_meas, self.G[kid])
            if agree < self.ok_agreement or dt_m > reach:
                self._drop_edges(h, kid)
                continue
            self.edges[(h, kid)].rel = G_meas @ se3.inv(self.G[h])
            self.stats.loop_log.append((h, kid, dt_m, dr_deg))
            self.stats.appearance_loops += 1
            if dt_m > self.loop_min_correction[0] or dr_deg > self.loop_min_correction[1]:
                need_global = True
        return need_global

    def _drop_edges(self, i: int, j: int) -> None:
        """Remove the edge pair (i, j), (j, i)."""
        for key in ((i, j), (j, i)):
            e = self.edges.pop(key, None)
            self.stats.loop_edges -= int(e is not None and e.loop)
        self.stats.edges = len(self.edges)

    def _unspaced(self, cands: list[int], kid: int) -> list[int]:
        """Candidates with no loop edge yet near both (candidate, kid): a revisit keeps one
        loop edge every loop_spacing keyframes, so the bounded edge budget lasts."""
        near = [
            i
            for (i, j), e in self.edges.items()
            if e.loop and i < j and kid - j < self.loop_spacing
        ]
        return [h for h in cands if all(abs(h - i) >= self.loop_spacing for i in near)]

    def _pair_edges_probe(self, i: int, j: int) -> tuple[GridFlow, GridFlow]:
        """Flow both ways between keyframes i and j under the current poses (no edges added)."""
        a, b = self.kfs[i], self.kfs[j]
        return self._flow(
            self._image(a),
            self._image(b),
            a.depth(),
            b.depth(),
            self.G[i].cpu().numpy().copy(),
            self.G[j].cpu().numpy().copy(),
        )

    def _pair_pose(self, h: int, k: int, G_k: torch.Tensor | None = None) -> torch.Tensor:
        """w2c pose of keyframe k from the (h, k) edges alone, h fixed, starting from G_k
        (default: k's current pose)."""
        keys = [(h, k), (k, h)]
        edges = self._stack_edges(keys, {h: 0, k: 1})
        idx = torch.tensor([h, k], device=self.dev)
        pv = torch.stack([self.kfs[h].prior(self.dev)[1], self.kfs[k].prior(self.dev)[1]])
        edges.weight = edges.weight * pv[edges.ii]
        fixed = torch.tensor([True, False], device=self.dev)
        G0 = self.G[idx] if G_k is None else torch.stack([self.G[h], G_k])
        G, _, _ = dba.bundle_adjust(
            G0,
            self.z[idx],
            self.rays,
            self.cam,
            edges,
            self.z[idx],
            pv,
            fixed,
            0.0,
            6,
            fixed_depths=True,
            huber_px=self.huber_px,
        )
        return G[1]

    def _global_solve(self) -> None:
        """Pose graph (loop edges measured, others at their current relative pose), then global
        BA up to global_ba_max_keyframes keyframes (its reduced system is dense: (6N)^2 float64,
        held a few times, 0.3 GB a copy at N = 1000 and a Cholesky of seconds; 8 GB and minutes
        at the 2418 keyframes of a 6000-frame loop); over more, the pose graph alone (sparse),
        and the window BAs refine around the loop."""
        odom = [k for k, e in self.edges.items() if not e.loop and k[0] < k[1]]
        loops = [k for k, e in self.edges.items() if e.loop and k[0] < k[1]]
        Z = torch.stack([self.edges[k].rel for k in loops])
        t = lambda ks, n: torch.tensor([k[n] for k in ks], dtype=torch.long, device=self.dev)
        N = len(self.kfs)
        ba_iters = self.global_ba_iters if N <= self.global_ba_max_keyframes else 0
        edges = zp = pv = photo = geo = None
        if ba_iters > 0:
            edges = self._stack_edges(list(self.edges), {i: i for i in range(N)})
            zp, pv = self._priors(range(N))
        if self.photo_weight > 0 and ba_iters > 0:
            photo = self._photo_term(
                [kf.photo for kf in self.kfs], edges.ii, edges.jj, list(range(N))
            )
        if ba_iters > 0:  # without it the global BA pulls back to flow's bias
            kfs = [kf.photo for kf in self.kfs]
            geo = self._geo_term(kfs, edges.ii, edges.jj, keep=False, ids=list(range(N)))
        self.G, self.z = global_solve(
            self.G,
            self.z,
            self.rays,
            self.cam,
            edges,
            t(odom, 0),
            t(odom, 1),
            t(loops, 0),
            t(loops, 1),
            Z,
            zp,
            pv,
            self.alpha,
            ba_iters,
            huber_px=self.huber_px,
            photo=photo,
            geo=geo,
        )
        self.stats.global_solves += 1

    # ------------------------------------------------------------------ resume
    def snapshot(self) -> TrackerSnapshot:
        """Everything `track` reads and writes between frames (references, not copies, but
        G / z: serialise it before the next `track`). The OpenCV/Open3D helpers are not in it:
        the flow and ORB are rebuilt with the tracker, keyframe clouds on first use."""
        return TrackerSnapshot(
            kfs=[replace(kf, cloud=None, photo=_without_image(kf.photo)) for kf in self.kfs],
            G=self.G.clone(),  # the rows only (a view's pickle holds its whole buffer)
            z=self.z.clone(),
            edges=dict(self.edges),
            frames=_FrameLog.of(self.frames),
            motion=self.motion,
            base_frame=self._base_frame,
            ref=self._ref,
            lost=list(self._lost),
            states=list(self.states),
            stats=self.stats,
            anchors=set(self._anchors),
            kf_frame=list(self._kf_frame),
            desc=self._desc[: len(self.kfs)] if len(self._desc) >= len(self.kfs) else None,
        )

    def restore(self, s: TrackerSnapshot) -> None:
        """Continue from `s` (a tracker built with the same settings and intrinsics)."""
        if s.G.shape[0] != len(s.kfs) or (len(s.kfs) and s.z.shape[1] != len(self.grid_np)):
            raise InputError("tracker state", "keyframe grid does not match these settings")
        self.kfs = list(s.kfs)
        self.G, self.z = s.G.to(self.dev, self.dt), s.z.to(self.dev, self.dt)
        self.edges = {self._key(i, j): e for (i, j), e in s.edges.items()}
        self.frames = _FrameLog.of(s.frames)
        self.motion, self._base_frame, self._ref = s.motion, s.base_frame, s.ref
        self._lost, self.states, self.stats = list(s.lost), list(s.states), s.stats
        self._anchors, self._kf_frame = set(s.anchors), array("q", s.kf_frame)
        desc = getattr(s, "desc", None)  # an older state has none: made again on use
        self._desc = np.array(desc, np.uint8) if desc is not None else np.zeros((0, 0), np.uint8)
        self._rebuilt.clear()
        for kf in self.kfs[: -self.window] if self.spill is not None else ():
            kf.pack(self.spill)  # the state holds them in memory: back to the spill file
        for (i, j), e in self.edges.items() if self.spill is not None else ():
            if max(i, j) < len(self.kfs) - self.window:
                e.pack(self.spill)
        for kf in self.kfs[-self.window :]:  # the window's derived images, rebuilt
            if kf.photo is not None and kf.photo.image is None:
                kf.photo.image = self._photo_image(photometric_image(kf.photo.rgb_image()))

    # ------------------------------------------------------------------ outputs
    def _c2w(self, i: int) -> np.ndarray:
        return np.linalg.inv(self.G[i].cpu().numpy())

    def trajectory(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world of every frame, re-anchored to its keyframe's current pose."""
        if not self.frames:
            return np.zeros((0, 4, 4))
        G = self.G.cpu().numpy()
        ref, rel = self.frames.arrays()
        return np.stack([np.linalg.inv(r @ G[k]) for k, r in zip(ref.tolist(), rel, strict=True)])

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """Keyframe id -> (4, 4) camera-to-world."""
        return {i: self._c2w(i) for i in range(len(self.kfs))}

    def keyframe_frame_indices(self) -> dict[int, int]:
        """Keyframe id -> index of the frame it was made from."""
        return {i: kf.frame_index for i, kf in enumerate(self.kfs)}


def make_tracker(cfg: TrackingConfig, intrinsics: Intrinsics) -> Tracker:
    """The tracker a TrackingConfig describes (CUDA when available)."""
    if cfg.init not in ("identity", "gt"):
        raise InputError("tracking.init", f"must be identity or gt, got {cfg.init!r}")
    flow = DenseFlow(
        scale=cfg.flow_scale,
        preset=cfg.flow_preset,
        fb_sigma_px=cfg.fb_sigma_px,
        lk_win=cfg.lk_win,
        lk_max_px=cfg.lk_max_px,
    )
    return Tracker(
        intrinsics,
        flow,
        stride=cfg.downsample,
        kf_flow_px=cfg.kf_flow_px * intrinsics.width / KF_FLOW_WIDTH,  # at this frame size
        window=cfg.window,
        alpha=cfg.depth_prior_alpha,
        iters=cfg.iters,
        motion_iters=cfg.motion_iters,
        huber_px=cfg.huber_px,
        neighbours=cfg.neighbours,
        loop_closure=cfg.loop_closure,
        loop_radius=cfg.loop_radius,
        loop_max_flow_px=cfg.loop_max_flow_px,
        loop_min_inliers=cfg.loop_min_inliers,
        max_loop_edges=cfg.max_loop_edges,
        loop_spacing=cfg.loop_spacing,
        global_ba_iters=cfg.global_ba_iters,
        global_ba_max_keyframes=cfg.global_ba_max_keyframes,
        loop_appearance=cfg.loop_appearance,
        loop_drift=cfg.loop_drift,
        loop_max_angle_deg=cfg.loop_max_angle_deg,
        loop_min_similarity=cfg.loop_min_similarity,
        revisit_candidates=cfg.revisit_candidates,
        revisit_flow=cfg.revisit_flow,
        revisit_max_shift=(cfg.revisit_max_shift_m, cfg.revisit_max_shift_deg),
        photo_weight=cfg.photo_weight,
        photo_stride=cfg.photo_stride,
        init=cfg.init,
        max_speed_m_s=cfg.max_speed_m_s,
        max_rot_deg_s=cfg.max_rot_deg_s,
        fps=cfg.fps,
        ok_inliers=cfg.ok_inliers,
        ok_agreement=cfg.ok_agreement,
        min_depth_valid=cfg.min_depth_valid,
        fallback=cfg.fallback,
        relocalise=cfg.relocalise,
        reloc_candidates=cfg.reloc_candidates,
        reloc_min_inliers=cfg.reloc_min_inliers,
        icp_min_fitness=cfg.icp_min_fitness,
        icp_min_conditioning=cfg.icp_min_conditioning,
        photo_depth_px=cfg.photo_depth_px,
        geo_weight=cfg.geo_weight,
        geo_sigma_m=cfg.geo_sigma_m,
        motion_tol=cfg.motion_tol,
        reinit_after=cfg.reinit_after,
        min_texture=cfg.min_texture,
        spill=cfg.spill,
        spill_dir=cfg.spill_dir,
        device="cuda" if torch.cuda.is_available() else "cpu",
    )
