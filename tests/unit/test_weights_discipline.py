"""Bandwidth discipline of the weight exchange: rows that carry the overlap go at the finer
change threshold, the rest waits; coarse first snapshots; pulls back off once fields agree."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mcnd.collab.fusion import PullSchedule, WeightsBudget, budgeted_reply
from mcnd.collab.region import field_rows
from mcnd.field.hybrid import SubmapChain
from protocol import decode, encode
from protocol.deltas import DeltaEncoder, WeightsState, apply, full_snapshot
from protocol.messages import WeightsDelta, WeightsFull


def _chain() -> SubmapChain:
    from test_collab_fusion import _tiny_chain

    return _tiny_chain(0, log2_size=14, color_log2_size=12)


def _rows_with_grad(chain: SubmapChain, x: torch.Tensor) -> dict[str, np.ndarray]:
    """state() name -> (n_rows,) bool: rows whose gradient at points x is non-zero."""
    chain.zero_grad(set_to_none=True)
    out = chain.query(x)
    (out.sdf.sum() + out.rgb.sum()).backward()
    rows = {}
    for name, p in chain.fields[0].named_parameters():
        g = p.grad.detach().numpy()
        rows[f"submap0.{name}"] = (
            np.abs(g.reshape(-1, g.shape[-1] if g.ndim >= 2 else 1)).max(1) > 0
        )
    return rows


def test_field_rows_hold_every_row_the_region_interpolates_and_few_others():
    chain = _chain()
    centres = np.array([[0.55, -0.25, 0.05], [0.65, -0.25, 0.05], [0.65, -0.15, 0.05]])
    voxel, band = 0.1, 0.05
    rows = field_rows(chain, centres, voxel, band)
    tables = [n for n in rows if n.endswith(".table")]
    planes = [n for n in rows if ".tri_" in n]
    assert len(tables) == 2 and len(planes) == 6
    # points anywhere in the region (voxels grown by the band) touch only selected rows
    rng = np.random.default_rng(0)
    half = voxel / 2 + band
    pts = centres[rng.integers(0, 3, 4000)] + rng.uniform(-half, half, (4000, 3))
    used = _rows_with_grad(chain, torch.as_tensor(pts, dtype=torch.float32))
    for n in tables + planes:
        assert used[n].any()
        assert not (used[n] & ~rows[n]).any(), n  # nothing the region uses is left out
    # far from the region: most rows those points use are not selected
    far = rng.uniform([-1.4, 0.5, 0.2], [-0.5, 1.4, 0.9], (4000, 3))
    used_far = _rows_with_grad(chain, torch.as_tensor(far, dtype=torch.float32))
    n = "submap0.grid_geo.table"
    assert (used_far[n] & rows[n]).sum() < 0.2 * used_far[n].sum()
    assert rows[n].mean() < 0.2
    # names and sizes match the state the encoder sees
    st = chain.state()
    for n, m in rows.items():
        assert m.size == st[n].size // st[n].shape[-1]


def _weights(rng):
    return {
        "table": rng.normal(0, 0.2, (2048, 2)).astype(np.float32),
        "mlp": rng.normal(0, 0.3, (16, 16)).astype(np.float32),
    }


def test_focus_rows_go_at_the_fine_threshold_the_others_wait():
    rng = np.random.default_rng(1)
    w = _weights(rng)
    enc = DeltaEncoder(skip_below=0.01, outside_below=0.05)
    held = apply(None, decode(encode(enc.encode(w, 1, since=0), 1, 1)).msg)
    focus = {"table": np.zeros(2048, bool)}
    focus["table"][:100] = True
    w["table"][:50] += 0.02  # focus, changed enough
    w["table"][50:100] += 0.005  # focus, too little
    w["table"][100:150] += 0.02  # outside: waits
    w["table"][150:160] += 0.1  # outside, changed a lot: goes
    w["mlp"] += 0.02  # not spatial: the fine threshold
    msg = enc.encode(w, 2, since=1, focus=focus)
    by = {e.name: e for e in msg.entries}
    np.testing.assert_array_equal(
        by["table"].selected_rows(), np.r_[np.arange(50), np.arange(150, 160)]
    )
    assert by["mlp"].rows_kind == "all"
    held = apply(held, decode(encode(msg, 1, 2)).msg)
    err = np.abs(held.tensors["table"] - w["table"]).max(1)
    sent = np.r_[np.arange(50), np.arange(150, 160)]
    scale = np.abs(by["table"].scales).max()
    assert err[sent].max() <= scale / 254 + 1e-7  # sent rows: within int8 quantisation
    assert err[100:150].max() == pytest.approx(0.02, abs=1e-6)  # waiting, not lost
    assert np.abs(held.tensors["mlp"] - w["mlp"]).max() <= by["mlp"].scales.max() / 254 + 1e-7
    for k in w:  # the sender's mirror is what the peer holds
        np.testing.assert_array_equal(held.tensors[k], enc.mirror().tensors[k])
    # without focus (SLAM over) the waiting rows go too
    msg = enc.encode(w, 3, since=2)
    rows = {e.name: e for e in msg.entries}["table"].selected_rows()
    assert set(range(100, 150)) <= set(rows.tolist())
    assert not set(range(50, 100)) & set(rows.tolist())


def test_coarse_first_snapshot_is_small_and_is_what_the_mirror_holds():
    rng = np.random.default_rng(2)
    table = rng.uniform(-1e-4, 1e-4, (8, 4096, 2)).astype(np.float32)  # untouched init
    trained = rng.random((8, 4096)) < 0.5
    table[trained] = rng.normal(0, 0.25, (int(trained.sum()), 2)).astype(np.float32)
    w = {"table": table, "mlp": rng.normal(0, 0.3, (16, 16)).astype(np.float32)}
    step = 2.0**-7
    enc = DeltaEncoder(skip_below=0.01, full_step=step)
    msg = enc.encode(w, 4, since=0)
    assert isinstance(msg, WeightsFull) and msg.tensors["table"].dtype == np.float16
    assert msg.tensors["mlp"].dtype == np.float32  # small tensors stay exact
    wire = len(encode(msg, 1, 1))
    exact = len(encode(full_snapshot(w, 4), 1, 1))
    assert wire < 0.25 * exact
    got = apply(None, decode(encode(msg, 1, 1)).msg)
    np.testing.assert_array_equal(got.tensors["table"], enc.mirror().tensors["table"])
    err = np.abs(got.tensors["table"] - table).max(-1)
    small = np.abs(table).max(-1) <= 0.01
    assert (got.tensors["table"][small] == 0).all() and err[small].max() <= 0.01
    assert err[~small].max() <= step / 2 + 1e-6
    np.testing.assert_array_equal(got.tensors["mlp"], w["mlp"])


def test_always_full_sends_exact_float32_snapshots():
    rng = np.random.default_rng(3)
    w = _weights(rng)
    enc = DeltaEncoder(always_full=True, full_step=2.0**-7)
    assert isinstance(enc.encode(w, 1, since=0), WeightsFull)
    w["table"][0] += 1.0
    msg = enc.encode(w, 2, since=1)
    assert isinstance(msg, WeightsFull) and msg.tensors["table"].dtype == np.float32
    np.testing.assert_array_equal(msg.tensors["table"], w["table"])
    m = enc.encode(w, 2, since=2)
    assert isinstance(m, WeightsDelta) and m.entries == []  # nothing new


def test_pull_schedule_backs_off_once_the_fields_agree():
    s = PullSchedule(3.0, 12.0, agree_cm=0.6, small_bytes=4096, factor=2.0)
    assert s.next(600_000, None) == 3.0  # first snapshot, no round yet
    assert s.next(50_000, 1.2) == 3.0  # disagree and the peer moves
    assert s.next(50_000, 0.4) == 6.0  # agree
    assert s.next(50_000, 0.5) == 12.0
    assert s.next(50_000, 0.5) == 12.0  # capped
    assert s.next(200, 0.9) == 12.0  # disagree but nothing arrives: no hurry
    assert s.next(80_000, 0.9) == 3.0  # disagree, the peer's field moves again
    assert s.next(100, 0.3) == 6.0
    assert s.next(100, 0.3, final=True) == 3.0  # own SLAM over: fetch the last map


def _trained_weights(rng) -> dict[str, np.ndarray]:
    """A field-like state: a hash table half trained (the rest at init scale), an MLP."""
    table = rng.uniform(-1e-4, 1e-4, (8, 4096, 2)).astype(np.float32)
    trained = rng.random((8, 4096)) < 0.5
    table[trained] = rng.normal(0, 0.25, (int(trained.sum()), 2)).astype(np.float32)
    return {"table": table, "mlp": rng.normal(0, 0.3, (16, 16)).astype(np.float32)}


def _reply(enc, budget, w, version, held, focus, final):
    """One query answered under the budget, as the daemon does; the peer's new state."""
    out = budgeted_reply(
        enc, budget, w, version, held.version if held else 0, focus, final,
        lambda m: encode(m, 1, version),
    )  # fmt: skip
    return held if out is None else apply(held, decode(out[1]).msg)


