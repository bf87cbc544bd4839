"""Fusion with registered peers, as the daemon runs it between keyframes (no zenoh here).

`Fusion` keeps, per registered peer, the peer's field rebuilt from the
weights received (in the peer's frame) and its keyframe poses; when the
peer's field changed enough since the last round (`due`), `run_round`
computes the overlap region in the own frame and runs a bounded
distillation round on the own chain (mcnd.collab.distill): the SDF and
colour agreement on region points, the own data loss on rays of all own
keyframes (`own_rays` a step, weighted `own_weight`) riding along so nothing
observed is forgotten, and optionally depth and colour agreement on rays of
the own keyframes that end in the region (`rays` a step; off by default:
measured, it cost own accuracy and did not speed agreement); one Adam on
the own encodings, kept across rounds.

Frames: T_own, T_peer are each agent's T(own frame -> global frame) from
the registration (mcnd.collab.frames); the round works in the own frame,
so the peer's points are moved by T_peer_from_own = T_peer^-1 T_own.

Bandwidth: `focus` names the own parameter rows that carry the last round's
overlap with a peer (mcnd.collab.region.field_rows), which the weight
encoder for that peer sends at the finer change threshold; `PullSchedule`
spaces the pulls of a peer's weights out once the two fields agree;
`budgeted_reply` holds what a peer is sent to the run's byte budget
(`WeightsBudget`), keeping room for the final map, and sends a delta while SLAM
runs only once the overlap rows moved (`overlap_change`). Measured (bench/fusion.py,
300 frames): at 850 kB a peer nothing fits beside that reserve while SLAM runs,
so each agent gets the other's last field once, after SLAM (0.72-0.74 MB), and
distils one final round.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from mcnd.collab.align import rigid_error
from mcnd.collab.distill import DistillResult, FrameQuery, distill_round
from mcnd.collab.region import OverlapRegion, backproject_depths, field_rows, overlap_region
from mcnd.mapping.adam import Adam


@dataclass
class PeerField:
    """A peer's field as last received: chain (peer frame), its version, keyframe poses."""

    agent: int
    chain: object  # SubmapChain
    version: int
    kf_poses: dict[int, np.ndarray] = field(default_factory=dict)  # peer frame
    changed: float = float("inf")  # relative change of its parameters since the last round
    # the chain's parameter tensors at the last round (references, not a copy: a load
    # builds new modules, so these are never written; once the chain holds the version of
    # the last round they are its own tensors and cost nothing)
    _ref: tuple[torch.Tensor, ...] | None = None


