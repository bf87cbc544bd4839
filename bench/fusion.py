"""Fusion benchmark: two real daemons from their own frames, registered and distilled, and
the global map they end with, beside Open3D TSDF fusion of both agents' frames with GT poses.

    .venv/bin/python bench/fusion.py [--frames 150] [--size 320x240] [--noise kinect]
                                     [--budget 250kB/s] [--work /tmp/mcnd_bench_fusion]
                                     [--points 200000] [--score-only]

One `mcnd launch --agents 2` (tracker + mapper per agent, descriptors, loop checks,
registration, weight deltas on the verified pair, distillation rounds), then rows,
each scored by `mcnd eval mesh`'s scorer (mcnd.eval.recon.evaluate_mesh: 200k points a
mesh, drawn on the part of each mesh that BOTH agents' GT cameras saw; the maps live in
the SLAM global frame, brought onto the GT by ONE SE(3) alignment of both agents' global
trajectories, as the global ATE):
- `agent k own`: agent k's mesh.ply (its own field, its own frame, its own alignment);
- `union, no distillation`: both mesh.ply moved into the global frame by frames.json
  (two surfaces where they overlap);
- `global_mesh.ply (daemon)`: agent 1's blended map of both fields after distillation;
- `mcnd merge (offline)`: the same blend from the run folder (both agents' depth culls);
- `TSDF, GT poses`: Open3D ScalableTSDFVolume (2 cm) of both agents' frames.
Columns: Accuracy, Completion (cm), Completion ratio (< 5 cm, %), and for the swarm
the overlap disagreement before/after distillation (fusion.json), MB by channel on
both links, the weight messages each agent received, wall time.

The weight exchange is the daemon's (fusion.send_*, agree_cm, pull_*: thresholded int8
deltas, overlap rows first, a coarse first snapshot, pulls that back off once the fields
agree). The issue's "full fp32 weights every period" row is the same bench with
`--set fusion.send_full_fp32=true` (every new version a full float32 snapshot, pulled
every agent.weights_period_s); the pre-discipline exchange (int8 deltas of every row
that moved at all, fp32 first snapshot, fixed period) is
`--set fusion.send_min_change=0 --set fusion.send_min_change_outside=0
--set fusion.send_full_step=0 --set fusion.pull_max_period_s=3`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MCND = str(ROOT / ".venv" / "bin" / "mcnd")


def _score(mesh: Path, gt_mesh: Path, cams, points: int, transform=None) -> dict:
    from mcnd.eval.recon import evaluate_mesh

    if not mesh.exists() or mesh.stat().st_size < 300:
        return {"acc": None, "comp": None, "cr": None}
    try:
        r = evaluate_mesh(mesh, gt_mesh, points=points, cameras=cams, transform=transform)
    except Exception as e:  # an empty mesh scores nothing
        return {"acc": None, "comp": None, "cr": None, "error": str(e)}
    return {"acc": r.accuracy_cm, "comp": r.completion_cm, "cr": r.completion_ratio_pct}


def _tsdf(scene: Path, out: Path, voxel: float = 0.02) -> Path:
    """Open3D TSDF fusion of both agents' frames with their GT poses, written to out."""
    import open3d as o3d

    from mcnd.data import open_sequence
    from mcnd.mesh.tsdf import tsdf_fusion

    seqs = [open_sequence(scene / f"agent{k}") for k in (1, 2)]
    frames = ((f.rgb, f.depth, f.pose) for q in seqs for f in (q.frame(n) for n in range(len(q))))
    mesh, _ = tsdf_fusion(frames, seqs[0].intrinsics, voxel)
    out.parent.mkdir(parents=True, exist_ok=True)
    o3d.io.write_triangle_mesh(str(out), mesh)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--noise", default="kinect")
    ap.add_argument("--budget", default="250kB/s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=Path("/tmp/mcnd_bench_fusion"))
    ap.add_argument("--set", dest="sets", action="append", default=[], help="daemon config")
    ap.add_argument("--points", type=int, default=200_000, help="points a mesh (mcnd eval mesh's)")
    ap.add_argument("--no-merge", action="store_true", help="skip the mcnd merge row (minutes)")
    ap.add_argument(
        "--score-only", action="store_true", help="score the run already in --work, launch nothing"
    )
    a = ap.parse_args()

    a.work.mkdir(parents=True, exist_ok=True)
    scene = a.work / f"scene_{a.frames}_{a.size}_{a.noise}_{a.seed}"
    if not (scene / "mesh.ply").exists():
        subprocess.run(
            [
                MCND,
                "synth",
                str(scene),
                "--agents",
                "2",
                "--frames",
                str(a.frames),
                "--size",
                a.size,
                "--noise",
                a.noise,
                "--seed",
                str(a.seed),
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
    swarm = a.work / "swarm"
    wall = merge_s = float("nan")
    if not a.score_only:
        wall, merge_s = _launch(scene, swarm, a)
    _report(a, scene, swarm, wall, merge_s)


def _launch(scene: Path, swarm: Path, a) -> tuple[float, float]:
    """Both daemons on the scene, then `mcnd merge`: (launch s, merge s)."""
    subprocess.run(["rm", "-rf", str(swarm)], check=True)
    cmd = [
        MCND,
        "launch",
        "--agents",
        "2",
        "--data",
        str(scene),
        "--budget",
        a.budget,
        "--out",
        str(swarm),
        "--linger",
        "15",
    ] + sum((["--set", s] for s in a.sets), [])
    t0 = time.perf_counter()
    subprocess.run(cmd, check=False, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    (swarm / "global_mesh.ply").unlink(missing_ok=True)
    if not a.no_merge:
        subprocess.run(
            [MCND, "merge", str(swarm), "--voxel", "0.02"], check=False, stdout=subprocess.DEVNULL
        )
    return wall, time.perf_counter() - t1


def _report(a, scene: Path, swarm: Path, wall: float, merge_s: float) -> None:
    from mcnd.data import open_sequence
    from mcnd.eval.linkreport import build_report
    from mcnd.eval.trajectory import global_ate, read_trajectory

    seqs = {k: open_sequence(scene / f"agent{k}") for k in (1, 2)}
    gt_mesh = scene / "mesh.ply"
    cams = (seqs[1].intrinsics, [*seqs[1].gt_poses(), *seqs[2].gt_poses()])
    gt_traj = {k: read_trajectory(scene / f"agent{k}" / "traj.txt") for k in (1, 2)}
    frames = {k: json.loads((swarm / f"agent{k}" / "frames.json").read_text()) for k in (1, 2)}
    registered = frames[1]["component"] == [1, 2]
    rows = []
    for k in (1, 2):
        own = global_ate([read_trajectory(swarm / f"agent{k}" / "traj.txt")], [gt_traj[k]])[0]
        rows.append(
            (
                f"agent {k} own",
                _score(swarm / f"agent{k}" / "mesh.ply", gt_mesh, cams, a.points, own.transform),
            )
        )
    if registered:
        g_total, _ = global_ate(
            [read_trajectory(swarm / f"agent{k}" / "global_traj.txt") for k in (1, 2)],
            [gt_traj[k] for k in (1, 2)],
        )
        S = g_total.transform
        import open3d as o3d

        union = o3d.geometry.TriangleMesh()
        for k in (1, 2):
            m = o3d.io.read_triangle_mesh(str(swarm / f"agent{k}" / "mesh.ply"))
            m.transform(np.asarray(frames[k]["T_to_global"]))
            union += m
        o3d.io.write_triangle_mesh(str(a.work / "union.ply"), union)
        rows.append(
            ("union, no distillation", _score(a.work / "union.ply", gt_mesh, cams, a.points, S))
        )
        rows.append(
            (
                "global_mesh.ply (daemon)",
                _score(swarm / "agent1" / "global_mesh.ply", gt_mesh, cams, a.points, S),
            )
        )
        rows.append(
            ("mcnd merge (offline)", _score(swarm / "global_mesh.ply", gt_mesh, cams, a.points, S))
        )
    rows.append(
        (
            "TSDF, GT poses (Open3D)",
            _score(_tsdf(scene, a.work / "tsdf.ply"), gt_mesh, cams, a.points),
        )
    )

    rep = build_report(swarm)
    by_ch: dict[str, int] = {}
    for l in rep.links:
        for c in l.channels:
            by_ch[c.channel] = by_ch.get(c.channel, 0) + c.sent_bytes
    fusion = {
        k: json.loads((swarm / f"agent{k}" / "fusion.json").read_text())
        for k in (1, 2)
        if (swarm / f"agent{k}" / "fusion.json").exists()
    }

    print(
        f"\nscene {scene.name}: 2 agents x {a.frames} frames; launch {wall:.0f} s, merge {merge_s:.0f} s;"
        f" registered: {registered}"
        + (f" (T_to_global of agent 2 from {len(frames[1]['edges'])} edges)" if registered else "")
    )
    print(f"{'row':<28}{'Acc cm':>9}{'Comp cm':>9}{'CR %':>8}")
    f = lambda v, d=2: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    for name, r in rows:
        print(f"{name:<28}{f(r['acc']):>9}{f(r['comp']):>9}{f(r['cr'], 1):>8}")
    tsdf = rows[-1][1]
    if tsdf["acc"] and registered:
        g = dict(rows)["global_mesh.ply (daemon)"]
        if g["acc"]:
            print(
                f"global / TSDF: Acc {g['acc'] / tsdf['acc']:.2f}x, Comp {g['comp'] / tsdf['comp']:.2f}x"
            )
    for k, fu in fusion.items():
        rs = [r for r in fu["rounds"] if r["iters"]]
        if rs:
            print(
                f"agent {k}: {len(rs)} distillation rounds, overlap disagreement "
                f"{rs[0]['disagreement_before_cm']:.2f} -> {rs[-1]['disagreement_after_cm']:.2f} cm, "
                f"{sum(r['seconds'] for r in rs):.1f} s in all"
            )
        else:
            print(f"agent {k}: no distillation round")
    for k in (1, 2):
        pr = swarm / f"agent{k}" / "peers" / f"agent{3 - k}.json"
        if pr.exists():
            r = json.loads(pr.read_text())
            m = r.get("msgs", {})
            print(
                f"agent {k} got from {3 - k}: {m.get('weights_full', 0)} full, "
                f"{m.get('weights_delta', 0)} delta replies ({r['weights_updates']} new versions),"
                f" {r['weights_bytes'] / 1e6:.3f} MB, first at {r['first_weights_s']} s"
            )
    total = sum(by_ch.values())
    print(
        "MB on both links: "
        + ", ".join(f"{c} {b / 1e6:.3f}" for c, b in by_ch.items())
        + f"; total {total / 1e6:.3f} MB (paper: 25.28 MB)"
    )
    (a.work / "fusion_bench.json").write_text(
        json.dumps(
            {"rows": dict(rows), "wall_s": wall, "registered": registered, "mb_by_channel": by_ch},
            indent=1,
            default=float,
        )
    )


if __name__ == "__main__":
    main()
