"""Start-up costs of the mcnd commands stay out of the way."""

import subprocess
import sys


def test_mcnd_loads_open3d_without_its_ml_and_visualization_packages():
    """cli.main.main and the synth render workers call skip_open3d_ml first."""
    code = (
        "import sys\n"
        "from mcnd.o3d import skip_open3d_ml\n"
        "skip_open3d_ml()\n"
        "import open3d as o3d\n"
        "m = o3d.geometry.TriangleMesh.create_box()\n"
        "s = o3d.t.geometry.RaycastingScene()\n"
        "s.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))\n"
        "assert len(m.triangles) == 12\n"
        "assert 'sklearn' not in sys.modules and 'pandas' not in sys.modules\n"
        "assert 'dash' not in sys.modules and 'plotly' not in sys.modules\n"
        "import os, tempfile\n"
        "p = os.path.join(tempfile.mkdtemp(), 'box.ply')\n"
        "assert o3d.io.write_triangle_mesh(p, m)\n"
        "assert len(o3d.io.read_triangle_mesh(p).triangles) == 12\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
