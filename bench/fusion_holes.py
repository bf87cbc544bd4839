"""Where the global mesh's Completion is lost: per-GT-point distances of a finished
bench/fusion.py run folder (its --work), broken down beside the Open3D TSDF row.

    .venv/bin/python bench/fusion_holes.py --work /tmp/mcnd_bench_fusion [--points 200000]

The GT points are drawn once (seed 0) on the part of the GT mesh both agents' GT cameras
saw, and each mesh's points (seed 1) on its own seen part, both as mcnd.eval.recon's
evaluate_mesh draws them (the same culling and alignment as bench/fusion.py), so the
means are within sampling noise of the bench's Comp, not equal to it. Rows:
- by which agent's GT cameras saw the point (only 1, only 2, both);
- by the distance from the point to the nearest keyframe depth point of either agent
  (the run's checkpoints: the pixels the agents' fields were trained on);
- by the GT surface normal's main axis;
- the 0.25 m cells holding most of the global mesh's holes (GT points > 5 cm off it).
Each row gives the share of GT points, each mesh's mean distance there (cm) and its
share of points farther than 5 cm. Ground truth is read here only, never by a daemon.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    import open3d as o3d
    from scipy.spatial import cKDTree

    from mcnd.collab.merge import grid_K, load_agent_maps
    from mcnd.collab.region import backproject_depths
    from mcnd.data import open_sequence
    from mcnd.eval.recon import Geometry, load_geometry, sample_visible, visible_mask
    from mcnd.eval.trajectory import global_ate, read_trajectory

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mcnd_bench_fusion"))
    ap.add_argument("--points", type=int, default=200_000)
    a = ap.parse_args()
    swarm = a.work / "swarm"
    scene = next(a.work.glob("scene_*"))
    seqs = {k: open_sequence(scene / f"agent{k}") for k in (1, 2)}
    intr = seqs[1].intrinsics
    poses = {k: list(seqs[k].gt_poses()) for k in (1, 2)}
    cams = poses[1] + poses[2]
    gt = load_geometry(scene / "mesh.ply")

    def seen_by(g):
        cache: dict = {}
        return lambda p: visible_mask(p, g, intr, cams, stride=5, depth_cache=cache)

    gt_pts, _ = sample_visible(gt, a.points, np.random.default_rng(0), seen_by(gt))
    seen = {k: visible_mask(gt_pts, gt, intr, poses[k], stride=5) for k in (1, 2)}
    gt_traj = {k: read_trajectory(scene / f"agent{k}" / "traj.txt") for k in (1, 2)}
    g, _ = global_ate(
        [read_trajectory(swarm / f"agent{k}" / "global_traj.txt") for k in (1, 2)],
        [gt_traj[k] for k in (1, 2)],
    )
    S = g.transform
    meshes = {
        "global": (swarm / "agent1" / "global_mesh.ply", S),
        "merge": (swarm / "global_mesh.ply", S),
        "union": (a.work / "union.ply", S),
        "tsdf": (a.work / "tsdf.ply", None),
    }
    D = {}
    for name, (p, T) in meshes.items():
        if not p.exists():
            continue
        r = load_geometry(p)
        if T is not None:
            r = Geometry(r.vertices @ T[:3, :3].T + T[:3, 3], r.triangles, r.path)
        pts, _ = sample_visible(r, a.points, np.random.default_rng(1), seen_by(r))
        D[name] = cKDTree(pts).query(gt_pts)[0]
    sup = []
    for m in load_agent_maps(swarm):
        p, _ = backproject_depths(m.depth, m.c2w, grid_K(m.K, m.stride))
        sup.append(p @ S[:3, :3].T + S[:3, 3])
    dsup = cKDTree(np.concatenate(sup)).query(gt_pts)[0]
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(
        o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(gt.path)))
    )
    nrm = rs.compute_closest_points(o3d.core.Tensor(gt_pts.astype(np.float32)))
    nrm = nrm["primitive_normals"].numpy()
    ax = np.abs(nrm).argmax(1)
    sign = np.sign(nrm[np.arange(len(nrm)), ax])

    def row(label: str, m: np.ndarray) -> str:
        s = f"{label:<22}{m.mean() * 100:6.1f}%"
        for d in D.values():
            s += f" {d[m].mean() * 100 if m.any() else 0:6.2f} {np.mean(d[m] > 0.05) * 100 if m.any() else 0:5.1f}"
        return s

    print(f"{'GT points':<22}{'share':>7}" + "".join(f" {n:>12}" for n in D))
    print(f"{'(cm, % > 5 cm)':<22}{'':>7}" + " mean   >5cm" * len(D))
    print(row("all", np.ones(len(gt_pts), bool)))
    for label, m in [
        ("seen by agent 1 only", seen[1] & ~seen[2]),
        ("seen by agent 2 only", ~seen[1] & seen[2]),
        ("seen by both", seen[1] & seen[2]),
    ]:
        print(row(label, m))
    for lo, hi in [(0, 0.01), (0.01, 0.02), (0.02, 0.05), (0.05, 9)]:
        print(row(f"keyframe px {lo * 100:.0f}-{hi * 100:.0f} cm", (dsup >= lo) & (dsup < hi)))
    for i, axis in enumerate("xyz"):
        for s in (-1, 1):
            print(row(f"normal {'+' if s > 0 else '-'}{axis}", (ax == i) & (sign == s)))
    ref = "global" if "global" in D else next(iter(D))
    hole = D[ref] > 0.05
    if hole.any():
        key = np.floor(gt_pts[hole] / 0.25).astype(np.int64)
        u, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        print(f"\n{ref} holes (> 5 cm): {hole.mean() * 100:.2f} % of GT points; cells of 0.25 m:")
        idx = np.flatnonzero(hole)
        for c in np.argsort(-cnt)[:8]:
            sel = idx[inv.ravel() == c]
            print(
                f"  centre {np.round((u[c] + 0.5) * 0.25, 2)}: {cnt[c]} points, keyframe px"
                f" {dsup[sel].mean() * 100:.1f} cm off, seen by 1/2 {seen[1][sel].mean():.2f}/"
                f"{seen[2][sel].mean():.2f}, "
                + ", ".join(f"{n} {d[sel].mean() * 100:.1f}" for n, d in D.items())
            )
    (a.work / "fusion_holes.json").write_text(
        json.dumps({n: float(d.mean() * 100) for n, d in D.items()}, indent=1)
    )


if __name__ == "__main__":
    main()
