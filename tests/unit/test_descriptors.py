import cv2
import numpy as np
import pytest

from mcnd.collab.descriptors import (
    VladDescriptor,
    default_model,
    describe,
    procedural_textures,
    similarity,
    similarity_matrix,
)
from protocol import decode, encode
from protocol.messages import MAX_DESCRIPTOR_BYTES, KeyframeDescriptors


def _warp(img, rng):
    """Another view of the same place: small rotation, zoom, shift, exposure and noise."""
    h, w = img.shape[:2]
    M = cv2.getRotationMatrix2D(
        (w / 2 + rng.uniform(-0.1, 0.1) * w, h / 2 + rng.uniform(-0.1, 0.1) * h),
        rng.uniform(-6, 6),
        rng.uniform(1.05, 1.15),
    )
    out = cv2.warpAffine(img, M, (w, h), borderMode=cv2.BORDER_REFLECT)
    out = out.astype(np.float32) * rng.uniform(0.85, 1.1) + rng.normal(0, 3, out.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


def _recall(model, db, queries):
    D = np.array([model.describe(x) for x in db])
    Q = np.array([model.describe(x) for x in queries])
    S = similarity_matrix(Q, D)
    same = np.diag(S)
    diff = S[~np.eye(len(S), dtype=bool)]
    return float(np.mean(S.argmax(1) == np.arange(len(S)))), float(same.mean()), float(diff.mean())


def test_descriptor_is_compact_deterministic_and_named():
    m = default_model()
    img = procedural_textures(1, seed=5, height=240, width=320)[0]
    d = describe(img)
    assert d.dtype == np.uint8 and d.shape == (m.dim,) and d.nbytes <= MAX_DESCRIPTOR_BYTES
    np.testing.assert_array_equal(d, m.describe(img.copy()))
    assert VladDescriptor().name == m.name and m.name.startswith("vlad16x32-")
    assert VladDescriptor(seed=1).name != m.name  # another codebook, another name
    assert similarity(d, d) == pytest.approx(1.0, abs=1e-6)


def test_flat_and_odd_sized_images_do_not_break():
    flat = np.full((100, 77, 3), 128, np.uint8)
    d = describe(flat)
    assert d.shape == (default_model().dim,) and np.isfinite(similarity(d, d))
    with pytest.raises(ValueError):
        describe(np.zeros((4, 4, 3), np.uint8))


def test_same_place_scores_higher_than_other_places():
    rng = np.random.default_rng(0)
    places = procedural_textures(20, seed=123, height=240, width=320)
    views = [_warp(p, rng) for p in places]
    recall, same, diff = _recall(default_model(), places, views)
    assert recall >= 0.9
    assert same > diff + 0.2


def test_synthetic_scene_retrieval():
    synth = pytest.importorskip("mcnd.data.synth")
    spec = synth.SynthSpec(scene="apartment", width=160, height=120, seed=0)
    scene = synth.build_scene(spec)
    intr = spec.intrinsics()
    rng = np.random.default_rng(0)
    n = 16
    pos, yaw, pitch = scene.tour.at(np.linspace(0, scene.tour.length, n, endpoint=False))
    yaw = yaw + rng.uniform(-np.pi, np.pi, n)
    db, queries = [], []
    for i in range(n):
        db.append(synth.render(scene, intr, synth.look_pose(pos[i], yaw[i], pitch[i]))[0])
        off = np.r_[rng.normal(size=2), 0.0]
        off *= 0.15 / np.linalg.norm(off)
        turn = np.deg2rad(rng.uniform(-12, 12))
        queries.append(
            synth.render(scene, intr, synth.look_pose(pos[i] + off, yaw[i] + turn, pitch[i]))[0]
        )
    recall, same, diff = _recall(default_model(), db, queries)
    # chance is 1/16; VLAD gets 1.0 here, a 16x12 colour thumbnail 0.875
    assert recall >= 0.8
    assert same > diff


def test_descriptors_travel_in_a_keyframe_message():
    imgs = procedural_textures(3, seed=9)
    d = np.stack([describe(x) for x in imgs])
    msg = KeyframeDescriptors(
        kf_ids=np.arange(3, dtype=np.int64),
        frame_indices=np.arange(3, dtype=np.int64),
        timestamps=np.zeros(3),
        descriptors=d,
        poses=np.tile(np.eye(4), (3, 1, 1)),
        method=default_model().name,
    )
    data = encode(msg, 1, 1)
    np.testing.assert_array_equal(decode(data).msg.descriptors, d)
    assert len(data) < 3 * (MAX_DESCRIPTOR_BYTES + 300)


def test_model_cache_gives_the_built_model_bit_for_bit(tmp_path, monkeypatch):
    """The first process builds and stores the model; the next loads the same arrays
    (no training); other parameters are another entry; a corrupt cache file is rebuilt;
    cache=False never touches it."""
    import mcnd.collab.descriptors as dm

    monkeypatch.setenv("MCND_CACHE", str(tmp_path / "cache"))
    img = procedural_textures(1, 5)[0]
    small = {"words": 8, "pca_dim": 13, "n_textures": 8}
    built = VladDescriptor(**small)
    files = list((tmp_path / "cache" / "descriptors").glob("vlad_*.npz"))
    assert len(files) == 1
    fresh = VladDescriptor(**small, cache=False)
    assert fresh.name == built.name
    assert len(list(files[0].parent.iterdir())) == 1

    trained = []
    real = dm.procedural_textures
    monkeypatch.setattr(dm, "procedural_textures", lambda *a: trained.append(a) or real(*a))
    loaded = VladDescriptor(**small)
    assert not trained  # loaded, not trained
    for a in ("mean", "basis", "codebook"):
        assert np.array_equal(getattr(loaded, a), getattr(fresh, a))
    assert loaded.name == fresh.name
    assert np.array_equal(loaded.describe(img), fresh.describe(img))
    VladDescriptor(**{**small, "n_textures": 9})  # other parameters: trained and stored
    assert len(trained) == 1 and len(list(files[0].parent.glob("vlad_*.npz"))) == 2
    files[0].write_bytes(b"not a zip file")
    again = VladDescriptor(**small)
    assert len(trained) == 2 and again.name == built.name
    with np.load(files[0]) as z:
        assert z["codebook"].shape == (8, 16)  # rewritten
