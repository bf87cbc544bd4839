"""The camera tracker: DIS flow + dense bundle adjustment over a keyframe
graph, with intra-agent loop closure. Implements mcnd.types.PoseSource.

Per frame: flow between the last keyframe and the frame (initialised by the
rigid flow of the predicted pose), a motion-only solve of the frame's pose,
and a keyframe decision (mean flow >= kf_flow_px). A new keyframe gets flow
edges to its covisible window neighbours, a window BA (oldest window
keyframe fixed), and a loop check against historical keyframes.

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
follows every later keyframe refinement (re-anchoring). The first frame's
pose is its GT pose when the frame carries one (so estimates are expressed
in the GT frame, which the evaluation's alignment makes irrelevant), else
the identity.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from mcnd.config import TrackingConfig
from mcnd.geometry import se3
from mcnd.tracking import dba
from mcnd.tracking.covisibility import rigid_flow
from mcnd.tracking.flow import (
    DenseFlow,
    FlowImage,
    GridFlow,
    photometric_image,
    rigid_dense_flow,
)
from mcnd.tracking.loop import global_solve, loop_candidates, loop_correction
from mcnd.types import Frame, Intrinsics, TrackResult


@dataclass
class _Keyframe:
    frame_index: int
    image: FlowImage  # grey images for flow
    depth_small: np.ndarray  # (h, w) float32 m at flow resolution
    z_prior: torch.Tensor  # (M,) inverse depth from the sensor
    prior_valid: torch.Tensor  # (M,) bool
    photo: _PhotoFrame | None = None


@dataclass
class _PhotoFrame:
    """A frame's data for the photometric term: rgb (H, W, 3) uint8, from which
    `image` (H * W, 3) float32 [grey, du, dv] is derived (kept only while the
    keyframe is in the window: 4x the bytes of rgb; rebuilt, identical, when
    a loop or the global BA needs it); ref, z: (P,) grey and sensor inverse
    depth at the photometric points; valid (P,)."""

    rgb: np.ndarray
    image: torch.Tensor | None
    ref: torch.Tensor
    z: torch.Tensor
    valid: torch.Tensor


@dataclass
class _Edge:
    target: torch.Tensor  # (M, 2)
    weight: torch.Tensor  # (M,)
    loop: bool = False
    rel: torch.Tensor | None = None  # loop edges: measured G_j G_i^-1 (4, 4)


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
        loop_min_correction: tuple[float, float] = (0.005, 0.2),
        photo_weight: float = 0.0,
        photo_stride: int = 4,
        device: str = "cpu",
    ):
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
        self.loop_min_correction = loop_min_correction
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
        self.G = torch.zeros(0, 4, 4, dtype=self.dt, device=self.dev)  # keyframe w2c
        self.z = torch.zeros(0, len(self.grid_np), dtype=self.dt, device=self.dev)
        self.edges: dict[tuple[int, int], _Edge] = {}
        self.frames: list[tuple[int, np.ndarray]] = []  # (reference kf, G_t G_kf^-1)
        self._last_G: np.ndarray | None = None
        self._prev_G: np.ndarray | None = None
        self.stats = TrackerStats()

    # ------------------------------------------------------------------ per frame
    def track(self, frame: Frame) -> TrackResult:
        """Estimate the pose of `frame`; add a keyframe when the flow says so."""
        image = self.flow.prepare(frame.rgb)
        z_s, z_ok = self._grid_inverse_depth(frame.depth)
        photo = self._photo_frame(frame) if self.photo_weight > 0 else None
        self.stats.frames += 1
        if not self.kfs:
            c2w = frame.pose if frame.pose is not None else np.eye(4)
            G0 = np.linalg.inv(np.asarray(c2w, dtype=np.float64))
            kid = self._add_keyframe(frame, image, z_s, z_ok, G0, photo)
            return self._finish(G0, kid, {}, False)
        k = len(self.kfs) - 1
        G_pred = self._predict()
        G_cur, f_kc, f_ck = self._motion_only(k, image, frame.depth, z_s, z_ok, G_pred, photo)
        if f_kc.mean_flow(self.grid_np) < self.kf_flow_px:
            return self._finish(G_cur, None, {}, False)
        before = self.G.clone()
        kid = self._add_keyframe(frame, image, z_s, z_ok, G_cur, photo)
        self._put_edge(k, kid, f_kc)
        self._put_edge(kid, k, f_ck)
        self._connect_window(kid)
        loop_closed = False
        if self.loop_closure:
            loop_closed = self._close_loops(kid)
        self._window_ba(kid)
        changed = (self.G[: len(before)] - before).abs().amax((1, 2)) > 1e-12
        updated = {int(i): self._c2w(int(i)) for i in changed.nonzero()[:, 0]}
        return self._finish(self.G[kid].cpu().numpy(), kid, updated, loop_closed)

    def _finish(self, G_cur: np.ndarray, kid: int | None, updated: dict, loop: bool) -> TrackResult:
        ref = kid if kid is not None else len(self.kfs) - 1
        self.frames.append((ref, G_cur @ np.linalg.inv(self.G[ref].cpu().numpy())))
        self._prev_G, self._last_G = self._last_G, G_cur
        return TrackResult(
            pose=np.linalg.inv(G_cur),
            keyframe_id=kid,
            updated_keyframes=updated or None,
            loop_closed=loop,
        )

    def _predict(self) -> np.ndarray:
        """Constant-velocity prediction of the next w2c pose."""
        if self._prev_G is None:
            return self._last_G
        return self._last_G @ np.linalg.inv(self._prev_G) @ self._last_G

    def _grid_inverse_depth(self, depth: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(H, W) depth -> (M,) inverse depth at the grid (median where invalid), (M,) valid."""
        g = self.grid_np.astype(np.int64)
        d = depth[g[:, 1], g[:, 0]].astype(np.float64)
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
        d = frame.depth[px[:, 1], px[:, 0]].astype(np.float64)
        grad = np.hypot(img[1][px[:, 1], px[:, 0]], img[2][px[:, 1], px[:, 0]])
        ok = np.isfinite(d) & (d > 0.05) & (grad > 1.0)
        t = lambda a, dt=self.dt: torch.as_tensor(a, dtype=dt, device=self.dev)
        return _PhotoFrame(
            np.array(frame.rgb, dtype=np.uint8),  # a copy: the caller may reuse its buffer
            self._photo_image(img),
            t(img[0][px[:, 1], px[:, 0]]),
            t(1.0 / np.where(ok, d, 1.0)),
            torch.as_tensor(ok, device=self.dev),
        )

    def _photo_image(self, img: np.ndarray) -> torch.Tensor:
        """(3, H, W) photometric_image -> (H * W, 3) float32 tensor on the device."""
        t = torch.as_tensor(img.reshape(3, -1).T, dtype=torch.float32, device=self.dev)
        return t.contiguous()

    def _photo_term(self, frames: list[_PhotoFrame], ii, jj) -> dba.PhotoTerm:
        """The photometric term over `frames` (images rebuilt where evicted, not kept)."""
        images = [
            f.image if f.image is not None else self._photo_image(photometric_image(f.rgb))
            for f in frames
        ]
        return dba.PhotoTerm(
            torch.cat(images),
            self.intr.height,
            self.intr.width,
            self.photo_rays,
            torch.stack([f.z for f in frames]),
            torch.stack([f.ref for f in frames]),
            torch.stack([f.valid for f in frames]),
            ii,
            jj,
            self.photo_weight,
        )

    def _motion_only(self, k, image, depth, z_s, z_ok, G_pred, photo=None):
        """Pose of the current frame against keyframe k with depths fixed."""
        kf = self.kfs[k]
        Gk = self.G[k].cpu().numpy()
        f_kc, f_ck = self._flow(
            kf.image, image, kf.depth_small, self._small_depth(depth), Gk, G_pred
        )
        t = lambda a: torch.as_tensor(a, dtype=self.dt, device=self.dev)
        edges = dba.Edges(
            torch.tensor([0, 1], device=self.dev),
            torch.tensor([1, 0], device=self.dev),
            torch.stack([t(f_kc.target), t(f_ck.target)]),
            torch.stack([t(f_kc.weight) * kf.prior_valid, t(f_ck.weight) * z_ok]),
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
            huber_px=self.huber_px,
            photo=None
            if photo is None
            else self._photo_term([kf.photo, photo], edges.ii, edges.jj),
        )
        return G[1].cpu().numpy(), f_kc, f_ck

    # ------------------------------------------------------------------ keyframes
    def _add_keyframe(self, frame, image, z_s, z_ok, G, photo=None) -> int:
        self.kfs.append(
            _Keyframe(frame.index, image, self._small_depth(frame.depth), z_s, z_ok, photo)
        )
        old = len(self.kfs) - self.window - 1  # just left the window: drop its derived image
        if old >= 0 and self.kfs[old].photo is not None:
            self.kfs[old].photo.image = None
        Gt = torch.as_tensor(G, dtype=self.dt, device=self.dev)[None]
        self.G = torch.cat([self.G, Gt])
        self.z = torch.cat([self.z, z_s[None]])
        self.stats.keyframes += 1
        return len(self.kfs) - 1

    def _put_edge(self, i: int, j: int, f: GridFlow, loop: bool = False) -> None:
        t = lambda a: torch.as_tensor(a, dtype=self.dt, device=self.dev)
        prev = self.edges.get((i, j))
        self.edges[(i, j)] = _Edge(t(f.target), t(f.weight), loop)
        self.stats.edges = len(self.edges)
        self.stats.loop_edges += int(loop) - int(prev is not None and prev.loop)

    def _window_ids(self, kid: int) -> list[int]:
        return list(range(max(0, kid - self.window + 1), kid + 1))

    def _connect_window(self, kid: int) -> None:
        """Flow edges from the new keyframe to its most covisible window neighbours."""
        others = [i for i in self._window_ids(kid)[:-1] if (i, kid) not in self.edges]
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
        return dba.Edges(
            torch.tensor([local[i] for i, _ in keys], device=self.dev),
            torch.tensor([local[j] for _, j in keys], device=self.dev),
            torch.stack([self.edges[k].target for k in keys]),
            torch.stack([self.edges[k].weight for k in keys]),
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
        fixed = torch.zeros(len(ids), dtype=torch.bool, device=self.dev)
        fixed[: len(hist) + 1] = True
        zp = torch.stack([self.kfs[i].z_prior for i in ids])
        pv = torch.stack([self.kfs[i].prior_valid for i in ids])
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
        )
        self.G[idx[len(hist) :]] = G[len(hist) :]
        self.z[idx] = z

    def _window_photo(self, ids, keys, local) -> dba.PhotoTerm | None:
        """Photometric edges of the window BA: the same pairs as the flow edges."""
        if self.photo_weight <= 0:
            return None
        pk = keys
        ii = torch.tensor([local[i] for i, _ in pk], device=self.dev)
        jj = torch.tensor([local[j] for _, j in pk], device=self.dev)
        return self._photo_term([self.kfs[i].photo for i in ids], ii, jj)

    # ------------------------------------------------------------------ loops
    def _close_loops(self, kid: int) -> bool:
        """Loop edges to covisible historical keyframes; a global solve when one disagrees."""
        if self.stats.loop_edges >= self.max_loop_edges:
            return False
        win = set(self._window_ids(kid))
        hist = [i for i in range(kid - self.loop_radius) if i not in win]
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
        need_global = False
        for h in self._unspaced(cands, kid):
            f_hk, f_kh = self._pair_edges_probe(h, kid)
            inl = min(float((f_hk.weight > 0.5).mean()), float((f_kh.weight > 0.5).mean()))
            if inl < self.loop_min_inliers:
                continue
            self._put_edge(h, kid, f_hk, loop=True)
            self._put_edge(kid, h, f_kh, loop=True)
            # the new keyframe's pose as the loop edge alone measures it
            G_meas = self._pair_pose(h, kid)
            self.edges[(h, kid)].rel = G_meas @ se3.inv(self.G[h])
            dt_m, dr_deg = loop_correction(G_meas, self.G[kid])
            self.stats.loop_log.append((h, kid, dt_m, dr_deg))
            if dt_m > self.loop_min_correction[0] or dr_deg > self.loop_min_correction[1]:
                need_global = True
        if need_global:
            self._global_solve()
            self.stats.loop_closures += 1
        return need_global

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
            a.image,
            b.image,
            a.depth_small,
            b.depth_small,
            self.G[i].cpu().numpy(),
            self.G[j].cpu().numpy(),
        )

    def _pair_pose(self, h: int, k: int) -> torch.Tensor:
        """w2c pose of keyframe k from the (h, k) edges alone, h fixed."""
        keys = [(h, k), (k, h)]
        edges = self._stack_edges(keys, {h: 0, k: 1})
        idx = torch.tensor([h, k], device=self.dev)
        pv = torch.stack([self.kfs[h].prior_valid, self.kfs[k].prior_valid])
        edges.weight = edges.weight * pv[edges.ii]
        fixed = torch.tensor([True, False], device=self.dev)
        G, _, _ = dba.bundle_adjust(
            self.G[idx],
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
        """Pose graph (loop edges measured, others at their current relative pose), then global BA."""
        odom = [k for k, e in self.edges.items() if not e.loop and k[0] < k[1]]
        loops = [k for k, e in self.edges.items() if e.loop and k[0] < k[1]]
        Z = torch.stack([self.edges[k].rel for k in loops])
        t = lambda ks, n: torch.tensor([k[n] for k in ks], dtype=torch.long, device=self.dev)
        N = len(self.kfs)
        allkeys = list(self.edges)
        edges = self._stack_edges(allkeys, {i: i for i in range(N)})
        zp = torch.stack([kf.z_prior for kf in self.kfs])
        pv = torch.stack([kf.prior_valid for kf in self.kfs])
        photo = None
        if self.photo_weight > 0 and self.global_ba_iters > 0:
            photo = self._photo_term([kf.photo for kf in self.kfs], edges.ii, edges.jj)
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
            self.global_ba_iters,
            huber_px=self.huber_px,
            photo=photo,
        )
        self.stats.global_solves += 1

    # ------------------------------------------------------------------ outputs
    def _c2w(self, i: int) -> np.ndarray:
        return np.linalg.inv(self.G[i].cpu().numpy())

    def trajectory(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world of every frame, re-anchored to its keyframe's current pose."""
        if not self.frames:
            return np.zeros((0, 4, 4))
        G = self.G.cpu().numpy()
        return np.stack([np.linalg.inv(rel @ G[k]) for k, rel in self.frames])

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """Keyframe id -> (4, 4) camera-to-world."""
        return {i: self._c2w(i) for i in range(len(self.kfs))}

    def keyframe_frame_indices(self) -> dict[int, int]:
        """Keyframe id -> index of the frame it was made from."""
        return {i: kf.frame_index for i, kf in enumerate(self.kfs)}


def make_tracker(cfg: TrackingConfig, intrinsics: Intrinsics) -> Tracker:
    """The tracker a TrackingConfig describes (CUDA when available)."""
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
        kf_flow_px=cfg.kf_flow_px,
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
        photo_weight=cfg.photo_weight,
        photo_stride=cfg.photo_stride,
        device="cuda" if torch.cuda.is_available() else "cpu",
    )
