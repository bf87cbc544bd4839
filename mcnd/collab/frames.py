"""One global frame for N agents: a small robust pose graph over agent frames.

Nodes are agent frames (each agent's first camera); an edge is a verified
inter-agent loop: ``T_ab`` maps points of agent b's frame into agent a's,
with the RANSAC inliers and residual that support it. The global frame of a
connected component is the frame of its lowest agent id.

The solver (hand-written, a few agents and edges; no gtsam needed):

1. per pair of agents, the edges are reduced to a consensus: the largest
   set agreeing within ``agree_m`` / ``agree_deg`` of one of them (ties:
   more inliers) is averaged (inlier-weighted chordal mean); the rest are
   outliers;
2. a maximum spanning tree of the pairs (weight: inliers of the consensus)
   from the root gives the first estimate;
3. where pairs form cycles, Gauss-Newton over the non-root agent frames
   with a Cauchy kernel, then any pair whose residual stays above
   ``agree_m`` / ``agree_deg`` is an outlier and the solve repeats without it.

    g = AgentFrameGraph()
    g.add(InterAgentEdge(a=1, kf_a=3, b=2, kf_b=7, T_ab=T, inliers=40, rmse_m=0.004))
    sol = g.solve(me=2)          # FrameSolution: root 1, T_to_global[2], component [1, 2]
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from mcnd.collab.align import rigid_error


@dataclass(frozen=True)
class InterAgentEdge:
    """A verified overlap: T_ab (4, 4) maps agent b's frame into agent a's (a != b)."""

    a: int
    kf_a: int
    b: int
    kf_b: int
    T_ab: np.ndarray
    inliers: int
    rmse_m: float

    def key(self) -> tuple[int, int, int, int]:
        """Order-free identity of the edge: (low agent, its kf, high agent, its kf)."""
        return (self.a, self.kf_a, self.b, self.kf_b) if self.a < self.b else self.flipped().key()

    def flipped(self) -> InterAgentEdge:
        """The same edge seen from b: T_ba = T_ab^-1."""
        return InterAgentEdge(
            self.b,
            self.kf_b,
            self.a,
            self.kf_a,
            np.linalg.inv(self.T_ab),
            self.inliers,
            self.rmse_m,
        )

    def oriented(self) -> InterAgentEdge:
        """The edge with a < b."""
        return self if self.a < self.b else self.flipped()


@dataclass
class FrameSolution:
    """Where one agent's frame sits: root (global frame's agent id), component (sorted
    agent ids sharing it), T_to_global: agent -> (4, 4) own frame -> global frame for
    every agent of the component, outliers: keys of the edges left out."""

    root: int
    component: list[int]
    T_to_global: dict[int, np.ndarray]
    outliers: list[tuple[int, int, int, int]] = field(default_factory=list)


def mean_transform(Ts: list[np.ndarray], weights: list[float]) -> np.ndarray:
    """Weighted chordal mean of rigid transforms: mean rotation projected onto SO(3)."""
    w = np.asarray(weights, np.float64)
    w = w / w.sum()
    M = sum(wi * T[:3, :3] for wi, T in zip(w, Ts, strict=True))
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = sum(wi * T[:3, 3] for wi, T in zip(w, Ts, strict=True))
    return out


class AgentFrameGraph:
    """Inter-agent edges known to one agent, and the global frame they imply."""

    def __init__(self, agree_m: float = 0.05, agree_deg: float = 3.0):
        self.agree_m, self.agree_deg = agree_m, agree_deg
        self.edges: dict[tuple[int, int, int, int], InterAgentEdge] = {}

    def add(self, e: InterAgentEdge) -> bool:
        """Add (or replace) an edge; False if an identical one was already there."""
        k = e.key()
        old = self.edges.get(k)
        o = e.oriented()
        if old is not None and np.allclose(old.T_ab, o.T_ab) and old.inliers == o.inliers:
            return False
        self.edges[k] = o
        return True

    def _agree(self, A: np.ndarray, B: np.ndarray) -> bool:
        dt, dr = rigid_error(A, B)
        return dt <= self.agree_m and dr <= self.agree_deg

    def _pairs(self) -> tuple[dict[tuple[int, int], tuple[np.ndarray, float]], list]:
        """Per agent pair (a < b): consensus T_ab and its support; the outlier edge keys."""
        by_pair: dict[tuple[int, int], list[InterAgentEdge]] = {}
        for e in self.edges.values():
            by_pair.setdefault((e.a, e.b), []).append(e)
        pairs, outliers = {}, []
        for p, es in by_pair.items():
            best = None
            for e in es:
                agree = [f for f in es if self._agree(f.T_ab, e.T_ab)]
                score = (len(agree), sum(f.inliers for f in agree))
                if best is None or score > best[0]:
                    best = (score, agree)
            agree = best[1]
            keep = {f.key() for f in agree}
            outliers += [f.key() for f in es if f.key() not in keep]
            T = mean_transform([f.T_ab for f in agree], [max(f.inliers, 1) for f in agree])
            pairs[p] = (T, float(sum(f.inliers for f in agree)))
        return pairs, outliers

    def solve(self, me: int) -> FrameSolution:
        """The component of `me`, its root (lowest id) and every member's T own -> global."""
        pairs, outliers = self._pairs()
        dropped: set[tuple[int, int]] = set()
        for _ in range(len(pairs) + 1):
            live = {p: v for p, v in pairs.items() if p not in dropped}
            comp = _component(me, live)
            root = min(comp)
            X = _spanning_tree(root, comp, live)
            sub = {p: v for p, v in live.items() if p[0] in comp and p[1] in comp}
            if len(sub) >= len(comp):  # cycles: refine all jointly, robustly
                X = _robust_refine(root, X, sub)
                bad = [p for p, (T, _) in sub.items() if not self._agree(X[p[0]] @ T, X[p[1]])]
                if bad:
                    worst = max(bad, key=lambda p: rigid_error(X[p[0]] @ sub[p][0], X[p[1]])[0])
                    dropped.add(worst)
                    continue
            break
        for p in dropped:
            outliers += [k for k, e in self.edges.items() if (e.a, e.b) == p]
        return FrameSolution(root, sorted(comp), X, sorted(set(outliers)))


