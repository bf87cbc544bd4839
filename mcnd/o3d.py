"""Loading open3d for what mcnd uses of it (geometry, io, ray casting, ICP)."""

from __future__ import annotations

import sys
import types


def skip_open3d_ml() -> None:
    """Keep `import open3d` from importing open3d.ml, whose datasets pull in scikit-learn,
    pandas and scipy.stats (1.3 s CPU, 3 s wall on a loaded machine, in every process that
    reads a mesh or ray-casts), and open3d.visualization, whose plotly viewer pulls in dash
    and plotly (0.6 s wall on a quiet machine); mcnd uses neither. A no-op once open3d is
    loaded."""
    if "open3d" not in sys.modules:
        for name in ("open3d.ml", "open3d.visualization"):
            sys.modules.setdefault(name, types.ModuleType(name))