def spaced_views(poses: np.ndarray, min_step_m: float, min_step_deg: float, max_views: int):
    """Indices of poses (N, 4, 4) along a path, the first and then each one min_step_m or
    min_step_deg from the last kept (keyframes come every few cm: most views of a slow
    camera repeat their neighbours), then at most max_views of those, evenly spaced."""
    keep = [0] if len(poses) else []
    for i in range(1, len(poses)):
        m, deg = rigid_error(poses[i], poses[keep[-1]])
        if m >= min_step_m or deg >= min_step_deg:
            keep.append(i)
    return keep[:: max(1, -(-len(keep) // max(1, max_views)))]


@dataclass
class FusionRound:
    peer: int
    peer_version: int
    region_voxels: int
    own_kfs: int
    peer_kfs: int
    result: DistillResult | None  # None when the region was empty

    def to_json(self) -> dict:
        r = self.result
        return {
            "peer": self.peer,
            "peer_version": self.peer_version,
            "region_voxels": self.region_voxels,
            "own_kfs": self.own_kfs,
            "peer_kfs": self.peer_kfs,
            "iters": r.iters if r else 0,
            "seconds": round(r.seconds, 3) if r else 0.0,
            "disagreement_before_cm": r.disagreement_before_cm if r else None,
            "disagreement_after_cm": r.disagreement_after_cm if r else None,
            "last_terms": dict(vars(r.last)) if r and r.last else None,  # own: no forgetting
        }


def _param_vector(chain) -> np.ndarray:
    return _flat(tuple(chain.parameters()))


def _flat(tensors: tuple[torch.Tensor, ...]) -> np.ndarray:
    """(N,) float32: the tensors flattened and concatenated, on the CPU."""
    with torch.no_grad():
        return torch.cat([t.detach().reshape(-1).float().cpu() for t in tensors]).numpy()


def _ref_of(chain) -> tuple[torch.Tensor, ...]:
    """The chain's parameter tensors now, detached (sharing their storage)."""
    return tuple(p.detach() for p in chain.parameters())


class Fusion:
    """Peers' fields and distillation rounds for one agent."""

    def __init__(
        self,
        make_chain: Callable[[], object],
        K: np.ndarray,
        width: int,
        height: int,
        truncation_m: float,
        far_m: float,
        voxel_m: float = 0.1,
        iters: int = 20,
        n_points: int = 2048,
        lr: float = 0.005,
        min_change: float = 0.02,
        seed: int = 0,
        n_rays: int = 0,
        n_own_rays: int = 0,
        loss_weights=None,
        own_weight: float = 1.0,
        min_interval_s: float = 0.0,
        clock: Callable[[], float] | None = None,
        warmup_steps: int = 0,
    ):
        self.make_chain = make_chain
        self.K, self.width, self.height = np.asarray(K, np.float64), int(width), int(height)
        self.truncation_m, self.far_m, self.voxel_m = truncation_m, far_m, voxel_m
        self.iters, self.n_points, self.lr, self.min_change = iters, n_points, lr, min_change
        self.rng = np.random.default_rng(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.n_rays, self.n_own_rays, self.loss_weights = n_rays, n_own_rays, loss_weights
        self.own_weight = float(own_weight)
        self.min_interval_s = min_interval_s
        self.warmup_steps = int(warmup_steps)
        import time

        self.clock = clock or time.monotonic
        self._last_round: dict[int, float] = {}
        self._regions: dict[int, OverlapRegion] = {}  # the last round's region per peer
        self.peers: dict[int, PeerField] = {}
        self.rounds: list[FusionRound] = []
        self._opt: tuple[tuple[int, ...], Adam] | None = None

    # ---- what arrives from the peer ----------------------------------------------------

    def set_peer_weights(self, peer: int, state: dict[str, np.ndarray], version: int) -> None:
        """The peer's field state (SubmapChain.state() arrays) at `version`.

        On a CPU chain the peer's field is built on the state's float32 arrays, not a copy
        of them (SubmapChain.load_state share): the caller's received weights (the base its
        next delta applies to) and the chain are one copy of the field; neither is written
        in place (protocol.deltas.apply copies what a delta changes; the chain is only
        queried, its parameters frozen)."""
        pf = self.peers.get(peer)
        if pf is None:
            pf = self.peers[peer] = PeerField(peer, self.make_chain(), version)
        pf.chain.load_state({k: v for k, v in state.items() if k.startswith("submap")}, share=True)
        pf.chain.eval()
        for p in pf.chain.parameters():
            p.requires_grad_(False)
        pf.version = version
        vec = _param_vector(pf.chain)
        ref = None if pf._ref is None else _flat(pf._ref)
        if ref is None or len(ref) != len(vec):
            pf.changed = float("inf")
        else:
            pf.changed = float(np.linalg.norm(vec - ref) / (np.linalg.norm(ref) + 1e-12))

    def set_peer_keyframes(self, peer: int, poses: dict[int, np.ndarray]) -> None:
        """The peer's keyframe poses (peer frame), merged into what is known."""
        pf = self.peers.get(peer)
        if pf is not None:
            pf.kf_poses.update({int(k): np.asarray(v, np.float64) for k, v in poses.items()})

    def due(self, peer: int, any_time: bool = False) -> bool:
        """A round is due when the peer's field is known and changed enough since the last
        round, at most one round per min_interval_s (any_time: whatever the interval)."""
        pf = self.peers.get(peer)
        if pf is None or not pf.kf_poses or pf.changed < self.min_change:
            return False
        last = self._last_round.get(peer)
        return any_time or last is None or self.clock() - last >= self.min_interval_s

    def version_of(self, peer: int) -> int | None:
        pf = self.peers.get(peer)
        return None if pf is None else pf.version

    @classmethod
    def from_config(cls, cfg, intrinsics, device="cpu", seed: int = 0):
        """The factory: the run's config (its fusion, field, mapping and render sections)
        and the own camera."""
        from mcnd.field.hybrid import SubmapChain
        from mcnd.mapping.losses import LossWeights

        fc, field_cfg = cfg.fusion, cfg.field
        truncation_m, far_m = cfg.mapping.truncation_m, cfg.render.far_m
        loss_weights = LossWeights.from_config(cfg.mapping)

        return cls(
            lambda: SubmapChain(field_cfg, device),
            intrinsics.K,
            intrinsics.width,
            intrinsics.height,
            truncation_m,
            far_m,
            voxel_m=fc.voxel_m,
            iters=fc.iters,
            n_points=fc.points,
            lr=fc.lr,
            min_change=fc.min_change,
            seed=seed,
            n_rays=fc.rays,
            n_own_rays=fc.own_rays,
            loss_weights=loss_weights,
            own_weight=fc.own_weight,
            min_interval_s=fc.min_interval_s,
            warmup_steps=fc.warmup_steps,
        )

    # ---- a round -------------------------------------------------------------------------

    def sensor_far(self, store) -> float:
        """The depth range of the sensor: the own keyframes' farthest valid depth (+ 0.3 m),
        at most far_m; the peer's camera is taken to be of the same kind."""
        d = store.depth_images()
        dmax = float(d.max()) if d.numel() else 0.0
        return min(self.far_m, dmax + 0.3) if dmax > 0 else self.far_m

    def region(self, store, T_own: np.ndarray, T_peer: np.ndarray, peer: int) -> OverlapRegion:
        """The overlap with `peer` in the own frame (store: the own KeyframeStore)."""
        pf = self.peers[peer]
        T_own_from_peer = np.linalg.inv(T_own) @ T_peer
        ids = sorted(pf.kf_poses)
        peer_c2w = np.stack([T_own_from_peer @ pf.kf_poses[i] for i in ids])
        from mcnd.collab.merge import grid_K

        depth = store.depth_images().cpu().numpy()
        c2w = np.stack([store.pose(i) for i in range(len(store))])
        Ks = grid_K(self.K, store.stride)
        pts, which = backproject_depths(depth, c2w, Ks)
        return overlap_region(
            pts,
            which,
            list(store.ids),
            peer_c2w,
            ids,
            self.K,
            self.width,
            self.height,
            0.1,
            self.far_m,
            self.voxel_m,
        )

    def run_round(
        self,
        peer: int,
        chain,
        renderer,
        store,
        T_own: np.ndarray,
        T_peer: np.ndarray,
        own_loss_fn: Callable[[], torch.Tensor] | None = None,
    ) -> FusionRound:
        """One bounded distillation round of the own `chain` towards `peer`'s field.

        With a renderer, the ray terms (n_rays) and the own data loss (n_own_rays, or
        own_loss_fn when given) join the region's SDF / colour agreement; renderer None:
        the region's points only."""
        pf = self.peers[peer]
        reg = self.region(store, T_own, T_peer, peer)
        res = None
        if len(reg):
            T_peer_from_own = np.linalg.inv(T_peer) @ T_own
            peer_q = FrameQuery(
                lambda x, with_color=True, color_mask=None: pf.chain.query(
                    x, None, with_color, color_mask
                ),
                T_peer_from_own,
            )
            own_q = lambda x, with_color=True, color_mask=None: chain.query(
                x, None, with_color, color_mask
            )
            dev = chain.device
            rays_fn = None
            if renderer is not None and self.n_rays > 0:
                slots = [s for s in map(store.slot_of, reg.own_kfs) if s is not None]
                if slots:  # own keyframes that see the overlap, through both fields
                    rays_fn = lambda: self._rays(store, slots, self.n_rays, dev, reg)  # noqa: E731
            if own_loss_fn is None and renderer is not None and self.n_own_rays > 0:
                # no forgetting: the own data loss on rays of all own keyframes
                w = self.own_weight
                own_loss_fn = lambda: w * self._own_loss(own_q, renderer, store, dev)  # noqa: E731
            opt = self._optimizer(chain)
            res = distill_round(
                own_q,
                peer_q,
                opt,
                reg,
                renderer,
                self.truncation_m,
                self.iters,
                self.n_points,
                self.rng,
                rays_fn=rays_fn,
                own_loss_fn=own_loss_fn,
                device=dev,
            )
        pf._ref, pf.changed = _ref_of(pf.chain), 0.0
        self._last_round[peer] = self.clock()
        self._regions[peer] = reg
        rnd = FusionRound(peer, pf.version, len(reg), len(reg.own_kfs), len(reg.peer_kfs), res)
        self.rounds.append(rnd)
        return rnd

    def _optimizer(self, chain) -> Adam:
        """Adam on the own chain's encodings, kept from round to round (its moments are
        what scale a step: a fresh Adam moves every entry with any gradient by about lr
        at its first steps); a new one when the parameters changed (a submap was added,
        a field reloaded). Only the encodings (tri-plane cells, hash entries): they are
        spatial, so the overlap's points move the overlap; the decoders are shared by
        the whole field and stepping them moved every surface (own accuracy 0.67 -> 2.5
        cm in a round). Its first warmup_steps steps ramp linearly up to lr (a new Adam's
        first steps move every entry with a gradient by about lr, whatever the
        gradient's size)."""
        enc = [p for f in chain.fields for p in f.encoding_parameters() if p.requires_grad]
        key = tuple(id(p) for p in enc)
        if self._opt is None or self._opt[0] != key:
            self._opt = (key, Adam(enc, lr=self.lr, warmup_steps=max(1, self.warmup_steps)))
        return self._opt[1]

    def optimizer_tensors(self) -> list[torch.Tensor]:
        """The distillation Adam's moment tensors (none before a round or after
        drop_optimizer), for a memory count."""
        opt = self._opt
        if opt is None:
            return []
        return [t for st in list(opt[1].state.values()) for t in st.values()]

    def drop_optimizer(self) -> None:
        """Forget the distillation's Adam (its moments: two float32 copies of the own
        encodings, ~9 MB at the soak's size); a later round starts a fresh one, warm-up
        included. The daemon calls it after its final round (#11 soak)."""
        self._opt = None

    def focus(self, peer: int, chain) -> dict[str, np.ndarray] | None:
        """The own chain's parameter rows (state() names -> (n_rows,) bool) that carry the
        last round's overlap with `peer` (None before a round found one)."""
        reg = self._regions.get(peer)
        if reg is None or not len(reg):
            return None
        return field_rows(chain, reg.centres, reg.voxel_m)

    def last_disagreement_cm(self, peer: int) -> float | None:
        """The overlap disagreement with `peer` after its last round (None: no round yet)."""
        for r in reversed(self.rounds):
            if r.peer == peer and r.result is not None:
                return r.result.disagreement_after_cm
        return None

    @torch.no_grad()
    def rendered_views(
        self,
        peer: int,
        uv: torch.Tensor,
        grid_hw: tuple[int, int],
        far_m: float,
        max_views: int = 80,
        min_step_m: float = 0.05,
        min_step_deg: float = 3.0,
        step: int = 2,
        samples: int = 32,
        refine: int = 2,
    ) -> tuple[np.ndarray, np.ndarray]:
        """What the peer saw, without its images: depth of the first surface of the peer's
        field along the rays of its keyframes, on the own store's pixel
        grid uv (P, 2) of shape grid_hw (every `step`-th grid pixel cast, the rest copied;
        `samples` SDF samples a ray from 0.1 m to far_m, then `refine` false-position steps
        inside the first sign change). The keyframes: one every min_step_m or min_step_deg
        of the peer's path (spaced_views), at most max_views of them evenly. Returns c2w
        (M, 4, 4) in the peer's frame and depth
        (M, h, w), 0 = no surface. Measured on a 300-frame agent (30 views): 64 samples and
        no refinement took 3.9 s CPU, 32 + 2 took 2.2 s; they differ by 0.15 cm (median),
        both 1.2 cm from the sensor depth."""
        from mcnd.render.rays import first_surface, pixel_rays

        pf = self.peers[peer]
        ids = sorted(pf.kf_poses)
        if ids:
            poses = np.stack([pf.kf_poses[k] for k in ids])
            ids = [ids[i] for i in spaced_views(poses, min_step_m, min_step_deg, max_views)]
        h, w = grid_hw
        sub = uv.float().cpu().view(h, w, 2)[::step, ::step].reshape(-1, 2)
        hs, ws = -(-h // step), -(-w // step)
        K = torch.as_tensor(self.K, dtype=torch.float32)
        c2w, depth = [], []
        for k in ids:
            T = pf.kf_poses[k]
            o, d = pixel_rays(sub, K, torch.as_tensor(T, dtype=torch.float32))
            z = first_surface(pf.chain, o, d, 0.1, far_m, samples, refine).view(hs, ws)
            full = z.repeat_interleave(step, 0).repeat_interleave(step, 1)[:h, :w]
            c2w.append(T)
            depth.append(full.numpy())
        if not ids:
            return np.zeros((0, 4, 4)), np.zeros((0, h, w), np.float32)
        return np.stack(c2w), np.stack(depth).astype(np.float32)

    def _rays(self, store, slots: list[int], n: int, device, region: OverlapRegion | None = None):
        """Up to n rays of the given keyframe slots: (origins, dirs, sensor depth); with a
        region, only rays whose depth point lies in it (4n drawn)."""
        from mcnd.render.rays import pixel_rays

        smp = store.sample(n if region is None else 4 * n, slots, self.gen)
        T = store.poses_tensor().to(device)[smp.slot]
        o, d = pixel_rays(smp.uv, torch.as_tensor(self.K, dtype=torch.float32, device=device), T)
        dep = smp.depth
        if region is not None:
            end = (o + d * dep[:, None]).detach().cpu().double().numpy()
            keep = torch.as_tensor(region.contains(end) & (dep.cpu().numpy() > 0))
            keep = torch.nonzero(keep).squeeze(1)[:n].to(o.device)
            o, d, dep = o[keep], d[keep], dep[keep]
        return o, d, dep

    def _own_loss(self, own_q, renderer, store, device) -> torch.Tensor:
        """The own data loss (colour, depth, SDF, free space) on rays of all own keyframes."""
        from mcnd.mapping.losses import mapping_loss
        from mcnd.render.rays import pixel_rays

        smp = store.sample(self.n_own_rays, list(range(len(store))), self.gen)
        T = store.poses_tensor().to(device)[smp.slot]
        o, d = pixel_rays(smp.uv, torch.as_tensor(self.K, dtype=torch.float32, device=device), T)
        batch = renderer.render(own_q, o, d, smp.depth, perturb=True, generator=self.gen)
        loss, _ = mapping_loss(batch, smp.rgb, smp.depth, self.loss_weights)
        return loss

    def report(self) -> dict:
        return {
            "peers": {
                str(p): {"version": f.version, "keyframes": len(f.kf_poses)}
                for p, f in self.peers.items()
            },
            "rounds": [r.to_json() for r in self.rounds],
        }


class PullSchedule:
    """When to pull a peer's weights next: every base_s while the fields disagree (no round
    yet, or the last round left more than agree_cm of overlap disagreement) and the peer's
    field moves (its last reply had more than small_bytes); `factor` times longer each
    pull, up to max_s, once they agree or the replies are small; base_s again when `final`
    (this agent's SLAM is over: the peer's last map is fetched for the global map)."""

    def __init__(
        self, base_s: float, max_s: float, agree_cm: float, small_bytes: int, factor: float = 4.0
    ):
        self.base_s, self.max_s = float(base_s), max(float(max_s), float(base_s))
        self.agree_cm, self.small_bytes = float(agree_cm), int(small_bytes)
        self.factor = max(float(factor), 1.0)
        self.period_s = self.base_s

    def next(self, reply_bytes: int, disagreement_cm: float | None, final: bool = False) -> float:
        """The wait before the next pull, after a pull whose reply had reply_bytes."""
        agree = disagreement_cm is not None and disagreement_cm <= self.agree_cm
        if final or (not agree and reply_bytes > self.small_bytes):
            self.period_s = self.base_s
        else:
            self.period_s = min(self.factor * self.period_s, self.max_s)
        return self.period_s


def overlap_change(
    current: dict[str, np.ndarray], held: dict[str, np.ndarray], focus: dict[str, np.ndarray]
) -> float:
    """||current - held|| / ||held|| over the rows `focus` names (tensor name -> (n_rows,)
    bool over rows of the last axis, as DeltaEncoder's focus): how far the rows that carry
    the overlap moved since the version the peer holds. inf when focus names no row held."""
    num = den = 0.0
    for name, mask in focus.items():
        h = held.get(name)
        if h is None or name not in current:
            continue
        row = h.shape[-1] if h.ndim >= 2 and h.shape[-1] > 0 else 1
        m = np.asarray(mask, bool).reshape(-1)
        if m.size * row != h.size:
            continue
        a = np.asarray(current[name], np.float32).reshape(-1, row)[m]
        b = h.reshape(-1, row)[m].astype(np.float32, copy=False)  # a float16 mirror: exact
        num += float(np.sum((a - b) ** 2))
        den += float(np.sum(b**2))
    return float(np.sqrt(num / den)) if den > 0 else float("inf")


@dataclass
class BudgetVerdict:
    send: bool
    reason: str  # "sent", "budget" (would pass the run's budget), "still" (overlap did not move)


def field_submaps(state: dict[str, np.ndarray]) -> int:
    """How many submaps a field's state dict holds (SubmapChain.state's layout); 1 if none."""
    from mcnd.field.hybrid import SubmapChain

    return max(len(SubmapChain.state_submaps(state)), 1)


class WeightsBudget:
    """The weights bytes this agent may send ONE peer over the whole run, and when.

    budget_bytes (0: no budget): what the run may spend on this peer's weights replies,
    per submap of this agent's field (`units`, the most submaps served so far, set by
    budgeted_reply): a peer's global map needs the whole last field at least once, and a
    field that opened a second submap maps twice the space. With the budget for one
    submap whatever the chain, a two-submap field never fitted: in the 4-agent soak
    (600 frames, 850 kB) agent 4's final snapshot was 1.03 MB even at 4x its step, and
    all 54 of its peers' queries were held back for the whole run (0 replies).
    While SLAM runs, a reply goes only when it fits with `reserve` bytes left for the
    final map (the peer's global map needs this agent's last field; reserve: the size of
    a full snapshot of it, the caller's estimate) and, for a delta, when the rows that
    carry the overlap moved more than min_overlap_change (relative) since what the peer
    holds: a new round would change little otherwise. Once SLAM is over (final), a
    reply goes when it fits what is left. A reply held back is never lost: the peer
    keeps what it holds, the encoder keeps the change, the next query asks again; each
    is counted (held_back, held_back_bytes) and reported.

    Skipped encodes (while SLAM runs only): a reply held back by the budget is remembered
    (`_Held`: what the peer holds, the encoder's versions and full dtype, the focus, the
    submaps, the budget left, the bytes it needed); the next query is held back without
    an encode when it asks from the same base of the same encoder state, the field has
    as many submaps, the budget left has not grown, and either the version is the same
    (the encode would give the same bytes) or the held reply needed at least
    1 + skip_slack times what was left (a newer field's snapshot, or its delta from the
    same base, would have to be that much smaller: a field grows as it maps, and a delta
    from the same base carries what the older one did plus what moved since). In the
    soak 55-90 queries a daemon were held back this way, each fully encoded (0.06-0.11 s
    CPU). The final exchange (final) never skips: it is always encoded and tried, and
    a final field that does not fit is held back (and warned about) as before.
    held_back counts the skipped queries too, held_back_bytes their remembered sizes;
    skipped_encodes counts them."""

    def __init__(
        self, budget_bytes: int = 0, min_overlap_change: float = 0.0, skip_slack: float = 0.25
    ):
        self.budget_bytes = max(int(budget_bytes), 0)
        self.units = 1  # submaps of the field served: the budget is budget_bytes per submap
        self.min_overlap_change = float(min_overlap_change)
        self.skip_slack = max(float(skip_slack), 0.0)
        self.spent = 0
        self.held_back: dict[str, int] = {}
        self.held_back_bytes = 0
        self.skipped_encodes = 0
        self._held: _Held | None = None  # the last reply the budget held back, while SLAM runs
        self.reserve_of: tuple[int, int] = (-1, 0)  # (version, bytes of its full snapshot)
        self.lock = threading.Lock()  # one reply at a time: two could pass one check

    def left(self) -> float:
        return float("inf") if not self.budget_bytes else self.total() - self.spent

    def total(self) -> int:
        """The run's budget for this peer now: budget_bytes per submap served (0: none)."""
        return self.budget_bytes * self.units

    def grow(self, units: int) -> None:
        """The field served has `units` submaps: the budget follows (it never shrinks)."""
        self.units = max(self.units, int(units))

    def judge(
        self,
        nbytes: int,
        final: bool,
        reserve: int = 0,
        moved: float | None = None,
    ) -> BudgetVerdict:
        """May a reply of nbytes go now? moved: overlap_change of a delta (None: a full
        snapshot, or no overlap known yet: not gated)."""
        if not final and moved is not None and moved < self.min_overlap_change:
            return BudgetVerdict(False, "still")
        if nbytes + (0 if final else reserve) > self.left():
            return BudgetVerdict(False, "budget")
        return BudgetVerdict(True, "sent")

    def sent(self, nbytes: int) -> None:
        self.spent += int(nbytes)

    def hold(self, verdict: BudgetVerdict, nbytes: int) -> None:
        self.held_back[verdict.reason] = self.held_back.get(verdict.reason, 0) + 1
        self.held_back_bytes += int(nbytes)

    def remember(self, held: _Held | None) -> None:
        """The reply just held back by the budget (None: a reply went, or was held for
        another reason: the next query encodes)."""
        self._held = held

    def can_skip(self, key: tuple, focus, version: int, since: int | None) -> bool:
        """Whether a query while SLAM runs would be held back by the budget again, judged
        from the last held-back reply without encoding (see the class doc)."""
        h = self._held
        if h is None or h.key != key or h.focus is not focus or h.units != self.units:
            return False
        if self.left() > h.left or version < h.version or version == since:
            return False
        return version == h.version or h.need >= (1.0 + self.skip_slack) * h.left

    def skip(self) -> None:
        """A query held back without an encode: counted as held back by the budget."""
        self.skipped_encodes += 1
        self.hold(BudgetVerdict(False, "budget"), self._held.nbytes if self._held else 0)

    def report(self) -> dict:
        return {
            "budget_bytes": self.budget_bytes,
            "units": self.units,
            "spent_bytes": self.spent,
            "held_back": dict(self.held_back),
            "held_back_bytes": self.held_back_bytes,
            "skipped_encodes": self.skipped_encodes,
        }


@dataclass
class _Held:
    """A reply the budget held back while SLAM ran, as WeightsBudget.can_skip compares it."""

    key: tuple  # (since asked, the encoder's mirror versions, its full dtype and step)
    focus: object  # the focus dict encoded with (compared by identity)
    units: int  # submaps of the field then
    version: int
    left: float  # the budget left then
    nbytes: int  # the reply's bytes
    need: int  # nbytes + the reserve it had to leave (the reserve: 0 if nbytes alone > left)


def budgeted_reply(
    enc,
    budget: WeightsBudget,
    state: dict[str, np.ndarray],
    version: int,
    since: int,
    focus: dict[str, np.ndarray] | None,
    final: bool,
    to_bytes: Callable[[object], bytes],
    reserve_margin: float = 1.25,
    coarser: tuple[float, ...] = (2.0, 4.0),
):
    """The weights reply to a peer's query under `budget`, or None (held back, counted).

    enc: that peer's protocol.deltas.DeltaEncoder; to_bytes: message -> wire payload.
    While SLAM runs (final False) the reply is the encoder's delta (or first snapshot)
    and goes when budget.judge allows it, with reserve_margin x the bytes of a full
    snapshot of the current field kept for the final map. Once SLAM is over the
    encoder's reply goes when it fits what is left, else a full snapshot (the peer's
    whole last field) at the encoder's step, then at `coarser` multiples of it: the
    first that fits. Returns (message, payload); the encoder is committed to what goes."""
    with budget.lock:
        budget.grow(field_submaps(state))
        return _budgeted_reply(
            enc, budget, state, version, since, focus, final, to_bytes, reserve_margin, coarser
        )


def _budgeted_reply(
    enc, budget, state, version, since, focus, final, to_bytes, reserve_margin, coarser
):
    from protocol.messages import WeightsDelta

    key = (since, tuple(enc.versions), enc.full_dtype, enc.full_step)
    if not final and budget.budget_bytes and budget.can_skip(key, focus, version, since):
        budget.skip()  # it would not fit again: no encode (never for the final field)
        return None
    msg = enc.encode(state, version=version, since=since, focus=focus, commit=False)
    payload = to_bytes(msg)
    empty = isinstance(msg, WeightsDelta) and msg.version == msg.base_version
    if empty or (not budget.budget_bytes and budget.min_overlap_change <= 0):
        budget.remember(None)
        enc.commit(msg)
        budget.sent(len(payload))
        return msg, payload
    moved = None
    if isinstance(msg, WeightsDelta) and focus and not final:
        moved = overlap_change(state, enc.mirror(msg.base_version).tensors, focus)
    reserve = 0
    if not final and budget.budget_bytes and len(payload) <= budget.left():
        if budget.reserve_of[0] != version:  # one full encode a version, not one a query
            full = enc.encode(state, version=version, full=True, commit=False)
            budget.reserve_of = (version, len(to_bytes(full)))
        reserve = int(reserve_margin * budget.reserve_of[1])
    verdict = budget.judge(len(payload), final, reserve, moved)
    if not verdict.send and final:
        step = enc.full_step
        for f in (1.0, *coarser) if step > 0 else (1.0,):
            cand = enc.encode(state, version=version, full=True, full_step=f * step, commit=False)
            cand_payload = to_bytes(cand)
            if budget.judge(len(cand_payload), True).send:
                msg, payload, verdict = cand, cand_payload, budget.judge(len(cand_payload), True)
                break
    if not verdict.send:
        budget.hold(verdict, len(payload))
        held = None
        if not final and verdict.reason == "budget":
            held = _Held(
                key, focus, budget.units, version, budget.left(), len(payload),
                len(payload) + reserve,
            )  # fmt: skip
        budget.remember(held)
        return None
    budget.remember(None)
    enc.commit(msg)
    budget.sent(len(payload))
    return msg, payload