def _component(me: int, pairs: dict) -> set[int]:
    comp, todo = {me}, [me]
    while todo:
        x = todo.pop()
        for a, b in pairs:
            for u, v in ((a, b), (b, a)):
                if u == x and v not in comp:
                    comp.add(v)
                    todo.append(v)
    return comp


def _spanning_tree(root: int, comp: set[int], pairs: dict) -> dict[int, np.ndarray]:
    """Prim's maximum spanning tree from root: X[k] = T(agent k -> root frame)."""
    X = {root: np.eye(4)}
    while len(X) < len(comp):
        best = None
        for (a, b), (T, w) in pairs.items():
            if (a in X) != (b in X) and (best is None or w > best[0]):
                best = (w, a, b, T)
        if best is None:
            break
        _, a, b, T = best
        if a in X:
            X[b] = X[a] @ T
        else:
            X[a] = X[b] @ np.linalg.inv(T)
    return X


def _log(T: np.ndarray, scale_m: float, scale_rad: float) -> np.ndarray:
    """(4, 4) near-identity -> (6,) [rotvec / scale_rad, t / scale_m]."""
    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return np.concatenate([rv / scale_rad, T[:3, 3] / scale_m])


def _exp(x: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
    T[:3, 3] = x[3:]
    return T


def _robust_refine(
    root: int,
    X: dict[int, np.ndarray],
    pairs: dict[tuple[int, int], tuple[np.ndarray, float]],
    iters: int = 20,
) -> dict[int, np.ndarray]:
    """Gauss-Newton with a Cauchy kernel over the non-root frames (numeric Jacobians).

    Residual of pair (a, b): log(X_b^-1 X_a T_ab), scaled by 5 cm and 3 degrees.
    """
    free = sorted(k for k in X if k != root)
    if not free:
        return X
    X = {k: v.copy() for k, v in X.items()}
    idx = {k: i for i, k in enumerate(free)}
    sm, sr = 0.05, np.radians(3.0)

    def residuals(Xs):
        return [
            _log(np.linalg.inv(Xs[b]) @ Xs[a] @ T, sm, sr) * np.sqrt(w)
            for (a, b), (T, w) in pairs.items()
        ]

    for _ in range(iters):
        r = residuals(X)
        H = np.zeros((6 * len(free), 6 * len(free)))
        g = np.zeros(6 * len(free))
        for (pa, (T, w)), rp in zip(pairs.items(), r, strict=True):
            a, b = pa
            c2 = float(rp @ rp) / max(w, 1e-9)
            rho = 1.0 / (1.0 + c2)  # Cauchy weight (scale 1 in the scaled units)
            J = np.zeros((6, 6 * len(free)))
            for k in (a, b):
                if k not in idx:
                    continue
                for d in range(6):
                    dx = np.zeros(6)
                    dx[d] = 1e-6
                    Xp = dict(X)
                    Xp[k] = _exp(dx) @ X[k]
                    rr = _log(np.linalg.inv(Xp[b]) @ Xp[a] @ T, sm, sr) * np.sqrt(w)
                    J[:, 6 * idx[k] + d] = (rr - rp) / 1e-6
            H += rho * J.T @ J
            g += rho * J.T @ rp
        step = -np.linalg.solve(H + 1e-9 * np.eye(len(g)), g)
        for k, i in idx.items():
            X[k] = _exp(step[6 * i : 6 * i + 6]) @ X[k]
        if np.linalg.norm(step) < 1e-9:
            break
    return X