def test_a_delta_waits_while_the_overlap_rows_did_not_move():
    rng = np.random.default_rng(4)
    w = _trained_weights(rng)
    enc = DeltaEncoder(skip_below=0.01, outside_below=0.5, full_step=2.0**-7)
    budget = WeightsBudget(0, min_overlap_change=0.05)
    focus = {"table": np.zeros(8 * 4096, bool)}
    focus["table"][:4096] = True  # the overlap: level 0
    held = _reply(enc, budget, w, 1, None, focus, False)  # the first snapshot goes
    assert held is not None and held.version == 1
    w["table"][1] += 0.2  # a new surface, outside the overlap
    w["table"][0, :40] += 0.02  # the overlap barely moved (0.4 % of its norm)
    held2 = _reply(enc, budget, w, 2, held, focus, False)
    assert held2 is held and budget.held_back == {"still": 1}  # no new version sent
    assert enc.mirror().version == 1  # the encoder still knows what the peer holds
    w["table"][0] *= 1.2  # the overlap moved (20 %): a round would change something
    held = _reply(enc, budget, w, 3, held, focus, False)
    assert held.version == 3
    np.testing.assert_allclose(held.tensors["table"][0], w["table"][0], atol=0.01)
    # the outside change waited in the residual, not lost: it goes once SLAM is over
    assert np.abs(held.tensors["table"][1] - w["table"][1]).max() > 0.1
    held = _reply(enc, budget, w, 3, held, None, True)
    held = _reply(enc, budget, w, 4, held, None, True)
    np.testing.assert_allclose(held.tensors["table"], w["table"], atol=0.01)


