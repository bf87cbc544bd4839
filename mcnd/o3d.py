"""Loading open3d for what mcnd uses of it (geometry, io, ray casting, ICP)."""

from __future__ import annotations

import sys
import types


def skip_open3d_ml() -> None:
    """Keep `import open3d` from importing open3d.ml, whose datasets pull in scikit-learn,
    pandas and scipy.stats (1.3 s CPU, 3 s wall on a loaded machine, in every process that
    reads a mesh or ray-casts); mcnd uses none of open3d.ml. A no-op once open3d is loaded."""
    if "open3d" not in sys.modules:
        sys.modules.setdefault("open3d.ml", types.ModuleType("open3d.ml"))
