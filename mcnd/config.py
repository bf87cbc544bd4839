"""Typed configuration: dataclass sections, presets, TOML load/dump, --set overrides.

Each section is a plain dataclass owned by one subsystem; factories read a
section and pass plain arguments to components (no component holds the root
config). A preset is a name each section knows how to specialise itself for
(`Section.for_preset(name)`); TOML files and `--set section.key=value`
overrides are applied on top, and every key is checked against the schema.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from mcnd.errors import InputError

PRESETS = ("cpu", "paper", "gpu")


@dataclass
class FieldConfig:
    """Hybrid scene representation (mcnd/field/)."""

    use_triplane: bool = True  # coarse tri-planes (geometry and colour)
    use_hashgrid: bool = True  # multi-resolution hash grids (geometry and colour)
    use_oneblob: bool = True  # one-blob encoding of the coordinates
    triplane_cell_m: float = 0.24  # tri-plane cell size (m)
    triplane_channels: int = 32  # features per tri-plane cell
    hash_levels: int = 16  # geometry hash-grid levels
    hash_log2_size: int = 16  # log2 of the entries per geometry level
    hash_features: int = 2  # features per hash entry
    hash_base_res: int = 16  # coarsest grid resolution (cells along the box)
    hash_finest_m: float = 0.02  # finest grid cell (m)
    hash_color_levels: int = 16  # colour hash-grid levels (0 = none)
    hash_color_log2_size: int = 16  # log2 of the entries per colour level
    oneblob_bins: int = 16  # one-blob bins per axis
    hidden: int = 32  # hidden width of the geometry and colour MLPs
    feature_dim: int = 15  # geometry feature z passed to the colour decoder
    bound_margin_m: float = 0.2  # margin around observed depth when a box is made (m)
    bounds: list[float] = field(default_factory=list)  # xmin,ymin,zmin,xmax,ymax,zmax; [] = auto
    submap_half_extent_m: float = 4.0  # largest half-extent of one submap's box (m)
    submap_overlap_m: float = 0.6  # neighbouring boxes overlap this much; blending ramps over half
    submap_max_extent_m: float = (
        10.0  # a new box (around uncovered observations) at most this an axis
    )
    uncovered_frac: float = 0.02  # a keyframe with more of its depth outside every box starts one
    max_submaps: int = 16  # cap on submaps (map memory); past it, new space is not mapped (warned)
    max_map_mb: float = 0.0  # cap on all submaps' parameters in MB; 0 = no cap but max_submaps

    @classmethod
    def for_preset(cls, name: str) -> FieldConfig:
        if name == "cpu":
            return cls(
                hash_levels=8,
                hash_log2_size=15,
                hash_finest_m=0.03,
                hash_color_levels=8,
                hash_color_log2_size=15,
                triplane_channels=16,
            )
        if name == "paper":
            # 2^17 geometry + 2^16 colour entries: about 25 MB, the paper's 24.73 MB map
            return cls(hash_levels=16, hash_log2_size=17, hash_color_log2_size=16)
        return cls(hash_levels=16, hash_log2_size=19, hash_color_log2_size=17)


@dataclass
class RenderConfig:
    """Ray sampling and SDF volume rendering (mcnd/render/)."""

    n_stratified: int = 32  # uniform samples per ray
    n_surface: int = 11  # samples per ray around the sensor depth
    surface_delta_m: float = 0.05  # half-width of the surface-sample band (m)
    near_m: float = 0.1  # ray start (m)
    far_m: float = 8.0  # ray end for rays without depth (m); the sensor's range
    beta_init: float = 0.02  # metres
    beta_min: float = 0.001  # lower bound of the learnable SDF-to-density scale (m)

    @classmethod
    def for_preset(cls, name: str) -> RenderConfig:
        if name == "cpu":
            # 8 stratified samples: -4.6 % one-core CPU on the 7x6x3 m room, but the corridor
            # lost 2-5 % of Acc / Comp and bench/fusion.py's global Comp 1.112 -> 1.169 cm
            return cls(n_stratified=12, n_surface=8)
        return cls()


@dataclass
class MappingConfig:
    """Mapper: keyframe database, losses, optimiser (mcnd/mapping/)."""

    iters: int = 10  # optimiser iterations per mapped keyframe
    first_iters: int = 200  # iterations on a submap's first keyframe
    rays: int = 4000  # rays per iteration
    current_frame_frac: float = 0.25  # share of the rays from the current frame
    lr: float = 0.01  # Adam step of the encodings (tri-planes, hash grids)
    decoder_lr: float = 0.005  # Adam step of the MLP decoders
    optimize_poses: bool = False  # refine keyframe poses in the mapper too
    pose_lr: float = 0.001  # Adam step of the keyframe pose corrections
    kf_pixel_stride: int = 4  # pixel stride of the keyframe store's grid
    kf_sample_stride: int = 0  # denser grid kept for training rays only (divides the above; 0 off)
    max_keyframes: int = 2000  # keyframes kept (random eviction past it)
    kf_every: int = 5  # map at least every N keyframes (0 = by motion only)
    kf_translation_m: float = 0.15  # map when the camera moved this far since (m)
    kf_rotation_deg: float = 10.0  # map when the camera turned this much since (deg)
    kf_new_content: float = 0.1  # also map a keyframe when this fraction of its depth is new
    coverage_voxel_m: float = 0.1  # voxels of the new-content measure
    max_iters_factor: float = 3.0  # iterations grow to iters x this where the first loss is high
    new_ray_gain: float = 3.0  # current-frame pixels showing new content are 1 + this more likely
    train_local: bool = True  # several submaps: train those the frame sees, from their keyframes
    train_local_rays: bool = True  # kf rays meeting a trained submap, through those alone
    device: str = "auto"  # auto (cuda when available), cpu, cuda
    threads: int = 0  # torch CPU threads; 0 = torch's default (1 is fastest on shared cores)
    heap_trim_every: int = 25  # frames between glibc malloc_trim calls (free heap to the OS; 0 off)
    malloc_arena_max: int = 2  # daemon: most glibc malloc arenas (M_ARENA_MAX; 0: glibc's 8/core)
    malloc_mmap_threshold_kb: int = 0  # daemon: mmap blocks this big (M_MMAP_THRESHOLD; 0 glibc's)
    malloc_trim_threshold_kb: int = 0  # daemon: free heap top kept (M_TRIM_THRESHOLD; 0 glibc's)
    numpy_hugepages: bool = True  # daemon: false stops numpy madvising arrays >= 4 MB to THP
    w_rgb: float = 5.0  # weight of the colour loss
    w_depth: float = 0.1  # weight of the depth loss
    w_sdf_middle: float = 200.0  # weight of the SDF loss in the middle of the band
    w_sdf_tail: float = 30.0  # weight of the SDF loss at the band's tails
    w_free: float = 5.0  # weight of the free-space loss
    truncation_m: float = 0.1  # SDF truncation band (m)
    mesh_voxel_m: float = 0.02  # marching-cubes voxel of mesh.ply (m)
    eval_views: int = 5  # keyframes rendered at the end (renders/, the report's PSNR); 0 = none
    final_iters: int = 0  # end of the sequence: iterations over all own keyframes (0 = none)
    final_lr_scale: float = 1.0  # step sizes of those final iterations, times lr and decoder_lr
    final_hard_frac: float = 0.0  # share of those iterations' rays from floater pixels (0 off)
    final_hard_margin_m: float = 0.05  # floater pixel: field's first surface this far before depth
    final_hard_step: int = 1  # the floater search casts every n-th row and column of the grid
    final_rays: int = 0  # rays an iteration of those final iterations (<= 0: mapping.rays)

    @classmethod
    def for_preset(cls, name: str) -> MappingConfig:
        if name == "cpu":
            # one end-of-run render (renders/, PSNR): each costs ~35 mapping iterations at 320x240
            # final_iters: bench/fusion.py global Comp 1.152 -> 1.112 cm (50) / 1.117 (100),
            # merge 1.119 -> 1.095 / 1.088; 50 costs ~3-5 CPU s an agent, and made the demo's
            # own meshes better than 100
            # final_hard_frac 0.2 (rays at own keyframe pixels whose first surface is in front of
            # the depth): bench/fusion.py (same registration) daemon global Comp 1.117 -> 1.096 cm,
            # merge 1.111 -> 1.096, union 1.203 -> 1.135, own Acc 0.959 / 0.970 -> 0.949 / 0.954;
            # ~6-7.5 CPU s more an agent (the first-surface search at every keyframe);
            # final_hard_step 2 (every 2nd grid row and column cast): daemon 1.098 -> 1.104,
            # union 1.136 -> 1.137 (no hard rays: 1.116 / 1.200), search 6.5 -> 2.0 CPU s
            # an agent; 17.2 s on the 7x6x3 m room's mcnd run (400 frames) at step 1
            # final_rays 4096 (was rays, 1024): less gradient noise in the 50 final steps;
            # bench/fusion.py 150 frames: daemon global Comp 1.099 -> 1.086 cm (1.21x -> 1.195x
            # TSDF), Acc 0.913 -> 0.896, own Acc 0.950 / 0.970 -> 0.937 / 0.937; 300 frames:
            # 1.269 -> 1.258 (1.208x -> 1.198x), Acc 1.139 -> 1.130 (one run folder offline:
            # 1.274 -> 1.256; 2048 rays 1.262, 8192 1.254); the final refinement 2.6 -> 11-12
            # CPU s an agent
            return cls(
                iters=10,
                first_iters=100,
                rays=1024,
                threads=1,
                eval_views=1,
                final_iters=50,
                final_lr_scale=0.5,
                final_hard_frac=0.2,
                final_hard_step=2,
                final_rays=4096,
            )
        if name == "paper":
            return cls()
        return cls(iters=15, first_iters=300, rays=4000, kf_every=4)


@dataclass
class TrackingConfig:
    """Dense flow + DBA tracker, keyframe graph, loop closure (mcnd/tracking/)."""

    kf_flow_px: float = 8.0  # a new keyframe at this mean flow (px of a 320-wide frame; scaled)
    downsample: int = 8  # DBA grid stride (1/8 resolution)
    window: int = 5  # keyframes in the sliding BA window
    depth_prior_alpha: float = 0.05  # weight of (fx * (z - z_sensor))^2, z inverse depth
    iters: int = 2  # window BA Gauss-Newton iterations per new keyframe
    motion_iters: int = 8  # motion-only Gauss-Newton steps a frame, at most (stops on convergence)
    motion_tol: float = 3e-4  # converged: a step below this twist norm (m and rad; 0.3 mm)
    flow_scale: float = 0.5  # DIS flow resolution relative to the input
    flow_preset: str = "medium"  # DIS preset: ultrafast, fast, medium
    fb_sigma_px: float = 1.0  # forward-backward error scale of the flow confidence
    huber_px: float = 1.0  # Huber threshold of the flow residuals (px)
    lk_win: int = 11  # Lucas-Kanade refinement window of the grid flow (0 = off)
    lk_max_px: float = 1.0  # reject grid points LK moves farther than this from DIS
    neighbours: int = 2  # flow edges from a new keyframe to window keyframes
    loop_closure: bool = True  # intra-agent loop closure
    loop_radius: int = 10  # keyframes closer than this in id are not loop candidates
    loop_max_flow_px: float = 40.0  # mean rigid flow below which a historical KF is covisible
    loop_min_inliers: float = 0.5  # fraction of flow-consistent points to accept a loop edge
    max_loop_edges: int = 200  # directed loop edges kept (two per keyframe pair)
    loop_spacing: int = 5  # no new loop edge within this many keyframes of one at both ends
    global_ba_iters: int = 2  # global BA iterations after the pose graph on loop closure
    global_ba_max_keyframes: int = 1000  # over more keyframes the pose graph alone (BA is dense)
    loop_appearance: int = 2  # loop candidates by keyframe descriptor when none covisible (0 off)
    loop_drift: float = 0.03  # their reach: within this x the path travelled since them (m/m)
    loop_max_angle_deg: float = 60.0  # and their optical axis within this angle of the new one's
    loop_min_similarity: float = 0.0  # and their descriptor cosine similarity at least this
    revisit_candidates: int = 2  # keyframes tried before adding one: reuse one seeing the view
    revisit_flow: float = 2.0  # ... out of the window, flow to the view below this x kf_flow_px
    revisit_max_shift_m: float = 0.005  # and its pose this near the reference's (else: loops)
    revisit_max_shift_deg: float = 0.2  # and this near in rotation (else a keyframe: loop closure)
    photo_weight: float = 0.25  # photometric pose term, per grey level^2 vs flow px^2; 0 = off
    photo_stride: int = 8  # pixel stride of the photometric points
    photo_depth_px: int = 1  # their depth: median of a (2r+1)^2 window on its side of an edge
    geo_weight: float = 1e5  # window BA's depth term, per m^2 vs flow px^2; 0 = off
    geo_sigma_m: float = 0.006  # geo_weight is for this depth sigma: x (it / the BA's)^2; 0 off
    init: str = "identity"  # first camera: identity (its own origin) or gt (its GT pose)
    # failure detection and recovery (mcnd/tracking/recovery.py)
    max_speed_m_s: float = 4.0  # physical bound on camera speed between frames (m/s)
    max_rot_deg_s: float = 360.0  # physical bound on camera rotation rate (deg/s)
    fps: float = 30.0  # frame rate assumed when timestamps do not advance
    ok_inliers: float = 0.35  # flow-consistent share of keyframe points for an ok frame
    ok_agreement: float = 0.9  # warped keyframe depth agreeing with the frame's, to accept
    min_texture: float = 0.25  # textured share of the image below which flow is not trusted
    spill: bool = True  # old keyframes' PNGs and flow depth on disk (unlinked temp file), not RAM
    spill_dir: str = ""  # folder of that file ("": the system's temporary folder, $TMPDIR)
    min_depth_valid: float = 0.2  # below this share of pixels with depth, depth is missing
    fallback: bool = True  # point-to-plane ICP against the keyframe when the flow path is weak
    icp_min_fitness: float = 0.6  # share of keyframe points the fallback ICP must match
    icp_min_conditioning: float = 0.01  # below: the geometry (a plane) leaves ICP free
    reinit_after: int = 15  # lost frames without relocalisation before a restart (0 = never)
    relocalise: bool = True  # ORB + RANSAC against earlier keyframes when lost
    reloc_candidates: int = 12  # keyframes tried per relocalisation
    reloc_min_inliers: int = 25  # RANSAC inliers (3-D/3-D, 5 cm) to accept one

    @classmethod
    def for_preset(cls, name: str) -> TrackingConfig:
        return cls()


@dataclass
class NetConfig:
    """Zenoh session and metered links (mcnd/net/)."""

    swarm: str = "default"  # swarm name: the key prefix mcnd/<swarm>/
    mode: str = "peer"  # zenoh session mode: peer, client or router
    # zenoh endpoints to listen on, e.g. tcp/0.0.0.0:7447
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)  # zenoh endpoints of peers or a router
    multicast_scouting: bool = False  # find peers by multicast (off: explicit endpoints)
    shared_memory: bool = False  # zenoh shared memory (off: it bypasses the metered TCP)
    lease_s: float = 10.0  # seconds before a silent peer counts as gone
    budget_Bps: float = 250_000.0  # bytes a second allowed on each link
    burst_bytes: float = 64_000.0  # token-bucket burst of each link
    peer_budgets: list[str] = field(
        default_factory=list
    )  # "AGENT=RATE[@BURST]", e.g. "2=100kB/s@32kB"
    chunk_bytes: int = 16_000  # largest message chunk on the wire
    inbox_peer_mb: float = 64.0  # complete messages of one peer waiting for the net thread (MB)
    inbox_total_mb: float = 256.0  # ... of all peers together (MB); beyond: dropped, counted
    zenoh_config: str = ""  # a zenoh JSON5 config file to start from
    # zenoh user/password: this agent's `user:password` file (mode 600; mcnd certs --passwords)
    usrpwd_file: str = ""
    usrpwd_dictionary: str = ""  # `user:password` lines of the peers it accepts (mode 600)
    report_period_s: float = 2.0  # links.json / status.json rewrite period (s)
    stats_period_s: float = 2.0  # stats message period (s), read by mcnd status

    @classmethod
    def for_preset(cls, name: str) -> NetConfig:
        return cls()


@dataclass
class AgentConfig:
    """Daemon behaviour (mcnd/agent/)."""

    agent_id: int = 1  # this agent's id (mcnd start --agent)
    linger_s: float = 5.0  # after the sequence, keep serving peers this long (s)
    linger_wait_s: float = 120.0  # then up to this long more for a registered peer's final state
    weights_period_s: float = 3.0  # pull a verified peer's weights this often (s)
    pose_period_s: float = 1.0  # send moved keyframe poses at most this often (s)
    query_timeout_s: float = 60.0  # give up on a weights query after this (s)
    wait_peers: int = 0  # start SLAM once this many peers are live (or wait_peers_s passed)
    wait_peers_s: float = 30.0  # but start after this long anyway (s)
    delta_mode: str = "int8"  # weight deltas: int8 or fp16 (protocol/deltas.py)
    stop_grace_s: float = 30.0  # after SIGINT/SIGTERM, wait this long for the pipeline step
    resume_every_s: float = 10.0  # save resume/state.pt this often in SLAM (s; 0 = never; --resume)
    resume_max_share: float = (
        0.05  # saves take at most this share of SLAM: after a t s save the next waits >= t / share
    )
    fps: float = 0.0  # replay at this frame rate, like a live camera (0 = as fast as SLAM runs)
    # inter-agent loop closure (mcnd/collab/loops.py)
    loop_period_s: float = 0.2  # how often candidates, retries and time-outs are looked at
    loop_retry_s: float = 2.0  # resend an unanswered loop request / unacknowledged result
    loop_max_checks: int = 12  # geometric checks of a pair, both directions (bounds loop traffic)
    loop_refine_rays: int = 0  # rays to refine an edge by consistency loss (fusion); 0: off
    loop_refine_at: str = "end"  # refine at the final round (end) or at first weights (weights)
    stage_two: bool = True  # bend global_traj.txt to the inter-agent edges (collab/stagetwo.py)
    stage_two_odom_m: float = 0.0005  # stage two: odometry sigma between keyframes, tightest (m)
    stage_two_odom_max_m: float = 0.004  # stage two: loosest, while the anchors are missed (m)
    stage_two_anchor_m: float = 0.01  # stage two: an inter-agent edge's sigma (m)

    @classmethod
    def for_preset(cls, name: str) -> AgentConfig:
        return cls()


@dataclass
class FusionConfig:
    """Online distillation with registered peers and the global map (mcnd/collab/fusion.py)."""

    enabled: bool = True  # distil towards registered peers' fields between keyframes
    iters: int = 10  # optimiser steps a round
    points: int = 1024  # overlap-region points a step (SDF and colour agreement)
    rays: int = 0  # own overlap rays a step rendered through both fields (0: off, hurt own acc)
    own_rays: int = 256  # own keyframe rays a step for the own data loss (no forgetting)
    own_weight: float = 0.01  # weight of that own data loss (the mapping loss) in a round
    lr: float = 0.005  # Adam step size of a round
    warmup_steps: int = 10  # a new Adam's first steps ramp linearly up to lr over this many
    voxel_m: float = 0.1  # overlap-region voxel
    min_change: float = 0.02  # relative change of a peer's parameters that calls for a new round
    min_interval_s: float = 5.0  # at most one round per peer in this time
    global_mesh: bool = True  # write global_mesh.ply (own + registered peers' fields) at the end
    global_mesh_voxel_m: float = 0.02  # marching-cubes voxel of global_mesh.ply
    global_mesh_keep_m: float = 0.05  # global mesh: drop vertices this far off all observed surface
    global_mesh_peer_views: int = 80  # global mesh: a peer's keyframes rendered for what it saw
    global_mesh_peer_step: int = 1  # global mesh: those views cast every n-th grid pixel; 1 all
    global_mesh_carve_m: float = 0.05  # global mesh: peer surface own depth saw past (m); 0 off
    send_min_change: float = 0.02  # a weight row goes to a peer once it moved more than this
    send_min_change_outside: float = 0.5  # the same off the overlap (new surfaces), until SLAM ends
    send_full_step: float = 0.015625  # 1st snapshot: tables fp16 on this step (0: exact)
    send_full_fp32: bool = False  # every new version a full fp32 snapshot, no deltas (a baseline)
    agree_cm: float = 0.8  # overlap disagreement (cm) at which fields agree: weight pulls back off
    pull_max_period_s: float = 60.0  # longest wait between weight pulls once fields agree (s)
    pull_small_bytes: int = 4096  # a weights reply this small: the peer rests, pulls back off
    weights_budget_kb: float = 850.0  # weights kB to one peer, whole run, per submap (0: none)
    send_min_overlap_change: float = 0.05  # a delta goes mid-run once the overlap rows moved this
    weights_skip_slack: float = 0.25  # skip re-encoding a held reply that needed 1+this x the rest

    @classmethod
    def for_preset(cls, name: str) -> FusionConfig:
        if name == "cpu":
            return cls()
        return cls(  # larger fields: no budget measured for them yet
            iters=20, points=4096, own_rays=1024, weights_budget_kb=0.0
        )


@dataclass
class Config:
    """The root config: one section per subsystem. Only factories read it."""

    preset: str = "cpu"  # cpu, paper or gpu: each section's defaults (for_preset)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    mapping: MappingConfig = dataclasses.field(default_factory=MappingConfig)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    net: NetConfig = dataclasses.field(default_factory=NetConfig)
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    fusion: FusionConfig = dataclasses.field(default_factory=FusionConfig)


def make_config(preset: str = "cpu") -> Config:
    """The defaults of one preset (cpu, paper, gpu)."""
    if preset not in PRESETS:
        raise InputError("--preset", f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    kwargs: dict[str, Any] = {"preset": preset}
    for f in fields(Config):
        if f.name == "preset":
            continue
        kwargs[f.name] = get_type_hints(Config)[f.name].for_preset(preset)
    return Config(**kwargs)


def _coerce(value: Any, typ: Any, where: str) -> Any:
    origin = get_origin(typ)
    if origin is list:
        (inner,) = get_args(typ) or (Any,)
        if isinstance(value, str):
            value = [v for v in value.split(",") if v] if value else []
        if not isinstance(value, list):
            raise InputError(where, f"expected a list, got {value!r}")
        return [_coerce(v, inner, where) for v in value]
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        raise InputError(where, f"expected true or false, got {value!r}")
    if typ is int:
        if isinstance(value, bool):
            raise InputError(where, f"expected an integer, got {value!r}")
        try:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        except (TypeError, ValueError):
            raise InputError(where, f"expected an integer, got {value!r}") from None
    if typ is float:
        if isinstance(value, bool):
            raise InputError(where, f"expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise InputError(where, f"expected a number, got {value!r}") from None
    if typ is str:
        return str(value)
    return value


def _set(cfg: Config, dotted: str, value: Any, where: str) -> None:
    parts = dotted.split(".")
    obj: Any = cfg
    for p in parts[:-1]:
        if not is_dataclass(obj) or p not in {f.name for f in fields(obj)}:
            raise InputError(where, f"unknown config section {p!r} in {dotted!r}")
        obj = getattr(obj, p)
    key = parts[-1]
    if not is_dataclass(obj) or key not in {f.name for f in fields(obj)}:
        raise InputError(where, f"unknown config key {dotted!r}")
    hints = get_type_hints(type(obj))
    if is_dataclass(hints[key]):
        raise InputError(where, f"{dotted!r} is a section, not a key")
    setattr(obj, key, _coerce(value, hints[key], f"{where} {dotted}"))


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _flatten(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out


def load_config(
    # cpu, paper or gpu: each section's defaults (for_preset)
    preset: str | None = None,
    path: str | Path | None = None,
    overrides: list[str] | None = None,
) -> Config:
    """Preset defaults, then a TOML file, then `key=value` overrides.

    A TOML file may name its own `preset`; `preset` given here wins.
    """
    data: dict = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise InputError(p, "config file not found") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise InputError(p, f"invalid TOML: {e}") from None
    chosen = preset or data.get("preset") or "cpu"
    cfg = make_config(chosen)
    for key, value in _flatten({k: v for k, v in data.items() if k != "preset"}):
        _set(cfg, key, value, str(path))
    for item in overrides or []:
        if "=" not in item:
            raise InputError("--set", f"expected section.key=value, got {item!r}")
        key, value = item.split("=", 1)
        _set(cfg, key.strip(), value.strip(), "--set")
    return cfg


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_config(cfg: Config) -> str:
    """TOML text of a resolved config (loads back to an equal Config)."""
    lines = [f"preset = {_toml_value(cfg.preset)}"]
    for f in fields(cfg):
        section = getattr(cfg, f.name)
        if not is_dataclass(section):
            continue
        lines.append(f"\n[{f.name}]")
        for sf in fields(section):
            lines.append(f"{sf.name} = {_toml_value(getattr(section, sf.name))}")
    return "\n".join(lines) + "\n"


def save_config(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(dumps_config(cfg))
