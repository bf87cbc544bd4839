"""The per-frame loop of one agent: track -> keyframe? -> map, as named steps.

`Pipeline.step(frame)` is all the daemon and the CLI call per frame; no I/O
happens here except in `write_outputs`. Poses come from a PoseSource: the
GT poses (`GTPoseSource`) or the tracker (mcnd.tracking.tracker).
"""

from __future__ import annotations

import logging
import time
from array import array
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from mcnd.config import Config, MappingConfig
from mcnd.errors import InputError
from mcnd.field.bounds import (
    Box,
    backproject,
    box_for_points,
    box_from_frame,
    box_from_list,
    clip_to_free,
    nearest_box,
    uncovered,
)
from mcnd.field.hybrid import SubmapChain, make_field
from mcnd.fileio import make_dirs
from mcnd.geometry.se3 import rotation_angle_deg
from mcnd.mapping.coverage import Coverage, frame_points, pixel_weights
from mcnd.mapping.keyframes import KeyframeStore
from mcnd.mapping.losses import LossWeights
from mcnd.mapping.mapper import Mapper, MapResult
from mcnd.mesh.extract import Mesh, ViewSet, extract_mesh
from mcnd.render.renderer import Renderer, make_renderer
from mcnd.types import Frame, Intrinsics, PoseSource, TrackResult

log = logging.getLogger("mcnd.pipeline")

# --------------------------------------------------------------------------- pose sources


class KeyframeRule:
    """Selects frames: every `every` frames (0 = never by count), or sooner when the
    camera moved more than `translation_m` or turned more than `rotation_deg` since
    the last selected frame. The first frame is always selected."""

    def __init__(self, every: int, translation_m: float, rotation_deg: float):
        self.every, self.translation_m, self.rotation_deg = every, translation_m, rotation_deg
        self._last: tuple[int, np.ndarray] | None = None

    def due(self, n: int, pose: np.ndarray) -> bool:
        """Would frame number n (0-based count of frames seen) with this pose be selected?"""
        if self._last is None:
            return True
        last_n, last_pose = self._last
        rel = np.linalg.inv(last_pose) @ pose
        return bool(
            (self.every > 0 and n - last_n >= self.every)
            or np.linalg.norm(rel[:3, 3]) > self.translation_m
            or rotation_angle_deg(rel[:3, :3]) > self.rotation_deg
        )

    def accept(self, n: int, pose: np.ndarray) -> None:
        self._last = (n, np.asarray(pose, np.float64).copy())

    @classmethod
    def from_config(cls, m: MappingConfig) -> KeyframeRule:
        return cls(m.kf_every, m.kf_translation_m, m.kf_rotation_deg)


class GTPoseSource:
    """PoseSource from the sequence's GT poses; keyframes chosen by a KeyframeRule."""

    def __init__(self, rule: KeyframeRule):
        self.rule = rule
        self._poses: list[np.ndarray] = []
        self._kf: dict[int, np.ndarray] = {}

    def track(self, frame: Frame) -> TrackResult:
        if frame.pose is None:
            raise InputError(f"frame {frame.index}", "no GT pose (run without --gt-poses)")
        pose = np.asarray(frame.pose, np.float64)
        n = len(self._poses)
        self._poses.append(pose)
        kf_id = None
        if self.rule.due(n, pose):
            kf_id = len(self._kf)
            self._kf[kf_id] = pose
            self.rule.accept(n, pose)
        return TrackResult(pose=pose, keyframe_id=kf_id)

    def trajectory(self) -> np.ndarray:
        return np.stack(self._poses) if self._poses else np.zeros((0, 4, 4))

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        return {k: v.copy() for k, v in self._kf.items()}

    def snapshot(self) -> dict:
        return {"poses": list(self._poses), "kf": dict(self._kf), "rule": self.rule._last}

    def restore(self, s: dict) -> None:
        self._poses, self._kf, self.rule._last = list(s["poses"]), dict(s["kf"]), s["rule"]


def make_pose_source(cfg: Config, intrinsics: Intrinsics, gt_poses: bool) -> PoseSource:
    """GT poses (gt_poses=True) or the tracker of mcnd.tracking."""
    if gt_poses:
        return GTPoseSource(KeyframeRule.from_config(cfg.mapping))
    from mcnd.tracking.tracker import make_tracker

    return make_tracker(cfg.tracking, intrinsics)


# --------------------------------------------------------------------------- results


@dataclass
class StepTimings:
    track_s: float = 0.0
    keyframe_s: float = 0.0
    map_s: float = 0.0
    total_s: float = 0.0


