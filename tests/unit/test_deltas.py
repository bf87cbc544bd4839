import numpy as np
import pytest

from protocol import ProtocolError, decode, encode
from protocol.deltas import DeltaEncoder, WeightsState, apply, full_snapshot, relative_error
from protocol.messages import WeightsDelta, WeightsFull


def _weights(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "grid": rng.normal(0, 1e-2, (4096, 2)).astype(np.float32),
        "plane": rng.normal(0, 0.1, (1, 8, 16, 16)).astype(np.float32),
        "mlp.w": rng.normal(0, 0.3, (16, 16)).astype(np.float32),
        "beta": np.array(0.1, dtype=np.float32),
    }


def _step(w, rng, rows=200):
    """One mapping round: a few hash rows, the plane and the MLP move."""
    idx = rng.choice(w["grid"].shape[0], rows, replace=False)
    w["grid"][idx] += rng.normal(0, 1e-3, (rows, 2)).astype(np.float32)
    w["plane"] += rng.normal(0, 1e-3, w["plane"].shape).astype(np.float32)
    w["mlp.w"] += rng.normal(0, 1e-3, w["mlp.w"].shape).astype(np.float32)
    w["beta"] += np.float32(1e-4)


def _exchange(enc, w, version, held):
    """Sender encodes, the wire carries it, the receiver applies; returns (state, bytes)."""
    data = encode(enc.encode(w, version, since=held.version if held else 0), 1, version)
    return apply(held, decode(data).msg), len(data)


@pytest.mark.parametrize("mode", ["int8", "fp16"])
def test_error_feedback_converges_to_the_senders_weights(mode):
    rng = np.random.default_rng(1)
    w = _weights()
    enc = DeltaEncoder(mode=mode)
    held, errors = None, []
    for v in range(1, 16):
        _step(w, rng)
        held, _ = _exchange(enc, w, v, held)
        errors.append(relative_error(held, w))
    # while the weights move, the error stays at one quantisation step: it does not accumulate
    assert max(errors[2:]) < 3 * errors[1] + 1e-12
    assert errors[-1] < (2e-4 if mode == "int8" else 1e-5)
    # the weights stop changing: the carried remainder drains to (exactly) zero
    for v in range(16, 22):
        held, _ = _exchange(enc, w, v, held)
    assert relative_error(held, w) < 1e-7
    for k in w:  # sender's mirror and receiver agree bit for bit
        np.testing.assert_array_equal(held.tensors[k], enc.mirror().tensors[k])


def test_error_feedback_beats_quantising_each_change_alone():
    rng = np.random.default_rng(2)
    w = _weights()
    enc = DeltaEncoder(mode="int8", block=4096)
    held = apply(None, enc.encode(w, 1, since=0))
    naive = {k: v.copy() for k, v in w.items()}
    naive_enc = DeltaEncoder(mode="int8", block=4096)
    for v in range(2, 30):
        prev = {k: x.copy() for k, x in w.items()}
        _step(w, rng, rows=2000)
        held = apply(held, enc.encode(w, v))
        # without feedback: quantise (w - prev) from scratch each round and accumulate it
        naive_enc.reset()
        zero = {k: np.zeros_like(x) for k, x in w.items()}
        naive_enc._mirrors = {1: WeightsState(1, zero)}
        change = {k: w[k] - prev[k] for k in w}
        q = apply(WeightsState(1, zero), naive_enc.encode(change, 2, since=1))
        naive = {k: naive[k] + q.tensors[k] for k in w}
    naive_err = relative_error(WeightsState(0, naive), w)
    assert relative_error(held, w) < 0.5 * naive_err


def test_sizes_against_fp32():
    rng = np.random.default_rng(3)
    w = {"dense": rng.normal(0, 1, (256, 256)).astype(np.float32)}
    full = len(encode(full_snapshot(w, 1), 1, 1))
    sizes = {}
    for mode in ("int8", "fp16"):
        enc = DeltaEncoder(mode=mode)
        enc.encode(w, 1, since=0)
        w2 = {"dense": w["dense"] + rng.normal(0, 1e-2, (256, 256)).astype(np.float32)}
        sizes[mode] = len(encode(enc.encode(w2, 2, since=1), 1, 2))
    assert full > 0.9 * 256 * 256 * 4
    assert sizes["int8"] < 0.3 * full
    assert sizes["fp16"] < 0.55 * full


def test_untouched_rows_are_skipped():
    w = _weights()
    enc = DeltaEncoder()
    held = apply(None, enc.encode(w, 1, since=0))
    w["grid"][[5, 17, 900]] += 0.01
    msg = enc.encode(w, 2, since=1)
    assert [e.name for e in msg.entries] == ["grid"]  # nothing else changed
    e = msg.entries[0]
    assert e.rows_kind == "index"
    np.testing.assert_array_equal(e.rows, [5, 17, 900])
    assert e.values.size == 3 * 2
    held = apply(held, msg)
    assert relative_error(held, w) < 1e-6
    # many scattered rows: a packed bit mask is smaller than an index
    w["grid"][::3] += 0.01
    msg = enc.encode(w, 3, since=2)
    assert msg.entries[0].rows_kind == "mask" and msg.entries[0].rows.size == 4096 // 8
    held = apply(held, msg)
    assert relative_error(held, w) < 1e-5
    # below-threshold rows wait in the residual
    enc2 = DeltaEncoder(skip_below=1e-3)
    enc2.encode(w, 1, since=0)
    w["grid"][0] += 1e-4
    w["grid"][1] += 1e-2
    m = enc2.encode(w, 2, since=1)
    np.testing.assert_array_equal(m.entries[0].rows, [1])


