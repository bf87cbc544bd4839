"""A test's check in a fresh Python process: what the process's heap or allocator state
decides (resident pages, huge-page marks, malloc arenas) is not left to earlier tests."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run_fresh(script: str, *args: str) -> subprocess.CompletedProcess:
    """`python -c script args` from the repository root, with the repository and this
    folder (the test modules, their helpers) importable; its stdout and stderr as text."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(Path(__file__).parent)])}
    cmd = [sys.executable, "-c", script, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
