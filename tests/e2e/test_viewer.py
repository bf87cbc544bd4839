"""The live view: `mcnd run --rrd FILE` saves a Rerun recording that reads back with rerun-sdk."""

from __future__ import annotations

import numpy as np
import pytest

from cli.main import main


def _entities(rrd) -> dict[str, int]:
    from rerun.chunk import RrdReader

    out: dict[str, int] = {}
    for c in RrdReader(rrd).stream().to_chunks():
        out[str(c.entity_path)] = out.get(str(c.entity_path), 0) + c.num_rows
    return out


def test_run_saves_a_recording(tiny_scene, tmp_path, one_thread, capsys):
    pytest.importorskip("rerun")
    rrd = tmp_path / "view.rrd"
    argv = ["run", "--data", str(tiny_scene / "agent1"), "--gt-poses", "--out", str(tmp_path / "r")]
    argv += ["--max-frames", "8", "--quiet", "--rrd", str(rrd), "--viewer-images", "4"]
    for kv in ("first_iters=30", "iters=2", "rays=256", "mesh_voxel_m=0.05"):
        argv += ["--set", f"mapping.{kv}"]
    assert main(argv) == 0
    assert "0 dropped" in capsys.readouterr().out
    ents = _entities(rrd)
    assert ents["/agent0/camera"] >= 8  # a pose every frame
    assert ents["/agent0/trajectory"] == 8
    assert ents["/agent0/camera/rgb"] == 2 and ents["/agent0/camera/depth"] == 2  # frames 0, 4
    assert ents["/agent0/keyframes"] >= 1
    assert ents.get("/agent0/mesh", 0) == 1


def test_bounded_queue_drops_instead_of_blocking(tmp_path):
    pytest.importorskip("rerun")
    from mcnd.viz.rerun_view import LiveView

    view = LiveView(3, rrd=tmp_path / "v.rrd", queue_size=4)
    view._q.put(None)  # the worker stops at once: nothing drains the queue any more
    view._thread.join(5)
    K = np.eye(3)
    for i in range(10):
        view.camera(i, np.eye(4), K)
    assert view.dropped == 6  # 4 queued, the rest dropped, none blocked
    view._thread = type(view._thread)(target=view._run, daemon=True)
    view._thread.start()
    view.close()
    assert view.logged == 4 and view.error is None


def test_viewer_flags_are_checked(tmp_path, capsys, monkeypatch):
    base = ["run", "--data", str(tmp_path), "--out", str(tmp_path / "r")]
    assert main([*base, "--viewer", "vr"]) == 2
    assert "unknown viewer" in capsys.readouterr().err
    assert main([*base, "--viewer-addr", "rerun+http://127.0.0.1:1/proxy"]) == 2
    assert "needs --viewer" in capsys.readouterr().err
    import builtins

    real = builtins.__import__

    def no_rerun(name, *a, **kw):
        if name == "rerun" or name.startswith("rerun."):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_rerun)
    assert main([*base, "--rrd", str(tmp_path / "x.rrd")]) == 2
    assert "pip install 'mcnd[viewer]'" in capsys.readouterr().err
