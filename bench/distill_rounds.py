"""Distillation rounds offline, on a finished `bench/fusion.py` run: what a round does to the
own field, without launching daemons.

    .venv/bin/python bench/distill_rounds.py WORK [--agent 1] [--rounds 5]
                     [--set fusion.own_rays=0 ...] [--fresh-adam] [--mesh]

WORK is a bench/fusion.py --work folder (scene_*/ and swarm/). Agent A's field and keyframes
(rgb, depth, poses) come from its resume state (swarm/agentA/resume/state.pt), the peer B's
field and keyframe poses from its checkpoint, both frames from frames.json; then `--rounds`
rounds of mcnd.collab.fusion.Fusion.run_round (the daemon's round, with A's config.toml and
the --set overrides: config.toml holds the run's resolved config, so a key it has keeps the
run's value unless set), the peer taken to have moved before each. Printed:
- own |sdf| at GT: mean |SDF| (cm) of A's field at 20k GT surface points A's GT cameras saw,
  moved into A's frame by the SE(3) alignment of A's trajectory (0 = the surface exactly);
- the overlap disagreement before the first round and after the last (cm);
- with --mesh: A's mesh (Pipeline.extract_mesh) scored by `mcnd eval mesh`'s scorer before
  and after, culled by A's GT cameras.
--fresh-adam: a new Adam every round (the behaviour before the optimiser was kept).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("work", type=Path)
    ap.add_argument("--agent", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config overrides")
    ap.add_argument("--fresh-adam", action="store_true")
    ap.add_argument("--mesh", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)

    from mcnd.agent.checkpoint import load_checkpoint, load_state
    from mcnd.agent.pipeline import Pipeline, make_pose_source
    from mcnd.collab.fusion import Fusion
    from mcnd.config import load_config
    from mcnd.data import open_sequence
    from mcnd.eval.recon import evaluate_mesh, load_geometry, sample_visible, visible_mask
    from mcnd.eval.trajectory import global_ate, read_trajectory
    from mcnd.mapping.adam import Adam

    A, B = a.agent, 3 - a.agent
    swarm, scene = a.work / "swarm", next(a.work.glob("scene_*"))
    da, db = swarm / f"agent{A}", swarm / f"agent{B}"
    cfg = load_config(path=da / "config.toml", overrides=a.sets)
    seq = open_sequence(scene / f"agent{A}")
    intr = seq.intrinsics
    pipe = Pipeline.from_config(cfg, intr, make_pose_source(cfg, intr, True))
    st = load_state(da / "resume" / "state.pt")["pipeline"]
    pipe.chain.load_state(st["field"])
    pipe.renderer.load_state_dict(st["renderer"])
    pipe.store.load_state_dict(st["store"])
    peer_state, peer_kf, _ = load_checkpoint(db / "checkpoint")
    T = {k: np.asarray(json.loads((swarm / f"agent{k}" / "frames.json").read_text())["T_to_global"])
         for k in (A, B)}  # fmt: skip

    cls = Fusion
    if a.fresh_adam:

        class FreshAdam(Fusion):
            def _optimizer(self, chain):
                enc = [p for f in chain.fields for p in f.encoding_parameters() if p.requires_grad]
                return Adam(enc, lr=self.lr)

        cls = FreshAdam
    fusion = cls.from_config(cfg, intr, seed=A)
    fusion.set_peer_weights(B, peer_state, 1)
    fusion.set_peer_keyframes(
        B, {int(i): P for i, P in zip(peer_kf["ids"], peer_kf["poses"], strict=True)}
    )

    own = global_ate(
        [read_trajectory(da / "traj.txt")], [read_trajectory(scene / f"agent{A}" / "traj.txt")]
    )[0]
    S = own.transform  # A's frame -> GT
    gt = load_geometry(scene / "mesh.ply")
    cams = (intr, seq.gt_poses())
    pts, _ = sample_visible(
        gt, 20_000, np.random.default_rng(0), lambda p: visible_mask(p, gt, *cams)
    )
    Si = np.linalg.inv(S)
    p_own = torch.as_tensor(pts @ Si[:3, :3].T + Si[:3, 3], dtype=torch.float32)

    def sdf_err() -> float:
        with torch.no_grad():
            s = pipe.chain.query(p_own, None, with_color=False).sdf
        return float(s.abs().mean()) * cfg.mapping.truncation_m * 100

    def mesh_score(tag: str) -> str:
        path = a.work / f"distill_{tag}.ply"
        pipe.extract_mesh().write_ply(path)
        r = evaluate_mesh(path, scene / "mesh.ply", cameras=cams, transform=S)
        return f"{r.accuracy_cm:.2f} / {r.completion_cm:.2f} / {r.completion_ratio_pct:.1f}"

    m0 = mesh_score("before") if a.mesh else ""
    e0, t0, res = sdf_err(), time.perf_counter(), []
    for _ in range(a.rounds):
        fusion.peers[B].changed = 1.0  # the peer moved: a round is due
        res.append(fusion.run_round(B, pipe.chain, pipe.renderer, pipe.store, T[A], T[B]).result)
    fc = cfg.fusion
    label = (
        f"rays {fc.rays}, own_rays {fc.own_rays}, own_weight {fc.own_weight},"
        f" {'fresh' if a.fresh_adam else 'kept'} Adam"
    )
    print(
        f"{label}: agent {A}, {a.rounds} rounds, {time.perf_counter() - t0:.0f} s: own |sdf| at GT"
        f" {e0:.3f} -> {sdf_err():.3f} cm; overlap disagreement"
        f" {res[0].disagreement_before_cm:.3f} -> {res[-1].disagreement_after_cm:.3f} cm"
    )
    if a.mesh:
        print(f"  own mesh Acc / Comp / CR: before {m0}, after {mesh_score('after')}")


if __name__ == "__main__":
    main()