@dataclass
class StepResult:
    index: int
    pose: np.ndarray
    keyframe_id: int | None
    map_iters: int
    loss: float | None
    timings: StepTimings
    submap: int = 0
    refined_keyframes: dict[int, np.ndarray] | None = None  # mapping-side BA, when enabled
    track_state: str = "ok"  # ok / weak / lost (TrackResult.state); only ok frames map


class StepLog:
    """The steps of a run as running aggregates (what report.json, status and the mapping
    rule read: the count, the mean time a frame, the tracking states' counts and not-ok
    stretches, the last step), not a StepResult a frame held for the whole run."""

    def __init__(self) -> None:
        self.n = 0
        self.total_s = 0.0
        self.counts = {"ok": 0, "weak": 0, "lost": 0}
        self.not_ok: list[list] = []  # [first, last, state] stretches of not-ok steps
        self.last: StepResult | None = None

    @classmethod
    def from_steps(cls, steps: list[StepResult]) -> StepLog:
        """From the list a resume state of an older version holds."""
        log = cls()
        for r in steps:
            log.append(r)
        return log

    def __len__(self) -> int:
        return self.n

    def append(self, res: StepResult) -> None:
        n, st = self.n, res.track_state
        if st in self.counts:
            self.counts[st] += 1
        if st != "ok":
            last = self.not_ok[-1] if self.not_ok else None
            if last is not None and last[2] == st and last[1] == n - 1:
                last[1] = n
            else:
                self.not_ok.append([n, n, st])
        self.total_s += res.timings.total_s
        self.n = n + 1
        self.last = res

    def mean_total_s(self) -> float | None:
        return self.total_s / self.n if self.n else None

    def tracking(self) -> dict:
        """Counts of ok / weak / lost frames and the [first, last] step numbers of each
        stretch that was not ok (report.json's tracking)."""
        return {**self.counts, "not_ok": [list(x) for x in self.not_ok]}

    def copy(self) -> StepLog:
        out = StepLog()
        out.n, out.total_s, out.last = self.n, self.total_s, self.last
        out.counts, out.not_ok = dict(self.counts), [list(x) for x in self.not_ok]
        return out


@dataclass
class EvalView:
    """A keyframe kept at full resolution for renders and PSNR on training views."""

    kf_id: int
    frame: Frame


def setup_torch(threads: int, seed: int = 0, where: str = "mapping.threads") -> None:
    """torch's CPU threads (0 = torch's default) and its global RNG seed. The map draws
    none of it: a field's initialisation has a generator seeded with its submap index
    (make_field) and the ray picks and jitter the mapper's own (Mapper's seed), so
    whatever else draws the global RNG (a peer's field built when its weights arrive, a
    library) leaves the map as it is: one input, one result on one machine."""
    if threads < 0:
        raise InputError(where, f"must be >= 0, got {threads}")
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)


def trim_heap() -> bool:
    """Give the free pages of the C heap back to the OS (glibc's malloc_trim(0), over every
    thread's arena); False where there is no glibc. The mapper's and tracker's temporaries
    (rays, renders, flow, BA systems) are freed every frame, but glibc keeps what it freed
    inside its heaps: at 160x120 a Pipeline loop held 88-111 MB of free heap beside
    ~370 MB in use, RSS that looks like growth and is nobody's. Costs a few ms. MKL's
    pooled work buffers go first (`malloc.free_mkl_buffers`): they grow with the largest
    dense solve so far, i.e. with the keyframes."""
    import ctypes

    from mcnd.agent.malloc import free_mkl_buffers

    free_mkl_buffers()
    try:
        trim = ctypes.CDLL(None).malloc_trim  # the process's own symbols: its libc
    except (OSError, AttributeError):
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True