def test_full_snapshot_when_the_peer_holds_nothing_or_something_unknown():
    w = _weights()
    enc = DeltaEncoder()
    assert isinstance(enc.encode(w, 1), WeightsFull)  # nothing sent yet
    assert isinstance(enc.encode(w, 2, since=1), WeightsDelta)
    assert isinstance(enc.encode(w, 3, since=0), WeightsFull)
    assert isinstance(enc.encode(w, 4, since=77), WeightsFull)
    w["extra"] = np.zeros(3, np.float32)  # layout changed
    assert isinstance(enc.encode(w, 5, since=4), WeightsFull)
    m = enc.encode(w, 5, since=5)
    assert isinstance(m, WeightsDelta) and m.entries == [] and m.version == 5


def test_lost_reply_is_recovered_from_the_base():
    rng = np.random.default_rng(4)
    w = _weights()
    enc = DeltaEncoder()
    held = apply(None, enc.encode(w, 1, since=0))
    _step(w, rng)
    enc.encode(w, 2, since=1)  # this reply is lost
    _step(w, rng)
    held = apply(held, enc.encode(w, 3, since=1))  # the peer asks again from 1
    assert enc.versions == [1, 3]
    for k in w:
        np.testing.assert_array_equal(held.tensors[k], enc.mirror(3).tensors[k])


def test_apply_rejects_what_does_not_fit():
    w = _weights()
    enc = DeltaEncoder()
    held = apply(None, enc.encode(w, 1, since=0))
    w["grid"] += 0.01
    delta = enc.encode(w, 2, since=1)
    with pytest.raises(ProtocolError):
        apply(None, delta)
    with pytest.raises(ProtocolError, match="version"):
        apply(WeightsState(7, held.tensors), delta)
    other = dict(held.tensors, grid=np.zeros((10, 2), np.float32))
    with pytest.raises(ProtocolError, match="does not match"):
        apply(WeightsState(1, other), delta)
    assert apply(held, delta, inplace=True) is held and held.version == 2


def test_encoder_argument_errors():
    with pytest.raises(ValueError):
        DeltaEncoder(mode="int4")
    enc = DeltaEncoder()
    enc.encode(_weights(), 5, since=0)
    with pytest.raises(ValueError):
        enc.encode(_weights(), 4, since=5)


def test_the_mirror_of_a_coarse_snapshot_is_kept_in_float16_and_deltas_are_the_same():
    """#11: the sender's mirror of a coarse (float16) snapshot was widened to float32, twice
    the bytes for the same numbers. Kept as float16, the deltas against it are byte for
    byte those against the float32 mirror, and the peer's state equals the mirror."""
    from protocol import encode as wire

    rng = np.random.default_rng(7)
    table = rng.normal(0, 0.25, (8, 4096, 2)).astype(np.float32)
    w = {"table": table, "mlp": rng.normal(0, 0.3, (16, 16)).astype(np.float32)}
    mk = lambda: DeltaEncoder(skip_below=0.01, full_step=2.0**-7)  # noqa: E731
    enc, wide = mk(), mk()
    wide._commit = lambda msg, base, e=wide: (  # the float32 mirror it replaces
        setattr(e, "_mirrors", {msg.version: apply(None, msg)})
        if isinstance(msg, WeightsFull)
        else DeltaEncoder._commit(e, msg, base)
    )
    held = apply(None, enc.encode(w, 1, since=0))
    wide.encode(w, 1, since=0)
    m = enc.mirror()
    assert m.tensors["table"].dtype == np.float16 and m.tensors["mlp"].dtype == np.float32
    assert m.tensors["table"].nbytes * 2 == wide.mirror().tensors["table"].nbytes
    for v in range(2, 5):
        w["table"][v - 2] += rng.normal(0, 0.05, (4096, 2)).astype(np.float32)
        w["mlp"] += 0.01
        msg, ref = enc.encode(w, v, since=v - 1), wide.encode(w, v, since=v - 1)
        assert wire(msg, 1, v) == wire(ref, 1, v)  # the same bytes on the wire
        held = apply(held, decode(wire(msg, 1, v)).msg)
        for k in w:  # what the peer holds is the mirror, bit for bit
            np.testing.assert_array_equal(held.tensors[k], enc.mirror(v).tensors[k])
            assert held.tensors[k].dtype == np.float32
    assert relative_error(enc.mirror(), w) == relative_error(wide.mirror(), w)
