"""ATE on cases with known answers; trajectory files; the `mcnd eval traj` CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mcnd.errors import InputError
from mcnd.eval.trajectory import (
    Trajectory,
    ate,
    global_ate,
    read_trajectory,
    umeyama,
    write_tum,
)


def _traj(n: int = 60, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) smooth camera-to-world poses on a 3-D curve."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, n)
    P = np.zeros((n, 4, 4))
    P[:, 3, 3] = 1
    P[:, :3, 3] = np.stack([np.cos(t), 0.7 * np.sin(t), 0.2 * np.sin(2 * t)], 1) + rng.normal(
        0, 0.01, (n, 3)
    )
    P[:, :3, :3] = Rotation.from_rotvec(np.stack([0.1 * t, 0.3 * np.sin(t), t], 1)).as_matrix()
    return P


def _rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_known_rigid_offset():
    gt = _traj()
    off = _rigid([0.3, -0.2, 1.0], [0.5, -1.0, 0.2])
    est = off @ gt
    E, G = Trajectory(est), Trajectory(gt)
    assert ate(E, G, "se3").rmse_cm < 1e-8
    assert ate(E, G, "origin").rmse_cm < 1e-8  # a left offset is undone by the first pose
    r = ate(E, G, "se3")
    assert np.allclose(r.transform, np.linalg.inv(off), atol=1e-9)
    # a pure translation is the known value without alignment
    shift = _rigid([0, 0, 0], [0.03, -0.04, 0.0])
    r = ate(Trajectory(shift @ gt), G, "none")
    assert r.rmse_cm == pytest.approx(5.0) and r.max_cm == pytest.approx(5.0)


def test_origin_alignment_known_value():
    """A wrong first orientation rotates the whole estimate about the first position."""
    gt = _traj()
    est = gt.copy()
    d = Rotation.from_rotvec([0, 0, 0.05]).as_matrix()
    est[0, :3, :3] = gt[0, :3, :3] @ d
    Q = gt[0, :3, :3] @ d.T @ gt[0, :3, :3].T
    rel = gt[:, :3, 3] - gt[0, :3, 3]
    expect = np.linalg.norm(rel @ Q.T - rel, axis=1) * 100
    r = ate(Trajectory(est), Trajectory(gt), "origin")
    assert r.rmse_cm == pytest.approx(np.sqrt(np.mean(expect**2)), rel=1e-9)
    assert r.median_cm == pytest.approx(np.median(expect), rel=1e-9)
    assert r.rmse_cm > 1.0
    assert ate(Trajectory(est), Trajectory(gt), "se3").rmse_cm < 1e-8  # positions are exact


def test_sim3_recovers_scale():
    gt = _traj()
    est = gt.copy()
    R = Rotation.from_rotvec([0.1, 0.5, -0.3]).as_matrix()
    est[:, :3, 3] = 0.5 * gt[:, :3, 3] @ R.T + [1.0, 2.0, 3.0]
    est[:, :3, :3] = R @ gt[:, :3, :3]
    r = ate(Trajectory(est), Trajectory(gt), "sim3")
    assert r.rmse_cm < 1e-8 and r.scale == pytest.approx(2.0)
    assert ate(Trajectory(est), Trajectory(gt), "se3").rmse_cm > 10


def test_umeyama_recovers_transform_and_stays_a_rotation():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3))
    src[:, 2] = 0  # planar: a reflection fits as well, Umeyama must not return it
    R = Rotation.from_rotvec([0.4, -0.1, 2.0]).as_matrix()
    dst = 1.7 * src @ R.T + [0.1, 0.2, 0.3]
    R2, t2, s2 = umeyama(src, dst, with_scale=True)
    assert np.allclose(R2, R, atol=1e-9) and s2 == pytest.approx(1.7)
    assert np.allclose(t2, [0.1, 0.2, 0.3]) and np.linalg.det(R2) == pytest.approx(1.0)


def test_tum_roundtrip_and_timestamp_association(tmp_path):
    gt = _traj(90)
    stamps = 100.0 + np.arange(90) / 30
    write_tum(tmp_path / "gt.txt", gt, stamps)
    G = read_trajectory(tmp_path / "gt.txt")
    assert np.allclose(G.poses, gt, atol=1e-8) and np.allclose(G.timestamps, stamps)
    # a sparser estimate, stamped 5 ms off: 30 matches by time, none by index
    write_tum(tmp_path / "est.txt", gt[::3], stamps[::3] + 0.005)
    E = read_trajectory(tmp_path / "est.txt")
    r = ate(E, G)
    assert r.matched == 30 and r.rmse_cm < 1e-5
    with pytest.raises(InputError, match="only 0 poses match"):
        ate(E, G, max_dt=0.001)
    # 16-number files have no stamps: by index, equal lengths required
    (tmp_path / "m.txt").write_text(
        "\n".join(" ".join(f"{v:.12f}" for v in T.reshape(-1)) for T in gt) + "\n"
    )
    M = read_trajectory(tmp_path / "m.txt")
    (tmp_path / "seq").mkdir()
    (tmp_path / "seq" / "traj.txt").write_text((tmp_path / "m.txt").read_text())
    assert np.array_equal(read_trajectory(tmp_path / "seq").poses, M.poses)
    assert M.timestamps is None and ate(M, G).rmse_cm < 1e-5  # G has 9 decimals
    with pytest.raises(InputError, match="no timestamps"):
        ate(M, E, fps=None)
    # a stamped estimate (frame i at i / 30 s, every other frame) against an unstamped GT
    write_tum(tmp_path / "half.txt", gt[::2], np.arange(0, 90, 2) / 30)
    r = ate(read_trajectory(tmp_path / "half.txt"), M)
    assert r.matched == 45 and r.rmse_cm < 1e-5


def test_global_ate_uses_one_alignment():
    g1, g2 = _traj(40, 1), _traj(40, 2)
    g2[:, :3, 3] += [3.0, 0, 0]
    a = _rigid([0, 0, 0.5], [1, 0, 0])
    b = _rigid([0, 0, -0.5], [0, 1, 0])
    tot, per = global_ate(
        [Trajectory(a @ g1), Trajectory(a @ g2)], [Trajectory(g1), Trajectory(g2)]
    )
    assert tot.rmse_cm < 1e-8 and tot.matched == 80 and len(per) == 2
    tot, per = global_ate(
        [Trajectory(a @ g1), Trajectory(b @ g2)], [Trajectory(g1), Trajectory(g2)]
    )
    assert ate(Trajectory(b @ g2), Trajectory(g2)).rmse_cm < 1e-8  # alone each is perfect
    assert tot.rmse_cm > 50 and per[0].rmse_cm > 1 and per[1].rmse_cm > 1


@pytest.mark.parametrize(
    "text, match",
    [
        ("0 0 0 0 0 0 0 1\n1 0 0 nan 0 0 0 1\n", "line 2: non-finite"),
        ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 x\n", "line 2: not a list of numbers"),
        ("0 0 0 0 0 0 0 1\n1 2 3\n", "line 2: expected 8 numbers"),
        ("# header\n0 0 0 0 0 0 0 2\n", "line 2: quaternion"),
        ("# nothing\n", "no poses"),
        (" ".join(["1"] * 16) + "\n", "line 1"),  # not a rigid transform
    ],
)
def test_bad_trajectory_files(tmp_path, text, match):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        read_trajectory(p)
    assert "bad.txt" in str(e.value)


def test_cli_traj(tmp_path, capsys):
    from cli.main import main

    gt = _traj(50)
    stamps = np.arange(50) / 30
    write_tum(tmp_path / "gt.txt", gt, stamps)
    write_tum(tmp_path / "est.txt", _rigid([0, 0, 0], [0, 0, 0.02]) @ gt, stamps)
    out = tmp_path / "r.json"
    png = tmp_path / "p.png"
    args = ["eval", "traj", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt")]
    assert main([*args, "--align", "none", "--json", str(out), "--plot", str(png)]) == 0
    assert "2.000" in capsys.readouterr().out
    d = json.loads(out.read_text())
    assert d["agents"][0]["rmse_cm"] == pytest.approx(2.0) and d["align"] == "none"
    assert png.stat().st_size > 1000
    assert main([*args, str(tmp_path / "est.txt"), str(tmp_path / "gt.txt")]) == 0
    assert "global" in capsys.readouterr().out
    (tmp_path / "bad.txt").write_text("0 0 0 0 0 0 0 1\n0.1 0 inf 0 0 0 0 1\n")
    assert main(["eval", "traj", str(tmp_path / "bad.txt"), str(tmp_path / "gt.txt")]) == 2
    err = capsys.readouterr().err
    assert "bad.txt" in err and "line 2" in err and "Traceback" not in err
    assert main(["eval", "traj", str(tmp_path / "est.txt")]) == 2
    assert main([*args, "--align", "affine"]) == 2
    assert "--align" in capsys.readouterr().err
    assert main(["eval", "traj", str(tmp_path / "missing.txt"), str(tmp_path / "gt.txt")]) == 2
    assert "missing.txt" in capsys.readouterr().err