def rss_mb(pid: int | None = None) -> float:
    """Resident set size (MB) of a process (default: this one), from /proc/PID/status;
    OSError once it is gone (ProcessLookupError: exited, its status holds no VmRSS)."""
    with open(f"/proc/{pid or 'self'}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise ProcessLookupError(f"/proc/{pid or 'self'}/status has no VmRSS: exited")


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda"):
        raise InputError("mapping.device", f"expected auto, cpu or cuda, got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("mapping.device", "cuda asked for but no CUDA device is available")
    return torch.device(name)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two float images in [0, 1]."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else float(-10 * np.log10(mse))


# --------------------------------------------------------------------------- pipeline

NOVELTY_STRIDE = 4  # pixel stride of the new-content measure on the current frame


@dataclass(frozen=True)
class SubmapLimits:
    """How submaps follow the observations, and the cap on them (see FieldConfig)."""

    overlap_m: float = 0.6
    max_extent_m: float = 10.0
    uncovered_frac: float = 0.02
    max_submaps: int = 16
    max_map_mb: float = 0.0

    @classmethod
    def from_config(cls, f) -> SubmapLimits:
        return cls(
            f.submap_overlap_m,
            f.submap_max_extent_m,
            f.uncovered_frac,
            f.max_submaps,
            f.max_map_mb,
        )


class Pipeline:
    """One agent's SLAM loop over a SubmapChain, a KeyframeStore and a Mapper."""

    def __init__(
        self,
        chain: SubmapChain,
        renderer: Renderer,
        store: KeyframeStore,
        mapper: Mapper,
        pose_source: PoseSource,
        intrinsics: Intrinsics,
        mapping: MappingConfig,
        fixed_box: Box | None,
        bound_margin_m: float,
        submap_half_extent_m: float,
        max_eval_views: int = 5,
        *,
        limits: SubmapLimits | None = None,
    ):
        self.chain, self.renderer, self.store, self.mapper = chain, renderer, store, mapper
        self.pose_source, self.intrinsics, self.mcfg = pose_source, intrinsics, mapping
        self.fixed_box, self.margin, self.half_extent = (
            fixed_box,
            bound_margin_m,
            submap_half_extent_m,
        )
        self.max_eval_views = max_eval_views
        self.limits = limits or SubmapLimits()
        self._cap_warned = False
        self.capped = False  # a submap was refused by the cap (some space left unmapped)
        self.map_rule = KeyframeRule.from_config(mapping)
        self.coverage = Coverage(mapping.coverage_voxel_m)
        self.active = -1
        self._mapped_submaps: set[int] = set()
        self._version = 0
        self._stamps = array("d")  # per frame: its timestamp (no float object a frame)
        self._kf_stamps: dict[int, float] = {}
        self.eval_views: list[EvalView] = []
        self.kf_log: list[dict] = []
        self.final_log: dict | None = None  # the end-of-run refinement (final_refine)
        self.steps = StepLog()  # running aggregates, a StepResult a frame is not held
        # (monotonic s, RSS MB) just after this loop's last heap trim (heap_trim_every)
        self.last_trim: tuple[float, float] | None = None
        # at that trim: {"data": {kind: bytes} (memprobe.data_bytes), "malloc_used": bytes,
        # "rss_anon": MB}
        self.last_trim_data: dict | None = None

    @classmethod
    def from_config(cls, cfg: Config, intrinsics: Intrinsics, pose_source: PoseSource) -> Pipeline:
        device = resolve_device(cfg.mapping.device)
        chain = SubmapChain(cfg.field, device)
        renderer = make_renderer(cfg.render, cfg.mapping.truncation_m).to(device)
        store = KeyframeStore(
            intrinsics,
            cfg.mapping.kf_pixel_stride,
            cfg.mapping.max_keyframes,
            device,
            sample_stride=cfg.mapping.kf_sample_stride,
        )
        m = cfg.mapping
        mapper = Mapper(
            chain,
            renderer,
            store,
            intrinsics.K,
            LossWeights.from_config(m),
            rays=m.rays,
            current_frame_frac=m.current_frame_frac,
            lr=m.lr,
            decoder_lr=m.decoder_lr,
            optimize_poses=m.optimize_poses,
            pose_lr=m.pose_lr,
            local=m.train_local,
            local_rays=m.train_local_rays,
        )
        fixed = box_from_list(cfg.field.bounds) if cfg.field.bounds else None
        return cls(
            chain,
            renderer,
            store,
            mapper,
            pose_source,
            intrinsics,
            m,
            fixed,
            cfg.field.bound_margin_m,
            cfg.field.submap_half_extent_m,
            max_eval_views=m.eval_views,
            limits=SubmapLimits.from_config(cfg.field),
        )

    # ---- the loop -------------------------------------------------------------------

    def step(self, frame: Frame) -> StepResult:
        """Track -> keyframe? -> map, for one frame."""
        t0 = time.perf_counter()
        tr = self._track(frame)
        t1 = time.perf_counter()
        self._apply_keyframe_updates(tr.updated_keyframes)
        trusted = tr.state == "ok"  # weak / lost frames never train the field or add submaps
        keyframe = tr.keyframe_id is not None
        submap = self._ensure_submap(frame, tr.pose, keyframe) if trusted else self.active
        if keyframe and trusted:
            self._add_keyframe(tr.keyframe_id, frame, tr.pose, submap)
        t2 = time.perf_counter()
        iters, loss, refined = self._map(frame, tr, submap) if trusted else (0, None, {})
        t3 = time.perf_counter()
        timings = StepTimings(t1 - t0, t2 - t1, t3 - t2, t3 - t0)
        self._stamps.append(frame.timestamp)
        res = StepResult(
            frame.index,
            tr.pose,
            tr.keyframe_id if trusted else None,
            iters,
            loss,
            timings,
            submap,
            refined or None,
            tr.state,
        )
        self.steps.append(res)
        every = self.mcfg.heap_trim_every
        if every > 0 and len(self.steps) % every == 0:
            trim_heap()
            self.last_trim = (time.monotonic(), rss_mb())
            self.last_trim_data = self.data_in_use()
        return res

    def data_in_use(self) -> dict | None:
        """What the loop holds by design ({kind: bytes}, mcnd.agent.memprobe.data_bytes) and
        glibc's heap in use (bytes), less the keyframe store's reserved rows not written
        yet (allocated, so counted by glibc, but not resident), and the anonymous RSS (MB:
        the RSS less code and library pages, which grow as code paths are first used);
        None if the estimate fails (it is a report)."""
        from mcnd.agent.memprobe import data_bytes, malloc_mb, proc_status

        try:
            data = data_bytes(self)  # this loop's own objects (not the daemon's threads')
            unwritten = self.store.reserved_bytes() - self.store.nbytes() + 128 * len(self.store)
            used = int(malloc_mb()[0] * 1e6) - unwritten
            return {"data": data, "malloc_used": used, "rss_anon": proc_status()["rss_anon_mb"]}
        except Exception:  # a report must not stop the loop
            log.debug("data_in_use failed", exc_info=True)
            return None

    def _track(self, frame: Frame) -> TrackResult:
        return self.pose_source.track(frame)

    def _apply_keyframe_updates(self, updated: dict[int, np.ndarray] | None) -> None:
        for kf_id, pose in (updated or {}).items():
            self.store.set_pose(kf_id, pose)

    def _ensure_submap(self, frame: Frame, pose: np.ndarray, keyframe: bool = True) -> int:
        """Keep every surface a keyframe shows inside some submap's box; returns the active
        submap (the one whose box the camera is deepest inside).

        The first box comes from the first frame. Later, a keyframe whose depth lies
        outside every box (more than `uncovered_frac` of it) grows the active box
        while that submap is untrained, else starts a submap around the uncovered
        observations, overlapping its neighbours by a seam; so does a camera that left
        every box.
        """
        if self.fixed_box is not None:  # a configured box is never chained
            if self.active < 0:
                self.active = self.chain.add(self.fixed_box)
            return self.active
        if self.active < 0:
            box = box_from_frame(frame.depth, self.intrinsics, pose, self.margin, self.half_extent)
            self.active = self.chain.add(box)
            return self.active
        cam = pose[:3, 3]
        cam_out = not any(b.contains(cam, self.margin) for b in self.chain.boxes)
        if keyframe or cam_out:
            pts = backproject(frame.depth, self.intrinsics, pose, stride=8)
            out = uncovered(self.chain.boxes, pts) if len(pts) else np.zeros(0, bool)
            if cam_out or (len(pts) and out.mean() > self.limits.uncovered_frac):
                self._cover(pts[out], cam, cam_out)
        depth = [b.depth_inside(torch.as_tensor(cam[None])).item() for b in self.chain.boxes]
        self.active = int(np.argmax(depth)) if max(depth) >= 0 else len(self.chain) - 1
        return self.active

    def _cover(self, pts: np.ndarray, cam: np.ndarray, with_camera: bool) -> None:
        """Grow the untrained active box, or start a submap, to hold `pts` (and the camera).

        The new box continues the box the points leave and is cut back out of every box
        but a seam (`clip_to_free`): on a corridor turned from the frame's axes, boxes
        drawn only beside the camera's box lay 2-4 deep, and every ray sample is
        evaluated in each box it lies in."""
        lim = self.limits
        if with_camera or not len(pts):  # a camera inside no box needs one too
            pts = np.concatenate([pts, cam[None]]) if len(pts) else cam[None]
        k = self.active
        min_extent = min(self.half_extent, lim.max_extent_m)
        box = box_for_points(
            pts,
            cam,
            self.margin,
            lim.overlap_m,
            lim.max_extent_m,
            min_extent=min_extent,
            continues=self.chain.boxes[nearest_box(self.chain.boxes, pts)],
        )
        box = clip_to_free(
            box, self.chain.boxes, pts, lim.overlap_m, min_extent, cam if with_camera else None
        )
        if k not in self._mapped_submaps:  # untrained: grow, up to the largest box allowed
            old = self.chain.boxes[k]
            lo, hi = np.minimum(old.lo, box.lo), np.maximum(old.hi, box.hi)
            if np.all(hi - lo <= max(lim.max_extent_m, float(old.extent.max()))):
                self.chain.replace_box(k, Box(lo, hi))
                self.mapper.reset_optimizers(k)
                return
        new_bytes = sum(
            p.numel() * p.element_size() for p in make_field(self.chain.cfg, box).parameters()
        )
        over_mb = lim.max_map_mb > 0 and (self.map_bytes() + new_bytes) / 1e6 > lim.max_map_mb
        if len(self.chain) >= lim.max_submaps or over_mb:
            if not self._cap_warned:
                log.warning(
                    "map at its cap (%d submaps, %.1f MB; field.max_submaps=%d, "
                    "field.max_map_mb=%g): observations outside the %d boxes stay unmapped",
                    len(self.chain),
                    self.map_bytes() / 1e6,
                    lim.max_submaps,
                    lim.max_map_mb,
                    len(self.chain),
                )
                self._cap_warned = True
            self.capped = True
            return
        self.chain.add(box)

    def _add_keyframe(self, kf_id: int, frame: Frame, pose: np.ndarray, submap: int) -> None:
        self.store.add(kf_id, frame, pose, submap)
        self._kf_stamps[kf_id] = frame.timestamp
        n_kf = len(self._kf_stamps)
        every = max(1, self.mcfg.kf_every)
        if len(self.eval_views) < self.max_eval_views and (n_kf - 1) % (every * 2) == 0:
            self.eval_views.append(EvalView(kf_id, frame))

    def _map(
        self, frame: Frame, tr: TrackResult, submap: int
    ) -> tuple[int, float | None, dict[int, np.ndarray]]:
        if tr.keyframe_id is None and tr.revisit is None:
            return 0, None, {}
        first = submap not in self._mapped_submaps
        # The tracker makes a keyframe at every kf_flow_px of mean flow (half or more of
        # the frames of hand-held motion at 320x240); all of them enter the keyframe
        # store, but the field is optimised only at those the mapping rule selects, or
        # that show enough new content, so mapping cost follows the scene coverage, not
        # the graph density. A frame whose keyframe decision an older keyframe answered
        # (tr.revisit) is mapped by the same rule, not stored: the field goes on learning
        # from a camera that tours a room it has covered.
        n = len(self.steps)
        pix, pts = frame_points(frame.depth, self.intrinsics, tr.pose, NOVELTY_STRIDE)
        new = self.coverage.is_new(pts)
        new_frac = float(new.mean()) if len(new) else 0.0
        if not first and not self.map_rule.due(n, tr.pose) and new_frac < self.mcfg.kf_new_content:
            return 0, None, {}
        self.map_rule.accept(n, tr.pose)
        iters = self.mcfg.first_iters if first else self.mcfg.iters
        max_iters = None if first else int(round(iters * self.mcfg.max_iters_factor))
        weights = None
        if self.mcfg.new_ray_gain > 0 and new.any():
            w = pixel_weights(frame.depth.shape, pix, new, NOVELTY_STRIDE, self.mcfg.new_ray_gain)
            weights = torch.from_numpy(w)
        res = self.mapper.map(frame, tr.pose, iters, max_iters, weights)
        self.coverage.add(pts)
        self._mapped_submaps.add(submap)
        self._version += 1
        self.kf_log.append(
            {
                "kf_id": tr.keyframe_id,
                "revisit": tr.revisit,
                "frame": frame.index,
                "submap": submap,
                "iters": res.iters,
                "first": first,
                "new_content": new_frac,
                "map_s": res.seconds,
                "map_cpu_s": res.cpu_seconds,
                "loss": res.loss,
                "loss_first": res.loss_first,
            }
        )
        return res.iters, res.loss, res.pose_updates

    # ---- state ----------------------------------------------------------------------

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        return self.store.poses()

    def field_state(self) -> dict[str, np.ndarray]:
        out = self.chain.state()
        out["renderer.log_beta"] = self.renderer.log_beta.detach().cpu().float().numpy().reshape(1)
        return out

    def load_field_state(self, state: dict[str, np.ndarray]) -> None:
        self.chain.load_state({k: v for k, v in state.items() if k.startswith("submap")})
        if "renderer.log_beta" in state:
            with torch.no_grad():
                self.renderer.log_beta.fill_(float(state["renderer.log_beta"][0]))
        self.mapper.reset_optimizers()
        self.active = len(self.chain) - 1
        self._version += 1

    def snapshot(self) -> dict:
        """Everything `step` reads and writes between frames, and the pose source's
        (tracker's) state, for a resume: serialise it (checkpoint.save_state_atomic)
        before the next step, it holds references. Boxes are kept in float64, so the
        restored fields normalise exactly as before; the mapper's generator (ray picks
        and jitter) is in it, and torch's global RNG for whatever else draws it, so a
        resumed run draws what the uninterrupted one would."""
        field = self.chain.state()
        for k, b in enumerate(self.chain.boxes):
            field[f"submap{k}.box"] = np.asarray(b.to_list(), np.float64)
        return {
            "field": field,
            "renderer": self.renderer.state_dict(),
            "store": self.store.state_dict(),
            "mapper": self.mapper.state_dict(),
            "coverage": self.coverage.state_dict(),
            "map_rule": self.map_rule._last,
            "pose_source": self.pose_source.snapshot(),
            "active": self.active,
            "mapped_submaps": set(self._mapped_submaps),
            "version": self._version,
            "stamps": list(self._stamps),
            "kf_stamps": dict(self._kf_stamps),
            "eval_views": list(self.eval_views),
            "kf_log": list(self.kf_log),
            "steps": self.steps.copy(),
            "capped": (self.capped, self._cap_warned),
            "torch_rng": torch.get_rng_state(),
        }

    def restore(self, s: dict) -> None:
        """Continue from snapshot() (a pipeline built from the same configuration)."""
        self.chain.load_state(s["field"])
        self.renderer.load_state_dict(s["renderer"])
        self.store.load_state_dict(s["store"])
        self.mapper.load_state_dict(s["mapper"])
        self.coverage.load_state_dict(s["coverage"])
        self.map_rule._last = s["map_rule"]
        self.pose_source.restore(s["pose_source"])
        self.active, self._mapped_submaps = int(s["active"]), set(s["mapped_submaps"])
        self._version = int(s["version"])
        self._stamps, self._kf_stamps = array("d", s["stamps"]), dict(s["kf_stamps"])
        self.eval_views, self.kf_log = list(s["eval_views"]), list(s["kf_log"])
        st = s["steps"]  # a list of StepResult in a resume state of an older version
        self.steps = st.copy() if isinstance(st, StepLog) else StepLog.from_steps(list(st))
        self.capped, self._cap_warned = s["capped"]
        torch.set_rng_state(s["torch_rng"])

    def skip_versions_to(self, version: int) -> None:
        """Number the next field versions above `version` (a resumed agent may have served
        versions past its checkpoint: a peer holding one must never see it reused)."""
        self._version = max(self._version, int(version)) + 1

    def field_version(self) -> int:
        return self._version

    def mark_field_changed(self) -> None:
        """The field was trained outside `step` (distillation): a new version for the peers."""
        self._version += 1

    def map_bytes(self) -> int:
        """Bytes of the neural map (all submaps' parameters and beta)."""
        return self.chain.size_bytes() + 4

    # ---- outputs --------------------------------------------------------------------

    def _views(self) -> ViewSet | None:
        if not len(self.store):
            return None
        dev = self.chain.device
        w2c = torch.tensor(
            np.linalg.inv(np.stack([self.store.pose(i) for i in range(len(self.store))])),
            dtype=torch.float32,
            device=dev,
        )
        depth = self.store.depth_images()
        K = torch.tensor(self.intrinsics.K, dtype=torch.float32, device=dev)
        return ViewSet(K, w2c, depth, self.store.stride, self.store.stride // 2)

    def extract_mesh(self, voxel: float | None = None) -> Mesh:
        """Culled marching-cubes mesh of the blended field over every submap, vertex-coloured.

        One grid spans the union of the boxes (clipped to the observed points), and
        the SDF there is the chain's blended query, so overlapping submaps give one
        surface: no seam, double wall or hole at a boundary.
        """
        voxel = voxel or self.mcfg.mesh_voxel_m
        views = self._views()
        if views is None or not len(self.chain):
            return Mesh.concat([])
        pts = self._observed_points()
        lo = np.min([b.lo for b in self.chain.boxes], axis=0)
        hi = np.max([b.hi for b in self.chain.boxes], axis=0)
        if len(pts):
            lo = np.maximum(lo, pts.min(0) - 2 * voxel)
            hi = np.minimum(hi, pts.max(0) + 2 * voxel)
        if np.any(hi <= lo):
            return Mesh.concat([])
        boxes = self.chain.boxes

        def sdf_fn(p):
            return self.chain.query(p, with_color=False).sdf

        def color_fn(p):
            return self.chain.query(p).rgb

        def keep(p):  # inside some box (the blended field is free space elsewhere)
            return torch.stack([b.depth_inside(p) >= 0 for b in boxes]).any(0)

        return extract_mesh(
            sdf_fn,
            color_fn,
            Box(lo, hi),
            voxel,
            views,
            self.mcfg.truncation_m,
            keep=keep if len(boxes) > 1 else None,
            device=self.chain.device,
        )

    def _observed_points(self) -> np.ndarray:
        from mcnd.field.bounds import backproject

        pts = []
        for i in range(len(self.store)):
            d = self.store.depth_image(i).cpu().numpy()
            s, o = self.store.stride, self.store.stride // 2
            intr = Intrinsics(
                d.shape[1],
                d.shape[0],
                self.intrinsics.fx / s,
                self.intrinsics.fy / s,
                (self.intrinsics.cx - o) / s,
                (self.intrinsics.cy - o) / s,
            )
            pts.append(backproject(d, intr, self.store.pose(i), stride=2))
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    def render_view(self, frame: Frame, pose: np.ndarray):
        """Render (rgb (H, W, 3) float, depth (H, W)) at pose, surface samples from frame depth."""
        dev = self.chain.device
        K = torch.tensor(self.intrinsics.K, dtype=torch.float32, device=dev)
        c2w = torch.tensor(pose, dtype=torch.float32, device=dev)
        depth = torch.from_numpy(np.asarray(frame.depth, np.float32)).to(dev)

        def query(x, with_color=True, color_mask=None):
            return self.chain.query(x, None, with_color, color_mask)

        out = self.renderer.render_image(query, K, c2w, depth)
        return out.rgb.cpu().numpy(), out.depth.cpu().numpy()

    def evaluate_views(self) -> list[dict]:
        """PSNR and depth L1 on the kept training keyframes."""
        res = []
        poses = self.store.poses()
        for v in self.eval_views:
            pose = poses.get(v.kf_id)
            if pose is None:
                continue
            rgb, depth = self.render_view(v.frame, pose)
            gt = v.frame.rgb.astype(np.float64) / 255.0
            valid = v.frame.depth > 0
            l1 = float(np.abs(depth - v.frame.depth)[valid].mean()) if valid.any() else None
            res.append(
                {
                    "kf_id": v.kf_id,
                    "frame": v.frame.index,
                    "psnr_db": psnr(rgb, gt),
                    "depth_l1_m": l1,
                    "rgb": rgb,
                    "depth": depth,
                }
            )
        return res

    def report(self, views: list[dict] | None = None) -> dict:
        map_s = [k["map_s"] for k in self.kf_log]
        later = [k["map_s"] for k in self.kf_log if not k["first"]]
        later_cpu = [k["map_cpu_s"] for k in self.kf_log if not k["first"]]
        last = self.mapper_last_terms()
        rep = {
            "frames": len(self.steps),
            "keyframes": sum(k["kf_id"] is not None for k in self.kf_log),
            "revisits_mapped": sum(k.get("revisit") is not None for k in self.kf_log),
            "submaps": len(self.chain),
            "boxes": [b.to_list() for b in self.chain.boxes],
            "submaps_capped": self.capped,
            "map_iterations_per_keyframe_excluding_first": (
                float(np.mean([k["iters"] for k in self.kf_log if not k["first"]]))
                if later
                else None
            ),
            "map_iterations": self.mapper.total_iters,
            "field_version": self._version,
            "map_size_mb": self.map_bytes() / 1e6,
            "keyframe_db_mb": self.store.nbytes() / 1e6,
            "keyframes_evicted": self.store.evicted,
            "time_per_frame_s": self.steps.mean_total_s(),
            "map_time_per_keyframe_s": float(np.mean(map_s)) if map_s else None,
            "map_time_per_keyframe_s_excluding_first": float(np.mean(later)) if later else None,
            "map_cpu_time_per_keyframe_s_excluding_first": (
                float(np.mean(later_cpu)) if later_cpu else None
            ),
            "beta_m": float(self.renderer.beta.detach()),
            "final_loss": last,
            "per_keyframe": self.kf_log,
            "final_refine": self.final_log,
            "device": str(self.chain.device),
            "tracking": self.steps.tracking(),
        }
        if views is not None:
            rep["psnr_db"] = float(np.mean([v["psnr_db"] for v in views])) if views else None
            rep["views"] = [
                {k: v[k] for k in ("kf_id", "frame", "psnr_db", "depth_l1_m")} for v in views
            ]
        return rep

    def final_refine(self) -> MapResult | None:
        """The sequence is over: mapping.final_iters iterations on every submap from all
        own keyframes (no current frame) at final_lr_scale times the steps, before the
        meshes and the last snapshot; a new field version. None when off or nothing is
        mapped."""
        n = self.mcfg.final_iters
        if n <= 0 or not self._mapped_submaps or not len(self.store):
            return None
        hard, c0 = None, time.process_time()
        if self.mcfg.final_hard_frac > 0:
            hard = self.mapper.floater_pixels(
                self.mcfg.final_hard_margin_m, self.mcfg.final_hard_step
            )
        mine_s = time.process_time() - c0
        rays = self.mcfg.final_rays if self.mcfg.final_rays > 0 else None
        res = self.mapper.refine(n, self.mcfg.final_lr_scale, hard, self.mcfg.final_hard_frac, rays)
        self._version += 1
        self.final_log = {
            "iters": res.iters,
            "lr_scale": self.mcfg.final_lr_scale,
            "rays": self.mapper.rays if rays is None else rays,
            "map_s": res.seconds,
            "map_cpu_s": res.cpu_seconds,
            "loss": res.loss,
            "hard_rays": None if hard is None else len(hard),
            "hard_cpu_s": mine_s,
        }
        return res

    def end_mapping(self) -> None:
        """SLAM is over: drop the mapper's Adam moments (two float32 copies of each
        submap's parameters, ~9 MB a submap at the soak's size), which only a next mapped
        frame reads. A resume state saved before keeps them (the daemon saves its last one
        first); the field, renderer and keyframes stay for meshing, evaluation and fusion."""
        self.mapper.reset_optimizers()

    def mapper_last_terms(self) -> dict | None:
        t = self.mapper.last_terms
        return asdict(t) if t is not None else None

    def write_outputs(self, run_dir: Path) -> None:
        """mesh.ply, checkpoint/, traj.txt, kf_traj.txt, report.json, renders/ into run_dir."""
        from mcnd.agent import checkpoint as ck
        from mcnd.eval.trajectory import write_tum

        run_dir = Path(run_dir)
        make_dirs(run_dir)
        self.write_checkpoint(run_dir / "checkpoint")
        traj = self.pose_source.trajectory()
        write_tum(run_dir / "traj.txt", traj, self._stamps[: len(traj)])
        kfp = self.keyframe_poses()
        ids = sorted(kfp)
        write_tum(
            run_dir / "kf_traj.txt",
            np.stack([kfp[i] for i in ids]) if ids else np.zeros((0, 4, 4)),
            [self._kf_stamps.get(i, float(i)) for i in ids],
        )
        t0 = time.perf_counter()
        mesh = self.extract_mesh()
        mesh_s = time.perf_counter() - t0
        mesh.write_ply(run_dir / "mesh.ply")
        views = self.evaluate_views()
        write_renders(run_dir / "renders", views, self.eval_views)
        rep = self.report(views)
        rep["mesh_s"] = mesh_s
        rep["mesh_vertices"] = int(len(mesh.vertices))
        ck.save_json_atomic(run_dir / "report.json", rep)

    def write_checkpoint(self, ckpt_dir: Path) -> None:
        from mcnd.agent import checkpoint as ck

        ck.save_checkpoint(
            ckpt_dir,
            self.field_state(),
            self.store.to_arrays(),
            {
                "field_version": self._version,
                "keyframes": len(self.store),
                "frames": len(self.steps),
                "intrinsics": [
                    self.intrinsics.width,
                    self.intrinsics.height,
                    self.intrinsics.fx,
                    self.intrinsics.fy,
                    self.intrinsics.cx,
                    self.intrinsics.cy,
                ],
            },
        )


def write_renders(out_dir: Path, views: list[dict], eval_views: list[EvalView]) -> None:
    """renders/kf<id>.png: input RGB | rendered RGB | input depth | rendered depth."""
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    frames = {v.kf_id: v.frame for v in eval_views}
    for v in views:
        f = frames[v["kf_id"]]
        dmax = max(float(f.depth.max()), 1e-3)

        def dimg(d, dmax=dmax):
            g = (np.clip(d / dmax, 0, 1) * 255).astype(np.uint8)
            return cv2.applyColorMap(g, cv2.COLORMAP_VIRIDIS)[..., ::-1]

        rgb = (np.clip(v["rgb"], 0, 1) * 255).astype(np.uint8)
        img = np.concatenate([f.rgb, rgb, dimg(f.depth), dimg(v["depth"])], 1)
        cv2.imwrite(str(out_dir / f"kf{v['kf_id']:04d}.png"), img[..., ::-1])
