"""The overlap detector ranks candidates: mutual NN, temporal support, self-similarity."""

import numpy as np

from mcnd.collab.overlap import OverlapParams, find_candidates, self_baseline


def noisy(rng, base, scale):
    v = base.astype(np.float64) - 128 + rng.normal(0, scale, base.shape)
    return np.clip(np.rint(v) + 128, 0, 255).astype(np.uint8)


def descriptors(rng, n):
    return rng.integers(0, 256, (n, 512)).astype(np.uint8)


def test_an_overlapping_run_is_found_and_an_isolated_lookalike_is_not():
    rng = np.random.default_rng(0)
    own = descriptors(rng, 12)
    peer = descriptors(rng, 12)
    # own 4..7 saw what the peer saw at 6..9 (noisy copies)
    for i, j in zip(range(4, 8), range(6, 10), strict=True):
        peer[j] = noisy(rng, own[i], 30)
    # own 10 has a single lookalike at peer 1: no temporal support
    peer[1] = noisy(rng, own[10], 30)
    ids = np.arange(12) + 100
    # random descriptors still have mutual nearest neighbours, at a relative score near 0
    c0 = find_candidates(ids, own, ids, peer, OverlapParams(window=2, min_support=1))
    assert max(x.rel for x in c0 if x.rel < 0.5) < 0.1
    c = find_candidates(ids, own, ids, peer, OverlapParams(window=2, min_support=2, min_rel=0.1))
    pairs = {(x.my_kf, x.peer_kf) for x in c}
    assert pairs == {(104, 106), (105, 107), (106, 108), (107, 109)}
    assert all(x.support >= 2 and x.rel > 0 for x in c)
    # without the temporal requirement the lone lookalike becomes a candidate too
    c1 = find_candidates(ids, own, ids, peer, OverlapParams(window=2, min_support=1, min_rel=0.1))
    assert (110, 101) in {(x.my_kf, x.peer_kf) for x in c1}


def test_candidates_are_ranked_by_relative_similarity():
    rng = np.random.default_rng(1)
    own = descriptors(rng, 6)
    peer = descriptors(rng, 6)
    for i in range(6):
        peer[i] = noisy(rng, own[i], 10 + 20 * i)  # closer copies first
    c = find_candidates(np.arange(6), own, np.arange(6), peer, OverlapParams(min_support=1))
    assert [x.my_kf for x in c][:3] == [0, 1, 2]
    assert c == sorted(c, key=lambda x: -x.rel)


def test_self_similarity_baseline_lowers_a_uniformly_alike_agent():
    rng = np.random.default_rng(2)
    base = descriptors(rng, 1)[0]
    alike = np.stack([noisy(rng, base, 40) for _ in range(5)])  # an agent in a bland corridor
    varied = descriptors(rng, 5)
    assert self_baseline(alike).min() > self_baseline(varied).max()
    assert self_baseline(alike[:1]).tolist() == [0.0]


def test_empty_sides_give_nothing():
    e = np.zeros((0, 512), np.uint8)
    assert find_candidates(np.zeros(0), e, np.arange(1), np.ones((1, 512), np.uint8),
                           OverlapParams()) == []  # fmt: skip
