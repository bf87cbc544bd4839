"""Session-wide fixtures: small synthetic multi-agent scenes with ground truth.

`tiny_scene` is the cheap default (2 agents x 30 frames, 160x120, noise
none, overlap 0.3, seed 0): a folder with agent1/, agent2/ (Replica
layout), mesh.ply and cam.json. `synth_scene(**spec)` generates (once per
session per spec) any other SynthSpec; keep those small too.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

# tests/unit's layout writers (data_fixtures) serve the e2e tests too, whichever runs first
sys.path.insert(0, str(Path(__file__).parent / "unit"))

TINY_SPEC = dict(agents=2, frames=30, width=160, height=120, noise="none", overlap=0.3, seed=0)


@pytest.fixture(scope="session")
def synth_scene(tmp_path_factory):
    """Factory: synth_scene(**SynthSpec fields) -> folder, generated once per session per spec."""
    from mcnd.data.synth import SynthSpec, generate

    cache: dict[tuple, Path] = {}

    def make(**kw) -> Path:
        spec = SynthSpec(**{**TINY_SPEC, **kw})
        key = tuple(sorted(vars(spec).items()))
        if key not in cache:
            out = tmp_path_factory.mktemp(f"synth_{spec.scene}_{spec.agents}x{spec.frames}")
            generate(out, spec)
            cache[key] = out
        return cache[key]

    return make


@pytest.fixture(scope="session")
def tiny_scene(synth_scene) -> Path:
    """2 agents x 30 frames, 160x120, room, noise none, overlap 0.3, seed 0."""
    return synth_scene()


@pytest.fixture(scope="session")
def tiny_spec():
    """The SynthSpec of tiny_scene."""
    from mcnd.data.synth import SynthSpec

    return SynthSpec(**TINY_SPEC)


@pytest.fixture
def one_thread():
    """torch on one thread for the test (mapping timings and results do not depend on it)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
