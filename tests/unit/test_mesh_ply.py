"""Mesh.write_ply: open3d reads back what we write, and an empty mesh is still a file."""

import numpy as np
import open3d as o3d

from mcnd.mesh.extract import Mesh


def test_write_ply_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.uniform(-2, 2, (7, 3))
    f = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6]], np.int32)
    c = rng.uniform(0, 1, (7, 3))
    Mesh(v, f, c).write_ply(tmp_path / "m.ply")
    m = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    np.testing.assert_allclose(np.asarray(m.vertices), v, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m.triangles), f)
    np.testing.assert_allclose(np.asarray(m.vertex_colors), c, atol=0.5 / 255 + 1e-9)


def test_write_ply_empty_mesh_is_a_valid_file(tmp_path):
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3)))
    path = tmp_path / "e.ply"
    empty.write_ply(path)
    assert path.is_file()
    assert b"element vertex 0" in path.read_bytes()
    m = o3d.io.read_triangle_mesh(str(path))
    assert len(m.vertices) == 0 and len(m.triangles) == 0


def test_eval_of_an_empty_mesh_is_one_line_exit_2(tmp_path, capfd):
    from cli.main import main

    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3)))
    empty.write_ply(tmp_path / "e.ply")
    Mesh(np.eye(3), np.array([[0, 1, 2]], np.int32), np.ones((3, 3))).write_ply(tmp_path / "g.ply")
    assert main(["eval", "mesh", str(tmp_path / "e.ply"), str(tmp_path / "g.ply")]) == 2
    cap = capfd.readouterr()  # fd level: open3d prints its own warnings to stdout
    err = cap.err.strip()
    assert cap.out.strip() == "", cap.out
    assert "e.ply" in err and "no vertices" in err and len(err.splitlines()) == 1, err
