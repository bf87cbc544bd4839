"""The one-page HTML report: scores, trajectories, links by channel, loops; in headless Chromium."""

from __future__ import annotations

import base64
import json
import math
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from cli.main import main
from mcnd.eval.htmlreport import collect, render_page, write_html
from mcnd.eval.trajectory import write_tum
from mcnd.net.links import Links
from mcnd.net.memory import MemoryBus, MemoryTransport


def _circle(n: int, r: float, phase: float) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses on a circle, looking at its centre."""
    out = np.tile(np.eye(4), (n, 1, 1))
    for i, a in enumerate(np.linspace(phase, phase + math.pi, n)):
        out[i, :3, 3] = [r * math.cos(a), r * math.sin(a), 1.2]
    return out


def _scene_and_run(tmp_path, global_offset_m: float = 0.0):
    """GT scene (agent<k>/traj.txt) and a run whose agents are in their own frames.

    Agent k's own frame is GT moved by a rigid T_k (its first pose at the origin), plus
    2 mm noise; global_traj.txt is T_1-aligned (what registration gives), with an
    optional error of agent 2's frame (`global_offset_m` along x)."""
    rng = np.random.default_rng(0)
    scene, run = tmp_path / "scene", tmp_path / "run"
    bus = MemoryBus()
    ta, tb = MemoryTransport(bus, "a"), MemoryTransport(bus, "b")
    la, lb = Links(ta, 1, 20_000.0, 8_000), Links(tb, 2, math.inf, 1e6)
    tb.subscribe("k/1/to/2/*", lambda m: lb.get(1).receive(m.key.rsplit("/", 1)[1], m))
    la.get(2).send("desc", "k/1/to/2/desc", b"d" * 900)
    la.get(2).send("pose", "k/1/to/2/pose", b"p" * 300)
    la.get(2).send("weights", "k/1/to/2/weights", b"w" * 12_000)
    assert la.get(2).flush(10)
    T1 = np.linalg.inv(_circle(1, 2.0, 0.0)[0])
    for k, phase in ((1, 0.0), (2, 2.0)):
        gt = _circle(60, 2.0, phase)
        stamps = np.arange(60) / 30.0
        noisy = gt.copy()
        noisy[:, :3, 3] += rng.normal(0, 0.002, (60, 3))
        own = np.linalg.inv(gt[0]) @ noisy  # own frame: first camera at the origin
        glob = T1 @ noisy
        if k == 2:
            glob[:, 0, 3] += global_offset_m
        (scene / f"agent{k}").mkdir(parents=True)
        write_tum(scene / f"agent{k}" / "traj.txt", gt, stamps)
        d = run / f"agent{k}"
        d.mkdir(parents=True)
        write_tum(d / "traj.txt", own, stamps)
        write_tum(d / "global_traj.txt", glob, stamps)
        links = la if k == 1 else lb
        (d / "links.json").write_text(json.dumps(links.report()))
        (d / "report.json").write_text(
            json.dumps(
                {
                    "frames": 60,
                    "keyframes": 12,
                    "submaps": 1,
                    "map_size_mb": 1.5,
                    "map_time_per_keyframe_s": 0.8,
                    "psnr_db": 24.0,
                    "tracking": {"ok": 55, "weak": 4, "lost": 1, "not_ok": []},
                }
            )
        )
        edge = {
            "agent_a": 1,
            "agent_b": 2,
            "kf_a": 3,
            "kf_b": 7,
            "inliers": 85,
            "residual_m": 0.004,
            "t_s": 12.5,
        }
        (d / "frames.json").write_text(json.dumps({"component": [1, 2], "edges": [edge]}))
    la.close()
    lb.close()
    return scene, run


def _images(page_html: str) -> list[np.ndarray]:
    out = []
    for b64 in re.findall(r'src="data:image/png;base64,([^"]+)"', page_html):
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None
        out.append(img)
    return out


def test_scores_use_own_and_one_global_alignment(tmp_path):
    scene, run = _scene_and_run(tmp_path)
    page = collect(run, scene)
    assert [a.agent for a in page.agents] == [1, 2]
    for a in page.agents:  # own frame: its own SE(3) alignment removes T_k; the noise stays
        assert a.ate is not None and 0.1 < a.ate.rmse_cm < 0.6
    assert page.global_ate is not None and page.global_ate.rmse_cm < 0.6
    # an agent whose global frame is 30 cm off cannot hide it under one alignment
    bad = collect(_scene_and_run(tmp_path / "bad", global_offset_m=0.3)[1], scene)
    assert bad.global_ate.rmse_cm > 10.0
    assert all(a.ate.rmse_cm < 0.6 for a in bad.agents)


def test_page_is_self_contained_with_every_section(tmp_path):
    scene, run = _scene_and_run(tmp_path)
    text = render_page(collect(run, scene))
    assert "<script" not in text and "http" not in text.replace("http-equiv", "")
    for needle in (
        "Scores",
        "global",
        "Links: bytes by channel",
        "Inter-agent loops",
        "1 - 2",
        "55 / 4 / 1",
    ):
        assert needle in text
    imgs = _images(text)
    # own trajectories, global trajectories, 2 links, loops timeline
    assert len(imgs) == 5
    assert all(img.std() > 5 for img in imgs)  # not blank
    # the per-channel series reached the page: the link plot has a legend per channel
    assert "weights MB" in text and "0.012" in text


def test_page_without_gt_or_links(tmp_path):
    d = tmp_path / "single"
    d.mkdir()
    poses = _circle(10, 1.0, 0.0)
    write_tum(d / "traj.txt", poses, np.arange(10) / 30.0)
    text = render_page(collect(d))
    assert "no ground truth given" in text and "no links.json" in text
    assert len(_images(text)) == 1


def test_cli_report_html(tmp_path, capsys):
    scene, run = _scene_and_run(tmp_path)
    assert main(["report", str(run), "--html", "--gt", str(scene), "--no-plots"]) == 0
    assert (run / "report.html").stat().st_size > 10_000
    assert main(["report", str(run), "--gt", str(scene)]) == 2
    assert "--gt" in capsys.readouterr().err
    assert main(["report", str(run), "--html", "--gt", str(tmp_path / "nope")]) == 2
    assert "no such ground-truth folder" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
def test_page_in_headless_chromium(tmp_path):
    scene, run = _scene_and_run(tmp_path)
    page = write_html(run, scene)
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--window-size=1200,2400",
    ]
    url = page.resolve().as_uri()
    dom = subprocess.run(
        ["chromium", *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120
    )
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert "Inter-agent loops" in dom.stdout and dom.stdout.count("<img") == 5
    shot = tmp_path / "shot.png"
    r = subprocess.run(
        ["chromium", *flags, f"--screenshot={shot}", url],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (2400, 1200)
    # the plots are drawn: many non-white pixels, several colours (lines, not just text)
    nonwhite = (img < 200).any(axis=2).mean()
    assert nonwhite > 0.02
    assert len(np.unique(img.reshape(-1, 3) // 32, axis=0)) > 8
