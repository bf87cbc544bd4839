"""mcnd synth's test-sequence options: texture contrast, strong noise, a blank stretch,
a stretch without depth, and a cut."""

from __future__ import annotations

import numpy as np
import pytest

from mcnd.data import open_sequence
from mcnd.data.synth import SynthSpec, blank_texture, generate, strong_noise
from mcnd.errors import InputError

SMALL = dict(agents=1, frames=12, width=48, height=36, seed=1)


def _frames(tmp_path, name, **kw):
    generate(tmp_path / name, SynthSpec(**SMALL, **kw))
    seq = open_sequence(tmp_path / name / "agent1")
    return [seq.frame(i) for i in range(len(seq))]


def test_perturbations_change_only_their_stretch(tmp_path):
    base = _frames(tmp_path, "base")
    pert = _frames(tmp_path, "pert", blank=(2, 4), zero_depth=(5, 7))
    cut = _frames(tmp_path, "cut", cut=(3, 8))
    for i in (0, 1, 4, 7, 11):
        np.testing.assert_array_equal(pert[i].rgb, base[i].rgb)
        np.testing.assert_array_equal(pert[i].depth, base[i].depth)
    for i in (2, 3):  # texture gone, geometry kept
        g = pert[i].rgb.astype(float)
        assert (
            np.abs(np.diff(g, axis=1)).mean()
            < 0.5 * np.abs(np.diff(base[i].rgb.astype(float), axis=1)).mean()
        )
        np.testing.assert_array_equal(pert[i].depth, base[i].depth)
    for i in (5, 6):
        assert not pert[i].depth.any()
        np.testing.assert_array_equal(pert[i].rgb, base[i].rgb)
    # the cut removes frames 3..7: the camera jumps from frame 2 to frame 8
    assert len(cut) == 7
    np.testing.assert_allclose(cut[3].pose, base[8].pose)
    np.testing.assert_array_equal(cut[2].rgb, base[2].rgb)


def test_texture_contrast_and_strong_noise(tmp_path):
    rich = _frames(tmp_path, "rich")[0].rgb.astype(float)
    weak = _frames(tmp_path, "weak", texture=0.2)[0].rgb.astype(float)
    assert weak.std() < rich.std()
    rng = np.random.default_rng(0)
    depth = np.full((36, 48), 2.0, np.float32)
    rgb = np.full((36, 48, 3), 128, np.uint8)
    _, zn = strong_noise(rgb, depth, rng)
    ok = zn > 0
    assert 0.5 < ok.mean() < 0.99  # holes
    assert np.std(zn[ok] - 2.0) > 2.5 * (0.0012 + 0.0019 * 1.6**2)  # 3x kinect's sigma
    flat = blank_texture(rich.astype(np.uint8))
    assert flat.shape == rich.shape and flat.dtype == np.uint8


@pytest.mark.parametrize(
    "kw, name",
    [({"texture": -1.0}, "--texture"), ({"blank": (5, 20)}, "--blank"), ({"cut": (0, 4)}, "--cut")],
)
def test_bad_perturbation_is_a_clear_error(kw, name):
    with pytest.raises(InputError) as e:
        SynthSpec(**SMALL, **kw).validate()
    assert name in str(e.value)
