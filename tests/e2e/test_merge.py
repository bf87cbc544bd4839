"""`mcnd merge`: the global mesh of two agents covers the union of what each saw."""

from __future__ import annotations

import json

import numpy as np

from cli.main import main
from mcnd.data import open_sequence
from mcnd.eval.recon import evaluate_mesh


def _map(scene, k, out) -> None:
    argv = ["run", "--data", str(scene / f"agent{k}"), "--gt-poses", "--out", str(out), "--quiet"]
    argv += ["--stride", "2", "--threads", "1"]
    for kv in ("first_iters=60", "iters=8", "rays=512", "kf_every=3", "mesh_voxel_m=0.04"):
        argv += ["--set", f"mapping.{kv}"]
    assert main(argv) == 0


def test_merge_covers_the_union(tiny_scene, tmp_path, capsys):
    run = tmp_path / "run"
    for k in (1, 2):
        _map(tiny_scene, k, run / f"agent{k}")
    # GT poses put both agents in the scene's frame: say so, as registration would
    for k in (1, 2):
        doc = {"agent": k, "component": [1, 2], "T_to_global": np.eye(4).tolist()}
        (run / f"agent{k}" / "frames.json").write_text(json.dumps(doc))
    assert main(["merge", str(run), "--voxel", "0.04", "--threads", "-1"]) == 2
    assert "--threads" in capsys.readouterr().err
    assert main(["merge", str(run), "--voxel", "0.04"]) == 0
    assert "agents 1, 2" in capsys.readouterr().out
    seqs = [open_sequence(tiny_scene / f"agent{k}") for k in (1, 2)]
    both = (seqs[0].intrinsics, [*seqs[0].gt_poses(), *seqs[1].gt_poses()])
    kw = dict(points=30_000, cameras=both, cull="gt")
    glob = evaluate_mesh(run / "global_mesh.ply", tiny_scene / "mesh.ply", **kw)
    own = [
        evaluate_mesh(run / f"agent{k}" / "mesh.ply", tiny_scene / "mesh.ply", **kw) for k in (1, 2)
    ]
    assert glob.completion_ratio_pct >= max(o.completion_ratio_pct for o in own) - 0.5
    assert glob.accuracy_cm < 1.25 * max(o.accuracy_cm for o in own) + 0.5
    # an agent alone in its frame merges alone
    (run / "agent2" / "frames.json").unlink()
    doc = {"agent": 1, "component": [1], "T_to_global": np.eye(4).tolist()}
    (run / "agent1" / "frames.json").write_text(json.dumps(doc))
    assert main(["merge", str(run), "--out", str(tmp_path / "a1.ply"), "--voxel", "0.04"]) == 0
    assert "agents 1 in" in capsys.readouterr().out


def test_merge_bad_input(tmp_path, capsys):
    assert main(["merge", str(tmp_path)]) == 2
    assert "no agent folders" in capsys.readouterr().err
    (tmp_path / "agent1").mkdir()
    assert main(["merge", str(tmp_path)]) == 2
    assert "no checkpoint" in capsys.readouterr().err
