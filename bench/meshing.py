"""Where mesh extraction's time goes: an agent's mesh.ply again from its run folder, stage
by stage (coarse SDF on block corners, fine SDF in active blocks, view culling, marching
cubes, vertex colours), in wall and CPU seconds.

    .venv/bin/python bench/meshing.py RUN/agent1 [--voxel 0.02] [--out /tmp/mesh.ply]

It rebuilds the agent's own mesh as the pipeline does at the end of a run (the chain's
blended SDF over the boxes clipped to the keyframes' observed points, culled to the
keyframes' views), from checkpoint/ and config.toml. Score the written mesh like
scripts/demo.sh does (`mcnd eval mesh OUT.ply SCENE/mesh.ply --cams ... --align ...`).
"points" counts the rows passed to each stage (SDF queries, balls, voxels culled).

The 7 x 6 x 3 m room of issue 12 (400 frames of a loop at 320x240, ~17 min of SLAM
on a loaded 2-core machine), then a version against another on it (a checkout of
the older commit on PYTHONPATH; `git archive COMMIT | tar -x -C DIR`):

    M="env PYTHONPATH=$PWD .venv/bin/python -m cli.main"
    $M synth /tmp/m12/scene --agents 1 --frames 400 --size 320x240 --noise kinect \
        --path loop --room 7x6x3
    $M run --data /tmp/m12/scene/agent1 --out /tmp/m12/run --threads 1 --quiet
    (cd DIR && PYTHONPATH=DIR $OLDPWD/.venv/bin/python $OLDPWD/bench/meshing.py \
        /tmp/m12/run --out /tmp/m12/before.ply)
    PYTHONPATH=$PWD .venv/bin/python bench/meshing.py /tmp/m12/run --out /tmp/m12/after.ply
    $M eval mesh /tmp/m12/after.ply /tmp/m12/scene/mesh.ply --cams /tmp/m12/scene/cam.json \
        --traj /tmp/m12/scene/agent1/traj.txt \
        --align /tmp/m12/run/traj.txt:/tmp/m12/scene/agent1/traj.txt
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch


class Stopwatch:
    """Wall and CPU seconds per named stage, summed over calls."""

    def __init__(self):
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.points: dict[str, int] = defaultdict(int)  # rows of the first argument

    def wrap(self, name, fn):
        def timed(*a, **k):
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return fn(*a, **k)
            finally:
                self.wall[name] += time.perf_counter() - t0
                self.cpu[name] += time.process_time() - c0
                self.calls[name] += 1
                self.points[name] += int(getattr(a[0], "shape", (0,))[0]) if a else 0

        return timed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("agent_dir", type=Path)
    ap.add_argument("--voxel", type=float, default=None, help="default: mapping.mesh_voxel_m")
    ap.add_argument("--out", type=Path, default=Path("/tmp/mcnd_bench_mesh.ply"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cull-blocks", type=int, default=None, help="extract_mesh's (0: off)")
    ap.add_argument("--sub-near", type=float, default=None, help="extract_mesh's sub_near")
    ap.add_argument("--max-voxels", type=int, default=None, help="extract_mesh's max_voxels")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)

    import mcnd.mesh.extract as ex
    from mcnd.agent.checkpoint import load_checkpoint
    from mcnd.collab.merge import grid_K
    from mcnd.collab.region import backproject_depths
    from mcnd.config import load_config
    from mcnd.field.bounds import Box
    from mcnd.field.hybrid import SubmapChain

    cfg = load_config(path=a.agent_dir / "config.toml")
    voxel = a.voxel or cfg.mapping.mesh_voxel_m
    state, kf, versions = load_checkpoint(a.agent_dir / "checkpoint")
    w, h, fx, fy, cx, cy = versions["intrinsics"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    chain = SubmapChain(cfg.field, "cpu")
    chain.load_state(state)
    chain.eval()
    uv = np.asarray(kf["uv"], np.float64)
    us, vs = np.unique(uv[:, 0]), np.unique(uv[:, 1])
    stride, offset = int(round(us[1] - us[0])), int(round(us[0]))
    depth = np.asarray(kf["depth"], np.float32).reshape(len(kf["ids"]), len(vs), len(us))
    c2w = np.asarray(kf["poses"], np.float64)
    views = ex.ViewSet(
        torch.tensor(K, dtype=torch.float32),
        torch.tensor(np.linalg.inv(c2w), dtype=torch.float32),
        torch.from_numpy(depth),
        stride,
        offset,
    )
    pts = backproject_depths(depth, c2w, grid_K(K, stride), stride=2)[0]
    lo = np.min([b.lo for b in chain.boxes], axis=0)
    hi = np.max([b.hi for b in chain.boxes], axis=0)
    lo, hi = np.maximum(lo, pts.min(0) - 2 * voxel), np.minimum(hi, pts.max(0) + 2 * voxel)
    boxes = chain.boxes

    opts = {}
    if a.cull_blocks is not None:  # (a version without them takes neither)
        opts["cull_blocks"] = a.cull_blocks
    if a.sub_near is not None:
        opts["sub_near"] = a.sub_near
    if a.max_voxels is not None:
        opts["max_voxels"] = a.max_voxels
    sw = Stopwatch()
    sdf_fn = sw.wrap("sdf", lambda p: chain.query(p, with_color=False).sdf)
    color_fn = sw.wrap("colour", lambda p: chain.query(p).rgb)
    keep = sw.wrap("keep", lambda p: torch.stack([b.depth_inside(p) >= 0 for b in boxes]).any(0))
    # the stages extract_mesh calls through module globals (those this version has)
    stages = {"ball_views": "group views", "balls_observed": "block culling"}
    stages["observed_mask"] = "view culling"
    real = {k: getattr(ex, k) for k in stages if hasattr(ex, k)}
    for k, fn in real.items():
        setattr(ex, k, sw.wrap(stages[k], fn))
    real_mc = None
    import skimage.measure

    real_mc = skimage.measure.marching_cubes
    skimage.measure.marching_cubes = sw.wrap("marching cubes", real_mc)
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.no_grad():
            mesh = ex.extract_mesh(
                sdf_fn,
                color_fn,
                Box(lo, hi),
                voxel,
                views,
                cfg.mapping.truncation_m,
                keep=keep if len(boxes) > 1 else None,
                **opts,
            )
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        skimage.measure.marching_cubes = real_mc
        for k, fn in real.items():
            setattr(ex, k, fn)
    mesh.write_ply(a.out)
    dims = np.ceil((hi - lo) / voxel).astype(int) + 1
    print(
        f"{a.agent_dir}: voxel {voxel} m, grid {dims.tolist()} ({np.prod(dims) / 1e6:.1f} M voxels),"
        f" {len(kf['ids'])} keyframe views, {len(mesh.vertices)} vertices -> {a.out}"
    )
    print(f"  {'stage':<16}{'calls':>6}{'points':>11}{'wall s':>9}{'CPU s':>9}")
    for name in sw.wall:
        print(
            f"  {name:<16}{sw.calls[name]:>6}{sw.points[name]:>11}"
            f"{sw.wall[name]:>9.2f}{sw.cpu[name]:>9.2f}"
        )
    rest_w, rest_c = wall - sum(sw.wall.values()), cpu - sum(sw.cpu.values())
    print(f"  {'rest (numpy)':<16}{'':>17}{rest_w:>9.2f}{rest_c:>9.2f}")
    print(f"  {'total':<16}{'':>17}{wall:>9.2f}{cpu:>9.2f}")


if __name__ == "__main__":
    main()
