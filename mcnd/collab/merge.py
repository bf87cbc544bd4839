"""The global mesh of a run, from the agents' run folders (`mcnd merge RUN`).

Each agent folder holds its field (checkpoint/field.npz), its keyframes
(checkpoint/keyframes.npz: poses in its own frame, depth at the store's
pixel grid), its camera (checkpoint/versions.json "intrinsics"), its
config (config.toml, for the field's shape) and, once registered,
frames.json (T own -> global, component). The agents of the component of
`anchor` (default: the lowest agent id) are moved into the global frame and
blended by `mcnd.collab.globalmap` (each field where its agent observed);
the mesh is culled to what any of their keyframes saw. A daemon writes the
same `global_mesh.ply` with `global_mesh(load_agent_maps(...))`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcnd.collab.globalmap import AgentView, blended_mesh
from mcnd.errors import InputError
from mcnd.mesh.extract import Mesh


@dataclass
class AgentMap:
    """One agent's map in the global frame: field query, keyframe cameras and depth."""

    agent: int
    query: object  # global-frame query
    c2w: np.ndarray  # (M, 4, 4) keyframe poses, global frame
    depth: np.ndarray  # (M, h, w) keyframe depth at the store grid
    K: np.ndarray  # (3, 3) full-resolution camera
    width: int
    height: int
    stride: int
    offset: int
    far_m: float
    component: tuple[int, ...]


def _agent_id(d: Path) -> int:
    tail = d.name[5:]
    if not (d.name.startswith("agent") and tail.isdigit()):
        raise InputError(d, "not an agent folder (agent<k>)")
    return int(tail)


def load_agent_map(agent_dir: str | Path, device: str = "cpu") -> AgentMap:
    """Read one agent folder; InputError naming the file on missing or bad parts."""
    from mcnd.agent.checkpoint import load_checkpoint
    from mcnd.collab.distill import FrameQuery
    from mcnd.config import load_config
    from mcnd.field.hybrid import SubmapChain

    d = Path(agent_dir)
    agent = _agent_id(d)
    ck = d / "checkpoint"
    if not (ck / "versions.json").is_file():
        raise InputError(ck, "no checkpoint (versions.json) in this agent folder")
    try:
        state, kf, versions = load_checkpoint(ck)
    except (OSError, ValueError, json.JSONDecodeError) as e:
        raise InputError(ck, f"cannot read checkpoint: {e}") from None
    intr = versions.get("intrinsics")
    if not (isinstance(intr, list) and len(intr) == 6):
        raise InputError(ck / "versions.json", "no camera intrinsics [w, h, fx, fy, cx, cy]")
    w, h, fx, fy, cx, cy = intr
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    cfg = load_config(path=d / "config.toml")
    chain = SubmapChain(cfg.field, device)
    try:
        chain.load_state(state)
    except (KeyError, RuntimeError) as e:
        raise InputError(ck / "field.npz", f"does not fit config.toml's field: {e}") from None
    chain.eval()
    T, component = np.eye(4), (agent,)
    frames = d / "frames.json"
    if frames.is_file():
        try:
            doc = json.loads(frames.read_text())
            T = np.asarray(doc.get("T_to_global", np.eye(4)), np.float64).reshape(4, 4)
            component = tuple(int(a) for a in doc.get("component", [agent]))
        except (OSError, ValueError, TypeError, json.JSONDecodeError) as e:
            raise InputError(frames, f"cannot read: {e}") from None
    uv = np.asarray(kf["uv"], np.float64)
    us, vs = np.unique(uv[:, 0]), np.unique(uv[:, 1])
    stride = int(round(us[1] - us[0])) if len(us) > 1 else 1
    offset = int(round(us[0]))
    depth = np.asarray(kf["depth"], np.float32).reshape(len(kf["ids"]), len(vs), len(us))
    c2w = T @ np.asarray(kf["poses"], np.float64)

    def q(x, with_color=True, color_mask=None):
        return chain.query(x, None, with_color, color_mask)

    far = float(depth.max()) + 0.5 if depth.size else cfg.render.far_m
    return AgentMap(
        agent,
        FrameQuery(q, np.linalg.inv(T)),
        c2w,
        depth,
        K,
        int(w),
        int(h),
        stride,
        offset,
        far,
        component,
    )


def load_agent_maps(run: str | Path, anchor: int | None = None) -> list[AgentMap]:
    """The agents of `anchor`'s component (default: the lowest agent id) in RUN/agent<k>/."""
    run = Path(run)
    dirs = sorted(
        (p for p in run.glob("agent*") if p.is_dir() and p.name[5:].isdigit()),
        key=lambda p: int(p.name[5:]),
    )
    if (run / "checkpoint").is_dir():
        dirs = [run]
    if not dirs:
        raise InputError(run, "no agent folders (agent<k>/ with checkpoint/)")
    maps = {m.agent: m for m in (load_agent_map(d) for d in dirs)}
    anchor = min(maps) if anchor is None else anchor
    if anchor not in maps:
        raise InputError("--anchor", f"agent {anchor} is not in {run}")
    members = [a for a in maps[anchor].component if a in maps] or [anchor]
    return [maps[a] for a in sorted(members)]


def global_mesh(
    maps: list[AgentMap],
    voxel_m: float,
    truncation_m: float,
    sigma_m: float = 3.0,
    keep_near_m: float = 0.05,
) -> Mesh:
    """Marching cubes of the blended field over what the agents observed, culled to their views."""
    from mcnd.collab.globalmap import observed_support
    from mcnd.collab.region import DepthViews

    if not maps:
        return Mesh.concat([])
    parts = [
        AgentView(
            m.agent, m.query, m.c2w, m.K, m.width, m.height, 0.05, m.far_m,
            DepthViews(m.depth, m.stride, m.offset, truncation_m),
        )
        for m in maps
    ]  # fmt: skip
    pts, views = observed_support(parts)
    return blended_mesh(parts, pts, views, voxel_m, truncation_m, sigma_m, keep_near_m=keep_near_m)


def grid_K(K: np.ndarray, stride: int) -> np.ndarray:
    """The camera of the keyframe store's pixel grid (pixels at offset + stride * i)."""
    o = stride // 2
    return np.array(
        [
            [K[0, 0] / stride, 0, (K[0, 2] - o) / stride],
            [0, K[1, 1] / stride, (K[1, 2] - o) / stride],
            [0, 0, 1],
        ]
    )
