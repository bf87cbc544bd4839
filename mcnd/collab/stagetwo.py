"""Registration stage two: the agent's own keyframe poses re-optimised in the global frame.

Stage one (frames.py) moves an agent's whole trajectory rigidly by T own -> global.
Its own drift stays: where the agent meets a peer in several places, the rigid move
fits them on average and none exactly. Stage two keeps the aligned pairs fixed and
bends the agent's own trajectory to them: a pose graph over its keyframes, with

- odometry edges between consecutive keyframes (the relative poses its tracker
  estimated, information from ``sigma_odom_m`` / ``sigma_odom_deg``; the tightest
  sigma whose bent trajectory meets its anchors within half their sigma, doubled from
  ``sigma_odom_m`` up to ``sigma_odom_max_m``: a good tracker's few-mm disagreements
  with its anchors are mostly the anchors' noise, a drift of centimetres is not), and
- one anchor per inter-agent edge to a peer of a lower id (the pair's fixed side):
  the camera pose that edge's measurement and the peer's keyframe pose give in the
  global frame, information from ``sigma_anchor_m`` / ``sigma_anchor_deg``, with a
  Cauchy kernel so one bad anchor cannot bend the trajectory.

Non-keyframes follow their keyframes: each frame takes the correction of the keyframes
on either side of it, interpolated by frame index. Only the agent of the higher id of a
pair bends (the lower one is that pair's fixed side), so two agents never both move to
meet each other's old poses.

    anchors = [Anchor(frame=12, T_global=G_peer @ P_peer_kf @ T_cam, weight=1.0)]
    res = bend_to_anchors(poses, G, kf_frames, anchors, StageTwoParams())
    res.poses  # (N, 4, 4) camera-to-global of every frame
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mcnd.geometry import se3
from mcnd.tracking.posegraph import pose_graph_optimise


@dataclass(frozen=True)
class StageTwoParams:
    """Standard deviations of the pose-graph terms (metres, degrees): odometry between
    consecutive keyframes (sigma_odom_m the tightest tried, doubled up to
    sigma_odom_max_m while the bent trajectory misses its inlier anchors by more than
    half sigma_anchor_m on average), and anchors (an inter-agent edge's camera pose);
    cauchy_m: the Cauchy kernel's scale on an anchor's translation residual; rounds:
    reweighting rounds."""

    sigma_odom_m: float = 0.0005
    sigma_odom_max_m: float = 0.004
    sigma_odom_deg: float = 0.1
    sigma_anchor_m: float = 0.01
    sigma_anchor_deg: float = 0.5
    cauchy_m: float = 0.02
    rounds: int = 3


@dataclass(frozen=True)
class Anchor:
    """Where an own keyframe's camera (frame index `frame`) sits in the global frame
    according to an inter-agent edge: T_global (4, 4) camera -> global; weight > 0."""

    frame: int
    T_global: np.ndarray
    weight: float = 1.0


@dataclass
class StageTwoResult:
    """poses (N, 4, 4) camera -> global of every frame; anchors: how many were used;
    anchor_before_m / anchor_after_m: mean translation distance of the anchored cameras
    from their anchors with the rigid move alone and after bending; moved_max_m: the
    largest change of a camera position against the rigid move; sigma_odom_m: the
    odometry sigma used (0 with no anchor)."""

    poses: np.ndarray
    anchors: int
    anchor_before_m: float
    anchor_after_m: float
    moved_max_m: float
    sigma_odom_m: float = 0.0

    def to_json(self) -> dict:
        return {
            "anchors": self.anchors,
            "anchor_before_m": round(self.anchor_before_m, 6),
            "anchor_after_m": round(self.anchor_after_m, 6),
            "moved_max_m": round(self.moved_max_m, 6),
            "sigma_odom_m": round(self.sigma_odom_m, 6),
        }


def _info(sigma_m: float, sigma_deg: float, n: int) -> torch.Tensor:
    d = [1 / sigma_m**2] * 3 + [1 / np.deg2rad(sigma_deg) ** 2] * 3
    return torch.diag(torch.tensor(d, dtype=torch.float64)).expand(n, 6, 6).clone()


def interpolate_corrections(C: np.ndarray, kf_frames: np.ndarray, n: int) -> np.ndarray:
    """Per-frame corrections from per-keyframe ones.

    C: (K, 4, 4) left corrections of the keyframes (new pose = C @ old pose), at frame
    indices kf_frames (K,) increasing; n: number of frames. Returns (n, 4, 4): frames
    between two keyframes interpolate on SE(3) (C0 exp(s log(C0^-1 C1))), frames before
    the first / after the last take that keyframe's correction."""
    Ct = torch.as_tensor(C, dtype=torch.float64)
    idx = np.arange(n)
    hi = np.clip(np.searchsorted(kf_frames, idx, side="left"), 0, len(kf_frames) - 1)
    lo = np.clip(hi - 1, 0, len(kf_frames) - 1)
    lo = np.where(kf_frames[hi] <= idx, hi, lo)  # at or past a keyframe: that one
    f0, f1 = kf_frames[lo].astype(np.float64), kf_frames[hi].astype(np.float64)
    s = np.where(f1 > f0, (idx - f0) / np.maximum(f1 - f0, 1e-9), 0.0).clip(0.0, 1.0)
    C0, C1 = Ct[lo], Ct[hi]
    d = se3.log(se3.inv(C0) @ C1) * torch.as_tensor(s, dtype=torch.float64)[:, None]
    return (C0 @ se3.exp(d)).numpy()


def bend_to_anchors(
    poses: np.ndarray,
    T_to_global: np.ndarray,
    kf_frames: np.ndarray,
    anchors: list[Anchor],
    params: StageTwoParams,
) -> StageTwoResult:
    """Stage two for one agent.

    poses: (N, 4, 4) camera -> own frame of every input frame (the tracker's);
    T_to_global: (4, 4) own frame -> global (stage one); kf_frames: (K,) frame indices of
    the keyframes (the pose-graph nodes); anchors: on keyframes (an anchor on another
    frame is ignored). Returns every frame's camera -> global pose; with no anchor, the
    rigid move alone."""
    P = np.asarray(T_to_global, np.float64)[None] @ np.asarray(poses, np.float64)
    kf = np.unique(np.asarray(kf_frames, np.int64))
    kf = kf[(kf >= 0) & (kf < len(P))]
    node = {int(f): i for i, f in enumerate(kf)}
    anchors = [a for a in anchors if int(a.frame) in node and a.weight > 0]
    if not anchors or len(kf) == 0:
        return StageTwoResult(P, 0, 0.0, 0.0, 0.0)
    K, A = len(kf), len(anchors)
    W = torch.as_tensor(np.linalg.inv(P[kf]), dtype=torch.float64)  # world -> camera
    Wa = torch.as_tensor(
        np.stack([np.linalg.inv(np.asarray(a.T_global, np.float64)) for a in anchors])
    )
    G0 = torch.cat([W, Wa])
    odo_i = torch.arange(K - 1)
    odo_j = odo_i + 1
    anc_i = torch.arange(K, K + A)  # the anchors: fixed nodes
    anc_j = torch.tensor([node[int(a.frame)] for a in anchors])
    ii, jj = torch.cat([odo_i, anc_i]), torch.cat([odo_j, anc_j])
    Z = torch.cat([W[odo_j] @ se3.inv(W[odo_i]), torch.eye(4, dtype=torch.float64).expand(A, 4, 4)])
    fixed = torch.zeros(K + A, dtype=torch.bool)
    fixed[K:] = True
    info_anc0 = _info(params.sigma_anchor_m, params.sigma_anchor_deg, A)
    wts = torch.tensor([float(a.weight) for a in anchors], dtype=torch.float64)
    sigma = params.sigma_odom_m
    while True:
        info_odo = _info(sigma, params.sigma_odom_deg, K - 1)
        G = G0
        robust = torch.ones(A, dtype=torch.float64)
        for _ in range(max(params.rounds, 1)):
            info = torch.cat([info_odo, info_anc0 * (wts * robust)[:, None, None]])
            G = pose_graph_optimise(G0, ii, jj, Z, info, fixed, iters=10)
            dist = _anchor_dist(G[:K][anc_j], Wa)
            robust = 1.0 / (1.0 + (dist / params.cauchy_m) ** 2)
        inl = robust > 0.5
        miss = float(dist[inl].mean()) if bool(inl.any()) else 0.0
        if miss <= 0.5 * params.sigma_anchor_m or sigma * 2 > params.sigma_odom_max_m + 1e-12:
            break
        sigma *= 2  # the anchors say the drift is larger than the odometry allows
    P_new_kf = se3.inv(G[:K]).numpy()
    C = P_new_kf @ np.linalg.inv(P[kf])
    out = interpolate_corrections(C, kf, len(P)) @ P
    before = _anchor_dist(W[anc_j], Wa)
    after = _anchor_dist(G[:K][anc_j], Wa)
    moved = np.linalg.norm(out[:, :3, 3] - P[:, :3, 3], axis=1)
    return StageTwoResult(
        out, A, float(before.mean()), float(after.mean()), float(moved.max()), sigma
    )


def _anchor_dist(W: torch.Tensor, Wa: torch.Tensor) -> torch.Tensor:
    """Camera-centre distance (m) between world -> camera poses W and Wa, (A, 4, 4) each."""
    return torch.linalg.norm(se3.inv(W)[:, :3, 3] - se3.inv(Wa)[:, :3, 3], dim=1)


def anchors_from_edges(
    me: int,
    edges: list[dict],
    kf_frame: dict[int, int],
    peer_kf_poses: dict[int, dict[int, np.ndarray]],
    T_to_global: dict[int, np.ndarray],
    outliers: set[tuple[int, int, int, int]] | None = None,
) -> list[Anchor]:
    """Anchors of agent `me` from its inter-agent edges (frames.json's edge records:
    a < b, kf_a, kf_b, T_cam mapping b's camera into a's) to peers of a lower id whose
    frame is known: camera of own keyframe kf_b -> global = G_a P_a T_cam, P_a the peer's
    keyframe pose (its own frame) and G_a its frame -> global. kf_frame: own keyframe id
    -> frame index."""
    out = []
    for e in edges:
        a, b = int(e["a"]), int(e["b"])
        if b != me or a >= me or e.get("outlier") or "T_cam" not in e:
            continue
        if outliers and (a, int(e["kf_a"]), b, int(e["kf_b"])) in outliers:
            continue
        Pa = peer_kf_poses.get(a, {}).get(int(e["kf_a"]))
        f = kf_frame.get(int(e["kf_b"]))
        if Pa is None or f is None or a not in T_to_global:
            continue
        T = np.asarray(T_to_global[a], np.float64) @ np.asarray(Pa, np.float64)
        out.append(Anchor(int(f), T @ np.asarray(e["T_cam"], np.float64), 1.0))
    return out