def test_the_weights_budget_is_held_and_the_final_map_still_arrives():
    rng = np.random.default_rng(5)
    w = _trained_weights(rng)
    mk = lambda: DeltaEncoder(skip_below=0.01, full_step=2.0**-7)  # noqa: E731
    full = len(encode(mk().encode(w, 1, since=0), 1, 1))
    # room for one full snapshot, not two: nothing goes while SLAM runs (the final map
    # needs the reserve), the last field goes at the end
    enc, budget = mk(), WeightsBudget(int(1.6 * full))
    held = None
    for v in range(1, 4):
        w["table"][v] += 0.3
        held = _reply(enc, budget, w, v, held, None, False)
        assert held is None
    assert budget.held_back == {"budget": 3} and budget.held_back_bytes >= 3 * full
    held = _reply(enc, budget, w, 4, held, None, True)
    assert held.version == 4 and budget.spent <= budget.budget_bytes
    np.testing.assert_allclose(held.tensors["table"], w["table"], atol=2.0**-8 + 0.01)
    # room for two: the first goes at once, the final map later as a delta or a snapshot
    enc, budget = mk(), WeightsBudget(int(2.6 * full))
    held = _reply(enc, budget, w, 5, None, None, False)
    assert held.version == 5
    w["table"][5] += 0.3
    held = _reply(enc, budget, w, 6, held, None, True)
    assert held.version == 6 and budget.spent <= budget.budget_bytes
    # too tight for the snapshot at its step: a coarser one that fits, never more bytes
    enc, budget = mk(), WeightsBudget(int(0.9 * full))
    held = _reply(enc, budget, w, 7, None, None, True)
    assert budget.spent <= budget.budget_bytes
    assert held is not None and held.version == 7
    assert np.abs(held.tensors["table"] - w["table"]).max() <= 4 * 2.0**-8 + 0.01
    # nothing fits: held back and counted, the budget still held
    enc, budget = mk(), WeightsBudget(1000)
    assert _reply(enc, budget, w, 8, None, None, True) is None
    assert budget.spent == 0 and budget.held_back == {"budget": 1}


