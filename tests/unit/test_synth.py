"""Synthetic scenes: determinism, exact geometry, motion bounds, overlap, noise model."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from mcnd.data import open_sequence
from mcnd.data.synth import (
    MAX_STEP_M,
    MAX_STEP_RAD,
    SynthSpec,
    build_scene,
    generate,
    kinect_noise,
    motion_steps,
    render,
)
from mcnd.errors import InputError


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _backproject(seq, step: int = 1, pix: int = 1) -> list[np.ndarray]:
    """World points of every `step`-th frame, every `pix`-th pixel (valid depth only)."""
    K = seq.intrinsics
    out = []
    for i in range(0, len(seq), step):
        f = seq.frame(i)
        v, u = np.mgrid[0 : K.height : pix, 0 : K.width : pix]
        z = f.depth[::pix, ::pix]
        m = z > 0
        pc = np.stack([(u[m] - K.cx) / K.fx * z[m], (v[m] - K.cy) / K.fy * z[m], z[m]], 1)
        out.append(pc @ f.pose[:3, :3].T + f.pose[:3, 3])
    return out


def _mesh_distance(mesh_path: Path, pts: np.ndarray) -> np.ndarray:
    import open3d as o3d

    mesh = o3d.t.io.read_triangle_mesh(str(mesh_path))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    return rc.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


def test_worker_processes_write_the_same_files(tmp_path):
    """generate() renders agents in worker processes for long sequences: same bytes."""
    spec = SynthSpec(agents=2, frames=8, width=64, height=48, noise="kinect", seed=3, cut=(3, 5))
    a, b = tmp_path / "a", tmp_path / "b"
    ra = generate(a, spec, workers=1)
    rb = generate(b, spec, workers=2)  # the parent measures the overlaps while they render
    ha = _hashes(a)
    assert len(ha) == 2 * (2 * 6 + 2) + 2 and ha == _hashes(b)
    assert len(ra.overlaps) == 1 and ra.overlaps == rb.overlaps and ra.frames == rb.frames


def test_same_seed_same_files(tmp_path):
    spec = SynthSpec(agents=2, frames=10, width=64, height=48, noise="kinect", seed=3)
    a, b = tmp_path / "a", tmp_path / "b"
    generate(a, spec)
    generate(b, spec)
    ha, hb = _hashes(a), _hashes(b)
    assert len(ha) == 2 * (2 * 10 + 2) + 2  # frames + depths + traj + cam per agent; mesh; cam
    assert ha == hb
    other = build_scene(SynthSpec(**{**vars(spec), "seed": 4}))
    same = build_scene(spec)
    assert np.array_equal(same.vertices, build_scene(spec).vertices)
    assert other.vertices.shape != same.vertices.shape or not np.allclose(
        other.vertices, same.vertices
    )


def test_layout_and_depth_lies_on_gt_mesh(tiny_scene):
    assert (tiny_scene / "mesh.ply").is_file() and (tiny_scene / "cam.json").is_file()
    for agent in ("agent1", "agent2"):
        seq = open_sequence(tiny_scene / agent)
        assert seq.layout == "replica" and len(seq) == 30 and seq.has_gt_poses
        assert (seq.intrinsics.width, seq.intrinsics.height) == (160, 120)
        pts = np.concatenate(_backproject(seq, step=7, pix=2))
        assert len(pts) > 10000
        d = _mesh_distance(tiny_scene / "mesh.ply", pts)
        assert np.median(d) < 1e-3
        assert np.percentile(d, 99) < 5e-3  # depth png quantisation is 0.15 mm


def test_motion_bounds_loops_and_clearance(tiny_scene):
    import open3d as o3d

    from mcnd.data.replica import read_traj

    mesh = o3d.t.io.read_triangle_mesh(str(tiny_scene / "mesh.ply"))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    for agent in ("agent1", "agent2"):
        P = np.stack(read_traj(tiny_scene / agent / "traj.txt"))
        dt, dr = motion_steps(P)
        assert dt.max() <= MAX_STEP_M and dr.max() <= MAX_STEP_RAD
        assert dt.mean() > 0.002  # it moves
        # smooth: small second differences of position and of the viewing direction
        assert np.linalg.norm(np.diff(P[:, :3, 3], 2, axis=0), axis=1).max() < 0.004
        assert np.linalg.norm(np.diff(P[:, :3, 2], 2, axis=0), axis=1).max() < np.deg2rad(0.5)
        R = P[:, :3, :3]
        assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-6)
        assert np.allclose(np.linalg.det(R), 1.0)
        # a loop: the last frame is one step away from the first
        assert np.linalg.norm(P[-1, :3, 3] - P[0, :3, 3]) <= MAX_STEP_M
        clearance = rc.compute_distance(o3d.core.Tensor(P[:, :3, 3].astype(np.float32))).numpy()
        assert clearance.min() > 0.4


@pytest.mark.parametrize("kind", ["room", "apartment", "corridor"])
@pytest.mark.parametrize("seed", [1, 4])
def test_scene_kinds_render_sensible_depth(kind, seed):
    import open3d as o3d

    spec = SynthSpec(scene=kind, width=80, height=60, frames=20, seed=seed)
    scene = build_scene(spec)
    assert len(np.unique(scene.tri_material)) >= 15  # many distinct surfaces
    # the whole tour keeps clear of walls, doorways and furniture
    pos = o3d.core.Tensor(scene.tour.pos.astype(np.float32))
    assert scene.raycaster.compute_distance(pos).numpy().min() > 0.45
    intr = spec.intrinsics()
    tour = scene.tour
    e = np.linspace(0, tour.length, 6, endpoint=False)
    pos, yaw, pitch = tour.at(e)
    from mcnd.data.synth import look_pose

    depths, rgbs = [], []
    for i in range(len(e)):
        rgb, depth = render(scene, intr, look_pose(pos[i], yaw[i], pitch[i]))
        depths.append(depth)
        rgbs.append(rgb)
    d = np.concatenate([x[x > 0] for x in depths])
    assert np.mean(np.concatenate([x.ravel() for x in depths]) > 0) > 0.98  # closed scenes
    assert 0.5 < np.median(d) < 5.0
    assert np.mean((d > 0.4) & (d < 6.0)) > 0.9
    # texture: strong image gradients almost everywhere
    g = np.concatenate([np.abs(np.diff(x.astype(float).mean(2), axis=1)).ravel() for x in rgbs])
    assert np.mean(g > 1.0) > 0.5


def test_agents_overlap_as_asked(tiny_scene):
    """Fraction of one agent's surface (2 cm voxels) within 5 cm of the other's, both ways.

    Generation calibrates the same measure (measure_overlap) by bisection on
    renders of at most 10 views per agent; here every other written frame,
    at full resolution, is used. The bisection's resolution plus the change
    of views/sampling moves the value by a few hundredths (0.31 here, 0.27
    and 0.34 one way and the other), so 0.3 +- 0.07 is asked.
    """
    from scipy.spatial import cKDTree

    def surface(agent):
        pts = np.concatenate(_backproject(open_sequence(tiny_scene / agent), step=2, pix=1))
        _, idx = np.unique(np.floor(pts / 0.02).astype(np.int64), axis=0, return_index=True)
        return pts[idx]

    a, b = surface("agent1"), surface("agent2")
    ab = np.mean(cKDTree(b).query(a, distance_upper_bound=0.05)[0] < 0.05)
    ba = np.mean(cKDTree(a).query(b, distance_upper_bound=0.05)[0] < 0.05)
    assert abs((ab + ba) / 2 - 0.3) < 0.07, (ab, ba)


def test_overlap_follows_the_spec(synth_scene):
    """More asked overlap gives more shared surface."""
    from mcnd.data.synth import agent_trajectories, measure_overlap

    spec_lo = SynthSpec(frames=20, width=80, height=60, overlap=0.1)
    spec_hi = SynthSpec(frames=20, width=80, height=60, overlap=0.6)
    scene = build_scene(spec_lo)
    lo = measure_overlap(scene, agent_trajectories(scene, spec_lo))[0]
    hi = measure_overlap(scene, agent_trajectories(scene, spec_hi))[0]
    assert abs(lo - 0.1) < 0.08 and abs(hi - 0.6) < 0.08


def test_kinect_noise_grows_with_depth():
    rng = np.random.default_rng(0)
    depth = np.full((120, 160), 1.0, np.float32)
    depth[:, 80:] = 3.0
    rgb = np.full((120, 160, 3), 128, np.uint8)
    noisy_rgb, noisy = kinect_noise(rgb, depth, rng)
    near, far = noisy[:, 10:70], noisy[:, 90:150]
    s_near = np.std(near[near > 0] - 1.0)
    s_far = np.std(far[far > 0] - 3.0)
    expect = lambda z: 0.0012 + 0.0019 * (z - 0.4) ** 2
    assert s_near == pytest.approx(expect(1.0), rel=0.1)
    assert s_far == pytest.approx(expect(3.0), rel=0.1)
    # holes at the depth edge, a few random dropouts elsewhere
    assert np.mean(noisy[:, 79:81] == 0) > 0.5
    assert 0.0005 < np.mean(near == 0) < 0.01
    assert 0.5 < np.std(noisy_rgb.astype(float) - 128) < 4


def test_loop_path_goes_once_around_and_back_to_the_start():
    from mcnd.data.synth import agent_trajectories

    spec = SynthSpec(agents=2, frames=240, width=64, height=48, seed=1, path="loop")
    trajs = agent_trajectories(build_scene(spec), spec)
    assert len(trajs) == 2
    for P in trajs:
        dt, dr = motion_steps(np.concatenate([P, P[:1]]))  # including the step back to frame 0
        assert dt.max() <= MAX_STEP_M and dr.max() <= MAX_STEP_RAD
        # far from the start half-way, back at it at the end: a loop, not out-and-back
        half = len(P) // 2
        fwd = P[:, :3, 2]
        assert np.degrees(np.arccos(np.clip(fwd[0] @ fwd[half], -1, 1))) > 120
        heading = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
        assert abs(heading[-1] - heading[0]) > np.deg2rad(300)  # one full turn
    assert not np.allclose(trajs[0][0], trajs[1][0])  # agents start apart
    with pytest.raises(InputError, match="--frames"):
        agent_trajectories(build_scene(spec), SynthSpec(**{**vars(spec), "frames": 40}))
    apt = SynthSpec(agents=1, frames=240, scene="apartment", path="loop")
    with pytest.raises(InputError, match="--path"):
        agent_trajectories(build_scene(apt), apt)


def test_bad_spec_is_input_error():
    with pytest.raises(InputError, match="--scene"):
        SynthSpec(scene="castle").validate()
    with pytest.raises(InputError, match="--overlap"):
        SynthSpec(overlap=1.5).validate()
    with pytest.raises(InputError, match="--frames"):
        SynthSpec(frames=2).validate()
    with pytest.raises(InputError, match="--path"):
        SynthSpec(path="spiral").validate()


def test_cli_synth(tmp_path, capsys):
    from cli.main import main

    assert (
        main(["synth", str(tmp_path / "s"), "--agents", "1", "--frames", "12", "--size", "48x36"])
        == 0
    )
    assert "12 frames 48x36" in capsys.readouterr().out
    assert (tmp_path / "s" / "agent1" / "results" / "frame000011.jpg").is_file()
    assert main(["synth", str(tmp_path / "t"), "--scene", "castle"]) == 2
    assert "--scene" in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "t"), "--size", "big"]) == 2
    assert not (tmp_path / "t").exists()
    # a re-run replaces an earlier output (fewer frames leave no stale files) ...
    assert (
        main(["synth", str(tmp_path / "s"), "--agents", "1", "--frames", "8", "--size", "32x24"])
        == 0
    )
    assert len(list((tmp_path / "s" / "agent1" / "results").iterdir())) == 16
    # ... but never a folder with other things in it
    (tmp_path / "s" / "notes.txt").write_text("mine")
    assert main(["synth", str(tmp_path / "s"), "--agents", "1", "--frames", "8"]) == 2
    assert "notes.txt" in capsys.readouterr().err
    assert (tmp_path / "s" / "notes.txt").read_text() == "mine"
