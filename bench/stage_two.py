"""Registration stage two offline: a finished swarm run's global ATE with the rigid move
alone, with its own global_traj.txt, and with stage two redone under other sigmas.

    .venv/bin/python bench/stage_two.py RUN SCENE [--odom 0.002,0.001,0.0005]
                                        [--odom-max 0.004] [--anchor 0.01]

RUN: a `mcnd launch` folder (agentK/ with traj.txt, kf_traj.txt, frames.json); SCENE: the
synthetic scene it ran on (agentK/traj.txt: GT, for scoring only). Each agent's anchors
are rebuilt as the daemon builds them (mcnd.collab.stagetwo.anchors_from_edges on its
frames.json edges), with the peers' final keyframe poses (their kf_traj.txt; the daemon
used the poses it had received) and keyframe frames from kf_traj.txt's timestamps at
--fps. The global ATE is one SE(3) alignment of all agents' trajectories (as make demo's).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    from mcnd.collab.stagetwo import StageTwoParams, anchors_from_edges, bend_to_anchors
    from mcnd.eval.trajectory import Trajectory, global_ate, read_trajectory

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("scene", type=Path)
    ap.add_argument("--odom", default="0.002,0.001,0.0005", help="tightest odometry sigmas (m)")
    ap.add_argument("--odom-max", type=float, default=StageTwoParams.sigma_odom_max_m)
    ap.add_argument("--anchor", type=float, default=StageTwoParams.sigma_anchor_m)
    ap.add_argument("--fps", type=float, default=30.0)
    a = ap.parse_args()
    ks = sorted(int(p.name[5:]) for p in a.run.glob("agent*") if (p / "frames.json").exists())
    kft = {k: read_trajectory(a.run / f"agent{k}/kf_traj.txt") for k in ks}
    gts = [read_trajectory(a.scene / f"agent{k}/traj.txt") for k in ks]

    def score(ests: list[Trajectory]) -> str:
        tot, per = global_ate(ests, gts)
        return f"{tot.rmse_cm:.3f} cm (agents {', '.join(f'{r.rmse_cm:.3f}' for r in per)})"

    def redo(params: StageTwoParams | None) -> tuple[list[Trajectory], list[float]]:
        ests, sigmas = [], []
        for k in ks:
            fr = json.loads((a.run / f"agent{k}/frames.json").read_text())
            t = read_trajectory(a.run / f"agent{k}/traj.txt")
            G = np.asarray(fr["T_to_global"], np.float64)
            if params is None:
                ests.append(Trajectory(G[None] @ t.poses, t.timestamps))
                continue
            kf_frame = {i: int(round(ts * a.fps)) for i, ts in enumerate(kft[k].timestamps)}
            peers = {p: dict(enumerate(kft[p].poses)) for p in ks if p != k}
            T_all = {int(p): np.asarray(T) for p, T in fr["T_to_global_all"].items()}
            anchors = anchors_from_edges(k, fr["edges"], kf_frame, peers, T_all)
            kfs = np.array(sorted(kf_frame.values()), dtype=np.int64)
            res = bend_to_anchors(t.poses, G, kfs, anchors, params)
            ests.append(Trajectory(res.poses, t.timestamps))
            if res.anchors:
                sigmas.append(res.sigma_odom_m)
        return ests, sigmas

    files = [read_trajectory(a.run / f"agent{k}/global_traj.txt") for k in ks]
    print(f"global_traj.txt (the daemons'): {score(files)}")
    print(f"rigid move (stage one only):    {score(redo(None)[0])}")
    for om in (float(x) for x in a.odom.split(",")):
        for hi in sorted({om, max(om, a.odom_max)}):
            p = StageTwoParams(sigma_odom_m=om, sigma_odom_max_m=hi, sigma_anchor_m=a.anchor)
            ests, sig = redo(p)
            used = ", ".join(f"{s * 1000:g}" for s in sig)
            print(f"odom {om * 1000:g} mm (max {hi * 1000:g}; used {used} mm), anchor "
                  f"{a.anchor * 100:g} cm: {score(ests)}")  # fmt: skip


if __name__ == "__main__":
    main()