def test_the_budget_is_per_submap_so_a_two_submap_field_still_reaches_its_peer():
    """The 4-agent soak's agent 4 (#9, #11): its chain opened a second submap, its final
    snapshot (1.03 MB at 4x its step) never fitted the 850 kB sized for one, and its peers
    got none of its weights in the whole run. The budget is per submap of the field served:
    a field of two, each of which fits the budget, goes at the end, within twice it."""
    rng = np.random.default_rng(5)
    one = _trained_weights(rng)
    two = {f"submap{k}.{n}": _trained_weights(rng)[n] for k in (0, 1) for n in one}
    mk = lambda: DeltaEncoder(skip_below=0.01, full_step=2.0**-7)  # noqa: E731
    full_one = len(encode(mk().encode({f"submap0.{n}": v for n, v in one.items()}, 1, 0), 1, 1))
    coarsest_two = len(encode(mk().encode(two, 1, 0, full=True, full_step=4 * 2.0**-7), 1, 1))
    per_submap = int(1.1 * full_one)
    assert coarsest_two > per_submap  # it never fitted a budget for one submap
    enc, budget = mk(), WeightsBudget(per_submap)
    held = None
    for v in range(1, 3):  # while SLAM runs: the reserve for the final map holds it back
        held = _reply(enc, budget, two, v, held, None, False)
    assert held is None
    held = _reply(enc, budget, two, 3, held, None, True)
    assert held is not None and held.version == 3 and set(held.tensors) == set(two)
    assert budget.spent <= 2 * per_submap
    assert budget.units == 2 and budget.report()["units"] == 2
    # a one-submap field keeps the budget as it was: held back where it does not fit
    enc, budget = mk(), WeightsBudget(full_one // 4)
    sub0 = {f"submap0.{n}": v for n, v in one.items()}
    assert _reply(enc, budget, sub0, 1, None, None, True) is None
    assert budget.spent == 0 and budget.report()["units"] == 1


def _counting(enc):
    """enc with its encode calls counted in enc.calls."""
    enc.calls, inner = 0, enc.encode

    def encode(*a, **k):
        enc.calls += 1
        return inner(*a, **k)

    enc.encode = encode
    return enc


def test_a_query_that_cannot_fit_the_budget_is_held_back_without_an_encode():
    """#9: in the soak a daemon fully encoded 55-90 queries that the budget then held back
    (0.06-0.11 s CPU each). While SLAM runs, a query that would be held back again (same
    base, budget not grown, the last reply well over what is left) is not encoded; the
    final exchange always is, and still arrives."""
    rng = np.random.default_rng(5)
    w = _trained_weights(rng)
    mk = lambda: _counting(DeltaEncoder(skip_below=0.01, full_step=2.0**-7))  # noqa: E731
    full = len(encode(mk().encode(w, 1, since=0), 1, 1))
    enc, budget = mk(), WeightsBudget(int(1.6 * full))  # snapshot + reserve: 2.25 x full
    assert _reply(enc, budget, w, 1, None, None, False) is None
    assert enc.calls == 2 and budget.skipped_encodes == 0  # the reply and its reserve
    for v in (1, 2, 3):  # the same version, then newer ones: held back, not encoded
        w["table"][v] += 0.3
        assert _reply(enc, budget, w, v, None, None, False) is None
    assert enc.calls == 2 and budget.skipped_encodes == 3
    assert budget.held_back == {"budget": 4} and budget.report()["skipped_encodes"] == 3
    assert budget.held_back_bytes >= 4 * full  # the skipped count the held reply's bytes
    budget.grow(2)  # the budget grew (a second submap): encoded again, and it fits
    held = _reply(enc, budget, w, 4, None, None, False)
    assert held is not None and held.version == 4 and enc.calls > 2
    # the final field is always encoded and tried, whatever was held back before
    enc, budget = mk(), WeightsBudget(int(1.6 * full))
    assert _reply(enc, budget, w, 5, None, None, False) is None
    held = _reply(enc, budget, w, 5, None, None, True)
    assert held is not None and held.version == 5 and budget.skipped_encodes == 0
    # a reply that missed by little (2.25 x full against 2.0 x): a newer version may
    # fit, so it is encoded; the same version is not
    enc, budget = mk(), WeightsBudget(int(2.0 * full))
    assert _reply(enc, budget, w, 6, None, None, False) is None
    calls = enc.calls
    assert _reply(enc, budget, w, 6, None, None, False) is None
    assert enc.calls == calls and budget.skipped_encodes == 1
    assert _reply(enc, budget, w, 7, None, None, False) is None
    assert enc.calls > calls and budget.skipped_encodes == 1
    # another base asked for (the peer says it holds 3): encoded, held back again
    calls, n = enc.calls, budget.held_back["budget"]
    assert _reply(enc, budget, w, 7, WeightsState(3, {}), None, False).version == 3
    assert enc.calls > calls and budget.skipped_encodes == 1
    assert budget.held_back["budget"] == n + 1


def _own_accuracy_cm(chain, trunc: float) -> float:
    """Mean |sdf| (cm) of a field on the floor z = 0 it observed (x, y in [-1.2, 1.2])."""
    g = np.random.default_rng(9)
    p = np.c_[g.uniform(-1.2, 1.2, (4000, 2)), np.zeros(4000)]
    with torch.no_grad():
        out = chain.query(torch.as_tensor(p, dtype=torch.float32), with_color=False)
    return float(out.sdf.abs().mean()) * trunc * 100


def test_a_round_with_the_defaults_keeps_the_own_accuracy():
    """The issue's 'each agent's own map accuracy does not get worse by more than 5 %', on
    the tiny 2-agent floor of test_collab_fusion, registration known, the peer the better.
    (With the decoders stepped too, a round moved every surface: 0.67 -> 2.5 cm.)"""
    from test_collab_fusion import TRUNC, _fit_plane, _look_down, _tiny_chain, _two_keyframe_store

    from mcnd.collab.fusion import Fusion
    from mcnd.config import FusionConfig, MappingConfig, RenderConfig
    from mcnd.mapping.losses import LossWeights
    from mcnd.render.renderer import make_renderer

    fc = FusionConfig.for_preset("cpu")
    own, peer = _tiny_chain(0), _tiny_chain(1)
    _fit_plane(own, 0.0, 0.3, steps=60)
    _fit_plane(peer, 0.0, 0.3, steps=150)
    T_own, T_peer = np.eye(4), np.eye(4)
    T_peer[0, 3] = 0.5
    intr, store = _two_keyframe_store()
    fusion = Fusion(
        lambda: _tiny_chain(2), intr.K, 80, 60, TRUNC, 3.0, voxel_m=0.1, iters=fc.iters, lr=fc.lr,
        n_rays=fc.rays, n_own_rays=fc.own_rays, own_weight=fc.own_weight,
        loss_weights=LossWeights.from_config(MappingConfig(truncation_m=TRUNC)),
    )  # fmt: skip
    fusion.set_peer_weights(2, peer.state(), version=3)
    fusion.set_peer_keyframes(2, {5: _look_down(-0.5, 0, 1.0)})
    before = _own_accuracy_cm(own, TRUNC)
    assert _own_accuracy_cm(peer, TRUNC) < before  # the peer's field is the better one
    ren = make_renderer(RenderConfig(n_stratified=8, n_surface=6), TRUNC)
    r = fusion.run_round(2, own, ren, store, T_own, T_peer).result
    assert r.last.own > 0  # the own data loss (no forgetting) rode along
    assert _own_accuracy_cm(own, TRUNC) <= 1.05 * before
