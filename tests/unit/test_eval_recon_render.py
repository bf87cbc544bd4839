"""Mesh and rendering metrics on cases with known answers; `mcnd eval mesh|render`."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest

from mcnd.errors import InputError
from mcnd.eval.recon import Geometry, evaluate_mesh, visible_mask
from mcnd.eval.render import evaluate_render, psnr, ssim
from mcnd.types import Intrinsics


def _plane(z: float = 0.0, size: float = 2.0, n: int = 20) -> Geometry:
    """A size x size square at height z, tessellated n x n."""
    g = np.linspace(-size / 2, size / 2, n + 1)
    x, y = np.meshgrid(g, g, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    t = np.concatenate([np.stack([a, a + n + 1, a + n + 2], 1), np.stack([a, a + n + 2, a + 1], 1)])
    return Geometry(v, t)


def _save(path, g: Geometry) -> None:
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(g.vertices), o3d.utility.Vector3iVector(g.triangles)
    )
    o3d.io.write_triangle_mesh(str(path), m)


def test_mesh_against_itself_is_below_the_sampling_floor():
    g = _plane()
    r = evaluate_mesh(g, g, points=20000)
    # 20k points on 4 m^2: nearest-neighbour spacing about 0.5 / sqrt(5000 / m^2) = 0.7 cm
    assert r.accuracy_cm < 0.8 and r.completion_cm < 0.8
    assert r.completion_ratio_pct == 100.0 and r.culled == "none"


def test_mesh_shifted_by_3cm_scores_3cm():
    r = evaluate_mesh(_plane(0.03), _plane(0.0), points=20000)
    assert r.accuracy_cm == pytest.approx(3.0, abs=0.15)
    assert r.completion_cm == pytest.approx(3.0, abs=0.15)
    assert r.completion_ratio_pct > 99.0
    assert evaluate_mesh(_plane(0.06), _plane(0.0), points=5000).completion_ratio_pct == 0.0


def test_culling_keeps_what_the_camera_saw():
    """A camera 1 m above a 4 m floor sees its middle; a box on the floor hides what is under."""
    floor = _plane(0.0, size=6.0, n=60)
    box = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 0.2).translate((-0.2, -0.2, 0.0))
    v = np.concatenate([floor.vertices, np.asarray(box.vertices)])
    t = np.concatenate([floor.triangles, np.asarray(box.triangles) + len(floor.vertices)])
    scene = Geometry(v, t)
    intr = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down -z, image x along +x
    T[:3, 3] = [0, 0, 1.0]
    pts = np.array([[0.0, 0.0, 0.0], [0.3, 0.3, 0.0], [1.9, 1.9, 0.0], [0.0, 0.0, 0.2]])
    seen = visible_mask(pts, scene, intr, [T], stride=1)
    # under the box: hidden; beside it: seen; far corner: outside the frustum; box top: seen
    assert seen.tolist() == [False, True, False, True]
    # a reconstruction of what the camera sees (+-0.8 x +-0.6 m of floor, and the box)
    # completes the culled GT, not the whole floor
    part = _plane(0.0, size=2.0, n=20)
    part = Geometry(
        np.concatenate([part.vertices, np.asarray(box.vertices)]),
        np.concatenate([part.triangles, np.asarray(box.triangles) + len(part.vertices)]),
    )
    full = evaluate_mesh(part, scene, points=20000)
    culled = evaluate_mesh(part, scene, points=20000, cameras=(intr, [T]), cull_stride=1)
    assert full.completion_ratio_pct < 20
    assert culled.completion_ratio_pct > 99 and culled.culled == "both"


def test_depth_cache_renders_each_camera_once_and_changes_no_mask(tiny_scene):
    """visible_mask with a depth cache (sample_visible's batches): every camera ray cast
    once, on the first call; each call's mask equal to an uncached one's."""
    from mcnd.data.camera import read_camera_file
    from mcnd.eval.recon import load_geometry, sample_surface
    from mcnd.eval.trajectory import read_trajectory

    intr = read_camera_file(tiny_scene / "cam.json").intrinsics
    poses = read_trajectory(tiny_scene / "agent1" / "traj.txt").poses
    g = load_geometry(tiny_scene / "mesh.ply")
    rng = np.random.default_rng(0)
    cache: dict[int, np.ndarray] = {}
    for n in (3000, 5000):
        pts = sample_surface(g, n, rng)
        cached = visible_mask(pts, g, intr, poses, stride=5, depth_cache=cache)
        np.testing.assert_array_equal(cached, visible_mask(pts, g, intr, poses, stride=5))
        assert 0 < cached.sum() < n
    assert len(cache) == len(poses[::5])  # the cache holds the first call's renders
    first = {k: v.copy() for k, v in cache.items()}
    visible_mask(sample_surface(g, 100, rng), g, intr, poses, stride=5, depth_cache=cache)
    assert all(cache[k] is not None and np.array_equal(cache[k], first[k]) for k in first)


def test_visible_mask_equals_the_full_projection(tiny_scene):
    """Depth first, x and y only in front: the same mask as projecting every point with
    mul3 (the former code, kept here as the reference), cameras inside a room."""
    from mcnd.data.camera import read_camera_file
    from mcnd.data.synth import mul3
    from mcnd.eval.recon import load_geometry, sample_surface
    from mcnd.eval.trajectory import read_trajectory

    intr = read_camera_file(tiny_scene / "cam.json").intrinsics
    poses = read_trajectory(tiny_scene / "agent2" / "traj.txt").poses[::5]
    g = load_geometry(tiny_scene / "mesh.ply")
    pts = sample_surface(g, 20000, np.random.default_rng(1))
    cache: dict[int, np.ndarray] = {}
    got = visible_mask(pts, g, intr, poses, stride=1, depth_cache=cache)
    W, H = intr.width, intr.height
    ref = np.zeros(len(pts), bool)
    for i, T in enumerate(poses):
        pc = mul3(pts - T[:3, 3], T[:3, :3].T)
        z = pc[:, 2]
        front = (z > 1e-3) & (z < 10.0)
        zs = np.where(front, z, 1.0)
        pu = np.round(intr.fx * pc[:, 0] / zs + intr.cx).astype(np.int64)
        pv = np.round(intr.fy * pc[:, 1] / zs + intr.cy).astype(np.int64)
        idx = np.flatnonzero(front & (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H))
        d = cache[i][pv[idx], pu[idx]]
        ok = ~np.isfinite(d) | (z[idx] <= d + 0.03 + 1.5 * z[idx] / intr.fx)
        ref[idx[ok]] = True
    assert 0 < got.sum() < len(pts)
    np.testing.assert_array_equal(got, ref)


def _visible_mask_reference(pts, occluder, intr, poses, cache, tol_m=0.03, far_m=10.0):
    """visible_mask before its cell culling: every unseen point projected into every
    camera; cache: camera index -> depth (filled by a visible_mask call, cameras it never
    needed are rendered here)."""
    import open3d as o3d

    W, H = intr.width, intr.height
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dirs = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones((H, W))], -1)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(occluder.vertices.astype(np.float32)),
        o3d.core.Tensor(occluder.triangles.astype(np.uint32)),
    )
    seen = np.zeros(len(pts), bool)
    for i, T in enumerate(poses):
        R, c = T[:3, :3], T[:3, 3]
        if i not in cache:
            rays = np.concatenate([np.broadcast_to(c, (H, W, 3)), dirs @ R.T], -1)
            cache[i] = rc.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        todo = np.flatnonzero(~seen)
        cam = (pts[todo] - c) @ R
        z = cam[:, 2]
        fr = np.flatnonzero((z > 1e-3) & (z < far_m))
        pu = np.round(intr.fx * cam[fr, 0] / z[fr] + intr.cx).astype(np.int64)
        pv = np.round(intr.fy * cam[fr, 1] / z[fr] + intr.cy).astype(np.int64)
        inside = (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
        idx = fr[inside]
        d = cache[i][pv[inside], pu[inside]]
        ok = ~np.isfinite(d) | (z[idx] <= d + tol_m + 1.5 * z[idx] / intr.fx)
        seen[todo[idx[ok]]] = True
    return seen


def test_visible_mask_cell_culling_changes_no_point(tiny_scene):
    """The cubes visible_mask skips per camera hold no point the full projection sees:
    points on the room, scattered around it (behind, beside, beyond far_m of the cameras)
    and on the frustum's edges (pixel centres +-0.5 +- 1e-9, z at 1e-3 and far_m)."""
    from mcnd.data.camera import read_camera_file
    from mcnd.eval.recon import load_geometry, sample_surface
    from mcnd.eval.trajectory import read_trajectory

    intr = read_camera_file(tiny_scene / "cam.json").intrinsics
    poses = read_trajectory(tiny_scene / "agent1" / "traj.txt").poses[::6]
    g = load_geometry(tiny_scene / "mesh.ply")
    rng = np.random.default_rng(3)
    lo, hi = g.vertices.min(0), g.vertices.max(0)
    parts = [sample_surface(g, 20000, rng), rng.uniform(lo - 12, hi + 12, (20000, 3))]
    W, H = intr.width, intr.height
    for T in poses[:3]:  # rays through the image border, at the rounding edges
        e = np.array([-0.5, 0.0, W - 1, W - 0.5]) + np.array([[-1e-9], [0.0], [1e-9]])
        uu, vv = np.meshgrid(e.ravel(), np.linspace(-0.5, H - 0.5, 7))
        for z in (1e-3, 1e-3 + 1e-9, 0.5, 9.999999, 10.0, 10.000001):
            for a, b in ((uu, vv), (vv * W / H, uu * H / W)):
                xc = np.stack([(a - intr.cx) / intr.fx * z, (b - intr.cy) / intr.fy * z], -1)
                pc = np.concatenate([xc.reshape(-1, 2), np.full((xc[..., 0].size, 1), z)], 1)
                parts.append(pc @ T[:3, :3].T + T[:3, 3])
    pts = np.concatenate(parts)
    cache: dict[int, np.ndarray] = {}
    got = visible_mask(pts, g, intr, poses, stride=1, depth_cache=cache)
    ref = _visible_mask_reference(pts, g, intr, poses, cache)
    assert 0 < got[:20000].sum() < 20000 and got[20000:40000].sum() > 0
    assert got[40000:].sum() > 0 and not got[40000:].all()
    np.testing.assert_array_equal(got, ref)


def test_cell_grid_skips_only_cubes_outside_the_frustum():
    """_CellGrid.may_see keeps the cube of every point visible_mask's frustum test takes,
    down to points 1e-9 px inside the image border and 1e-9 m inside the z bounds (1 cm
    cubes: a small part of a pixel at 5 m), and skips cubes 3 px outside; a far-flung
    point set gets cubes larger than asked for, not a huge grid."""
    from mcnd.eval.recon import _CellGrid

    intr = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)
    W, H = intr.width, intr.height
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(size=4)
        R = o3d.geometry.get_rotation_matrix_from_quaternion(q / np.linalg.norm(q))
        c = rng.uniform(-1, 1, 3)
        uv, zs = [], []
        for du in (-1e-9, 1e-9, 3.0):  # inside, just outside, 3 px outside each edge
            for z in (1e-3 + 1e-9, 0.5, 5.0, 10.0 - 1e-9):
                t = np.linspace(-0.5, W - 0.5, 9)
                s_ = np.linspace(-0.5, H - 0.5, 9)
                for uu, vv in (
                    (np.full(9, -0.5 - du), s_),
                    (np.full(9, W - 0.5 + du), s_),
                    (t, np.full(9, -0.5 - du)),
                    (t, np.full(9, H - 0.5 + du)),
                ):
                    uv.append(np.stack([uu, vv], 1))
                    zs.append(np.full(9, z))
        uv, z = np.concatenate(uv), np.concatenate(zs)
        pc = np.stack(
            [(uv[:, 0] - intr.cx) / intr.fx * z, (uv[:, 1] - intr.cy) / intr.fy * z, z], 1
        )
        pts = pc @ R.T + c
        cam = (pts - c) @ R
        zc = cam[:, 2]
        pu = np.round(intr.fx * cam[:, 0] / zc + intr.cx)
        pv = np.round(intr.fy * cam[:, 1] / zc + intr.cy)
        taken = (zc > 1e-3) & (zc < 10.0) & (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
        # a grid of one cube per point: [p - 1 mm, p + 1.1 cm]
        may = np.array([_CellGrid.of(p[None], size=0.01).may_see(R, c, intr, 10.0)[0] for p in pts])
        assert taken.sum() > 100 and may[taken].all()
        assert not may[-len(pts) // 3 :][z[-len(pts) // 3 :] > 0.4].any()  # 3 px outside
    far = _CellGrid.of(np.array([[0.0, 0, 0], [1e4, 1e4, 1e4]]), max_cells=1000)
    assert far.n_cells <= 1000 and far.cell.tolist() == [0, far.n_cells - 1]


def test_surface_samples_are_those_of_rng_choice():
    """sample_surface's sorted CDF look-up and take: the former rng.choice(p=area) draw,
    point for point, and the generator left in the same state."""
    from mcnd.eval.recon import sample_surface

    g = _plane(0.0, size=2.0, n=7)
    g.vertices[:, 2] = np.random.default_rng(0).uniform(0, 0.3, len(g.vertices))
    for n in (1, 10, 5000):
        r1, r2 = np.random.default_rng(n), np.random.default_rng(n)
        tri = g.vertices[g.triangles]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        pick = r1.choice(len(tri), size=n, p=area / area.sum())
        u1, u2 = r1.uniform(size=(2, n))
        s = np.sqrt(u1)
        a, b, c = 1 - s, s * (1 - u2), s * u2
        t = tri[pick]
        ref = a[:, None] * t[:, 0] + b[:, None] * t[:, 1] + c[:, None] * t[:, 2]
        np.testing.assert_array_equal(sample_surface(g, n, r2), ref)
        assert r1.random() == r2.random()


def test_mesh_metrics_equal_plain_nearest_neighbour_queries():
    """mesh_metrics queries in leaf order: the same distances as in sampling order."""
    from scipy.spatial import cKDTree

    from mcnd.eval.recon import mesh_metrics

    rng = np.random.default_rng(5)
    a, b = rng.uniform(0, 1, (3000, 3)), rng.uniform(0, 1, (2000, 3)) + [0.02, 0, 0]
    r = mesh_metrics(a, b, points=3000, culled="none", cameras=0)
    d_acc, d_comp = cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]
    assert r.accuracy_cm == float(d_acc.mean() * 100)
    assert r.completion_cm == float(d_comp.mean() * 100)
    assert r.completion_ratio_pct == float(np.mean(d_comp < 0.05) * 100)


def test_synth_gt_mesh_culled_by_its_cameras(tiny_scene):
    from mcnd.data.camera import read_camera_file
    from mcnd.eval.trajectory import read_trajectory

    intr = read_camera_file(tiny_scene / "cam.json").intrinsics
    poses = [
        T for a in ("agent1", "agent2") for T in read_trajectory(tiny_scene / a / "traj.txt").poses
    ]
    m = tiny_scene / "mesh.ply"
    r = evaluate_mesh(m, m, points=200_000, cameras=(intr, poses))
    # all 200k points lie on the seen part (a part of the room, not all of it), so the
    # sampling floor is that of 200k points there: about 0.5-0.7 cm, not the 1.3-1.6 cm of
    # 200k points on the whole room culled afterwards
    assert 2 < r.gt_seen_pct < 90 and r.gt_points == r.rec_points == 200_000
    assert r.accuracy_cm < 0.9 and r.completion_cm < 0.9 and r.completion_ratio_pct > 99.5


def test_cli_mesh(tmp_path, tiny_scene, capsys):
    from cli.main import main

    _save(tmp_path / "a.ply", _plane(0.03))
    _save(tmp_path / "b.ply", _plane(0.0))
    out = tmp_path / "m.json"
    args = ["eval", "mesh", str(tmp_path / "a.ply"), str(tmp_path / "b.ply")]
    assert main([*args, "--points", "20000", "--json", str(out)]) == 0
    assert "Accuracy" in capsys.readouterr().out
    assert json.loads(out.read_text())["accuracy_cm"] == pytest.approx(3.0, abs=0.2)
    cams = ["--cams", str(tiny_scene / "cam.json"), "--traj"]
    t1, t2 = (str(tiny_scene / a / "traj.txt") for a in ("agent1", "agent2"))
    m = str(tiny_scene / "mesh.ply")
    assert main(["eval", "mesh", m, m, *cams, t1, t2, "--points", "5000", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["culled"] == "both" and d["cameras"] == 12  # 2 x 30 poses, every 5th
    assert main([*args, "--cams", str(tiny_scene / "cam.json")]) == 2
    assert "--traj" in capsys.readouterr().err
    assert main(["eval", "mesh", str(tmp_path / "nope.ply"), str(tmp_path / "b.ply")]) == 2
    assert "nope.ply" in capsys.readouterr().err
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    assert main(["eval", "mesh", str(tmp_path / "empty.ply"), str(tmp_path / "b.ply")]) == 2
    assert "empty.ply" in capsys.readouterr().err


# --------------------------------------------------------------------------- render


def _image(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(30, 220, (h, w, 3)).astype(np.uint8)


def test_psnr_ssim_known_values():
    a = _image(0)
    assert psnr(a, a) == float("inf") and ssim(a, a) == pytest.approx(1.0)
    b = a + 10  # no overflow: a <= 220
    assert psnr(a, b) == pytest.approx(20 * np.log10(255 / 10))
    rng = np.random.default_rng(1)
    noisy = [np.clip(a + rng.normal(0, s, a.shape), 0, 255).astype(np.uint8) for s in (5, 20, 60)]
    vals = [ssim(a, x) for x in noisy]
    assert 1 > vals[0] > vals[1] > vals[2] > 0
    assert psnr(a, noisy[0]) == pytest.approx(20 * np.log10(255 / 5), abs=0.3)


def _write_replica(root, rgbs, depths, scale=6553.5):
    (root / "results").mkdir(parents=True)
    for i, (c, d) in enumerate(zip(rgbs, depths, strict=True)):
        cv2.imwrite(str(root / "results" / f"frame{i:06d}.png"), c[:, :, ::-1])
        cv2.imwrite(
            str(root / "results" / f"depth{i:06d}.png"), np.round(d * scale).astype(np.uint16)
        )


def test_render_folders_known_values(tmp_path):
    rgbs = [_image(i) for i in range(3)]
    depths = [np.full((48, 64), 1.5 + 0.1 * i, np.float32) for i in range(3)]
    depths[0][:10] = 0  # invalid GT pixels do not count
    _write_replica(tmp_path / "gt", rgbs, depths)
    same = evaluate_render(tmp_path / "gt", tmp_path / "gt")
    assert same.psnr_db == float("inf") and same.ssim == pytest.approx(1.0)
    assert same.depth_l1_cm == 0.0 and same.rgb_frames == 3 and same.depth_frames == 3
    # flat folder prediction: +10 grey levels, +5 cm depth, depth in mm (cam.json scale 1000)
    pred = tmp_path / "pred"
    pred.mkdir()
    (pred / "cam.json").write_text(
        json.dumps(dict(width=64, height=48, fx=50, fy=50, cx=31.5, cy=23.5, depth_scale=1000))
    )
    for i in range(3):
        cv2.imwrite(str(pred / f"frame{i:06d}.png"), (rgbs[i] + 10)[:, :, ::-1])
        cv2.imwrite(
            str(pred / f"depth{i:06d}.png"), np.round((depths[i] + 0.05) * 1000).astype(np.uint16)
        )
    r = evaluate_render(pred, tmp_path / "gt")
    assert r.psnr_db == pytest.approx(20 * np.log10(255 / 10))
    assert r.depth_l1_cm == pytest.approx(5.0, abs=0.01)
    # rgb/ + depth/ subfolders, depth as float metres in .npy
    sub = tmp_path / "sub"
    (sub / "rgb").mkdir(parents=True)
    (sub / "depth").mkdir()
    for i in range(2):
        cv2.imwrite(str(sub / "rgb" / f"frame{i:06d}.jpg"), rgbs[i][:, :, ::-1])
        np.save(sub / "depth" / f"depth{i:06d}.npy", depths[i] - 0.02)
    r3 = evaluate_render(sub, tmp_path / "gt")
    assert r3.rgb_frames == 2 and r3.depth_frames == 2
    assert r3.depth_l1_cm == pytest.approx(2.0, abs=0.01)
    assert 10 < r3.psnr_db < 40  # jpg (of per-pixel noise) against png
    # --pred-depth-scale overrides the folder's camera file: mm read as Replica units
    r2 = evaluate_render(pred, tmp_path / "gt", pred_depth_scale=6553.5)
    assert r2.depth_l1_cm > 50


def test_cli_render(tmp_path, capsys):
    from cli.main import main

    rgbs = [_image(i) for i in range(2)]
    depths = [np.full((48, 64), 2.0, np.float32)] * 2
    _write_replica(tmp_path / "gt", rgbs, depths)
    out = tmp_path / "r.json"
    assert (
        main(["eval", "render", str(tmp_path / "gt"), str(tmp_path / "gt"), "--json", str(out)])
        == 0
    )
    assert "inf" in capsys.readouterr().out
    d = json.loads(out.read_text())
    assert d["psnr_db"] is None and d["psnr_inf"] and d["ssim"] == pytest.approx(1.0)
    other = tmp_path / "other"
    other.mkdir()
    cv2.imwrite(str(other / "x.png"), rgbs[0])
    assert main(["eval", "render", str(other), str(tmp_path / "gt")]) == 2
    assert "no file names in common" in capsys.readouterr().err
    small = tmp_path / "small"
    _write_replica(small, [c[:20] for c in rgbs], [x[:20] for x in depths])
    assert main(["eval", "render", str(small), str(tmp_path / "gt")]) == 2
    assert "differs" in capsys.readouterr().err
    (tmp_path / "gt" / "results" / "frame000001.png").write_bytes(b"not a png")
    assert main(["eval", "render", str(tmp_path / "gt"), str(tmp_path / "gt")]) == 2
    assert "frame000001.png" in capsys.readouterr().err
    with pytest.raises(InputError):
        evaluate_render(tmp_path / "missing", tmp_path / "gt")
