"""Weight deltas against the version a peer holds (see protocol/SPEC.md, "Weights").

The sender keeps, per peer, a *mirror*: the exact float32 reconstruction
that peer holds (it applies every message it sends to the mirror with the
same :func:`apply` the receiver runs, so both are bit-identical; a coarse
snapshot's float16 tensors it keeps as float16, whose widening to float32 is
exact: :func:`held_compact`). A delta is
``current - mirror``, quantised blockwise (int8 with one float32 scale per
``block`` values, or float16 of the value/scale): what quantisation drops
stays in ``current - mirror`` and is sent in the next round. That is error
feedback: the receiver's error never accumulates, and once the weights stop
changing it falls to zero within a few rounds.

Rows whose change is at most ``skip_below`` (exactly zero by default:
hash-grid rows the mapper did not touch) are not sent; the selected rows
travel as a sorted uint32 index or a packed bit mask, whichever is smaller.
An encode may name *focus* rows per tensor (e.g. the hash entries and
tri-plane rows that carry a region the peer cares about): those use
``skip_below``, the other rows of that tensor the coarser ``outside_below``
(their change waits in the residual until it is larger, or until an encode
without focus). A peer that holds nothing (``since=0``) or a version the
sender no longer keeps gets a full snapshot; with ``full_step`` > 0 it is a
*coarse* one: the large tensors in float16, rows whose largest magnitude is
at most ``skip_below`` zeroed and values rounded to multiples of
``full_step`` (a power of two keeps them exact in float16), which the
frame's zstd stage compresses to about 1 B a kept value; the mirror is
what the peer decodes, so later deltas carry what the rounding dropped.

Usage, sender side (one encoder per peer)::

    enc = DeltaEncoder(mode="int8")
    msg = enc.encode(weights, version=v, since=since_from_query)   # WeightsDelta | WeightsFull

and the receiver side::

    held = apply(held, msg)       # held: WeightsState | None

Pure numpy; ``weights`` is ``{name: np.ndarray}`` (any float dtype, converted
to float32; e.g. ``{k: t.detach().cpu().numpy() for k, t in sd.items()}``).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from protocol.errors import ProtocolError
from protocol.messages import DeltaEntry, WeightsDelta, WeightsFull

MODES = ("int8", "fp16")
_I8 = np.float32(127.0)


@dataclass
class WeightsState:
    """A peer's reconstruction of one agent's weights: a version and float32 tensors.

    Treated as immutable: :func:`apply` returns a new state (unchanged
    tensors are shared with the old one) unless asked to work in place.
    """

    version: int
    tensors: dict[str, np.ndarray]


def row_len_of(shape: tuple[int, ...]) -> int:
    """Values per row when a tensor is viewed as rows: its last axis (1 for 0-d/1-d)."""
    return int(shape[-1]) if len(shape) >= 2 and shape[-1] > 0 else 1


COARSE_MIN_VALUES = 16384  # tensors this large (hash tables, tri-planes) are coarsened


def _coarse(v: np.ndarray, zero_below: float, step: float) -> np.ndarray:
    """float32 v rounded to multiples of step, rows (last axis) with max |v| <= zero_below zeroed."""
    rows = v.reshape(-1, row_len_of(v.shape))
    keep = np.abs(rows).max(axis=1) > zero_below
    q = np.rint(rows / np.float32(step)) * np.float32(step)
    return np.where(keep[:, None], q, np.float32(0.0)).reshape(v.shape)


def full_snapshot(
    weights: dict[str, np.ndarray],
    version: int,
    dtype: str = "float32",
    *,
    zero_below: float = 0.0,
    step: float = 0.0,
) -> WeightsFull:
    """A WeightsFull of copies of ``weights`` as float32 (or float16).

    step > 0: coarse, for tensors of at least COARSE_MIN_VALUES values: float16, rows whose
    largest magnitude is at most zero_below set to 0, values rounded to multiples of step
    (smaller tensors, e.g. decoder MLPs, stay in ``dtype``)."""
    if dtype not in ("float32", "float16"):
        raise ValueError(f"full snapshot dtype must be float32 or float16, got {dtype!r}")
    if step < 0 or zero_below < 0:
        raise ValueError("step and zero_below must be >= 0")
    out = {}
    for k, v in weights.items():
        a = np.array(v, dtype=np.float32)
        if step > 0 and a.size >= COARSE_MIN_VALUES:
            out[str(k)] = _coarse(a, zero_below, step).astype(np.float16)
        else:
            out[str(k)] = a.astype(dtype, copy=False)
    return WeightsFull(version=version, tensors=out)


def _dequantise(entry: DeltaEntry, block: int) -> np.ndarray:
    """(K*row_len,) float32 change carried by one entry."""
    n = entry.values.size
    scales = np.repeat(entry.scales.astype(np.float32), block)[:n]
    if entry.values.dtype == np.int8:
        return entry.values.astype(np.float32) * (scales / _I8)
    return entry.values.astype(np.float32) * scales


def apply(
    state: WeightsState | None, msg: WeightsFull | WeightsDelta, *, inplace: bool = False
) -> WeightsState:
    """The receiver's side: the state after ``msg``.

    A WeightsFull replaces whatever was held; a WeightsDelta needs a state
    at exactly ``msg.base_version`` with the same tensor names and shapes.
    Raises ProtocolError when the message does not apply (the receiver
    should then ask again with ``since=0`` for a full snapshot).
    """
    if isinstance(msg, WeightsFull):
        return WeightsState(
            version=msg.version,
            tensors={k: np.array(v, dtype=np.float32) for k, v in msg.tensors.items()},
        )
    if not isinstance(msg, WeightsDelta):
        raise ProtocolError(f"cannot apply {type(msg).__name__} to weights", "apply")
    if state is None:
        raise ProtocolError(
            f"weights delta from version {msg.base_version} but nothing is held", "apply"
        )
    if state.version != msg.base_version:
        raise ProtocolError(
            f"weights delta from version {msg.base_version}, held {state.version}", "apply"
        )
    for e in msg.entries:
        t = state.tensors.get(e.name)
        if t is None or list(t.shape) != list(e.shape):
            have = None if t is None else list(t.shape)
            raise ProtocolError(
                f"weights delta for {e.name!r} {e.shape} does not match held {have}", "apply"
            )
    tensors = state.tensors if inplace else dict(state.tensors)
    for e in msg.entries:
        t = tensors[e.name]
        if t.dtype != np.float32:  # a sender's compact mirror (float16, exact): widened
            t = t.astype(np.float32)
        elif not inplace:
            t = t.copy()
        rows = t.reshape(-1, e.row_len)
        change = _dequantise(e, msg.block).reshape(-1, e.row_len)
        if e.rows_kind == "all":
            rows += change
        else:
            rows[e.selected_rows()] += change
        tensors[e.name] = t
    if inplace:
        state.version = msg.version
        return state
    return WeightsState(version=msg.version, tensors=tensors)


def quantise_delta(
    name: str,
    delta: np.ndarray,
    *,
    mode: str,
    block: int,
    skip_below: float | np.ndarray,
) -> DeltaEntry | None:
    """One tensor's change (float32, any shape) -> a DeltaEntry, or None if no row is selected.

    A row travels when its largest |change| exceeds skip_below: one threshold, or (n_rows,)
    one per row."""
    shape = delta.shape
    row_len = row_len_of(shape)
    rows = delta.reshape(-1, row_len)
    if rows.size == 0:
        return None
    sel = np.abs(rows).max(axis=1) > skip_below
    k = int(sel.sum())
    if k == 0:
        return None
    n_rows = rows.shape[0]
    if k == n_rows:
        kind, index, vals = "all", np.zeros(0, np.uint8), rows.ravel()
    else:
        vals = rows[sel].ravel()
        if 4 * k < (n_rows + 7) // 8:
            kind, index = "index", np.flatnonzero(sel).astype(np.uint32)
        else:
            kind, index = "mask", np.packbits(sel.astype(np.uint8))
    nb = -(-vals.size // block)
    padded = np.zeros(nb * block, np.float32)
    padded[: vals.size] = vals
    blocks = padded.reshape(nb, block)
    scales = np.abs(blocks).max(axis=1).astype(np.float32)
    safe = np.where(scales > 0, scales, np.float32(1.0))[:, None]
    if mode == "int8":
        q = np.clip(np.rint(blocks / safe * _I8), -127, 127).astype(np.int8)
    else:
        q = (blocks / safe).astype(np.float16)
    return DeltaEntry(
        name=name,
        shape=list(shape),
        row_len=row_len,
        rows_kind=kind,
        rows=index,
        scales=scales,
        values=q.ravel()[: vals.size].copy(),
    )


class DeltaEncoder:
    """The sender's side for ONE peer: what that peer holds, and deltas against it.

    mode: ``int8`` (1 byte a value) or ``fp16`` (2 bytes, finer steps);
    block: values per float32 scale; skip_below: rows whose largest change
    is at most this are not sent this round (their change waits in the
    residual); outside_below: the same for rows outside an encode's focus
    (default skip_below); full_dtype: ``float32`` (exact) or ``float16`` for full
    snapshots; full_step > 0: full snapshots coarse (see the module doc);
    always_full: every new version a full snapshot in full_dtype, never
    coarse (the no-delta baseline of the benchmarks). The encoder keeps the mirrors of at most two versions: the
    base of the last delta and its result, so a lost reply can be re-sent
    from the base the peer still holds. Calls are serialised by a lock, so
    queries of one peer answered on several threads cannot interleave.
    """

    def __init__(
        self,
        mode: str = "int8",
        block: int = 256,
        skip_below: float = 0.0,
        full_dtype: str = "float32",
        outside_below: float | None = None,
        full_step: float = 0.0,
        always_full: bool = False,
    ):
        if mode not in MODES:
            raise ValueError(f"delta mode must be one of {MODES}, got {mode!r}")
        if not 1 <= block <= 1 << 20:
            raise ValueError(f"block must be in [1, 2**20], got {block}")
        if skip_below < 0 or (outside_below is not None and outside_below < 0):
            raise ValueError("skip_below and outside_below must be >= 0")
        if full_step < 0:
            raise ValueError("full_step must be >= 0")
        self.mode = mode
        self.block = int(block)
        self.skip_below = float(skip_below)
        self.outside_below = self.skip_below if outside_below is None else float(outside_below)
        self.full_dtype = full_dtype
        self.full_step = float(full_step)
        self.always_full = bool(always_full)
        self._mirrors: dict[int, WeightsState] = {}
        self._lock = threading.Lock()

    @property
    def versions(self) -> list[int]:
        """Versions whose reconstruction this encoder still knows (oldest first)."""
        return sorted(self._mirrors)

    def mirror(self, version: int | None = None) -> WeightsState | None:
        """What the peer holds at ``version`` (default: the newest sent), or None."""
        if not self._mirrors:
            return None
        return self._mirrors[max(self._mirrors) if version is None else version]

    def held_arrays(self) -> list[np.ndarray]:
        """The arrays of the mirrors this encoder holds (two versions share the tensors a
        delta left unchanged: the same array may appear twice), for a memory count."""
        with self._lock:
            return [a for m in self._mirrors.values() for a in m.tensors.values()]

    def reset(self) -> None:
        """Forget the peer (it left): the next encode sends a full snapshot."""
        with self._lock:
            self._mirrors.clear()

    def encode(
        self,
        current: dict[str, np.ndarray],
        version: int,
        since: int | None = None,
        focus: dict[str, np.ndarray] | None = None,
        *,
        full: bool = False,
        full_step: float | None = None,
        commit: bool = True,
    ) -> WeightsDelta | WeightsFull:
        """The message that brings the peer from ``since`` to ``current`` at ``version``.

        full: a full snapshot whatever the peer holds (full_step: its coarse step instead
        of the encoder's, e.g. coarser to fit a byte budget). commit False: a proposal; the
        mirrors are left as they were until :meth:`commit` of the message that is sent
        (a proposal never sent changes nothing: the peer still holds ``since``).

        focus: tensor name -> (n_rows,) bool, the rows that go at ``skip_below``; the other
        rows of those tensors wait until their change exceeds ``outside_below``; tensors
        not named all go at ``skip_below`` (None: no focus, every row at ``skip_below``).

        since: the version the peer says it holds (``since=`` of its query);
        0 means nothing; None means "the newest version I sent" (for pushes
        without a query). A full snapshot is sent when the peer holds
        nothing, a version this encoder no longer knows, or tensors whose
        names or shapes changed. If ``version`` equals the base, the answer
        is an empty delta (nothing new); the residual waits for the next
        version, so that one version always means one reconstruction.
        """
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise ValueError(f"version must be an int >= 1, got {version!r}")
        with self._lock:
            msg, base = self._encode(current, version, since, focus or {}, full, full_step)
            if commit:
                self._commit(msg, base)
            return msg

    def commit(self, msg: WeightsDelta | WeightsFull) -> None:
        """The proposal ``msg`` (encode(commit=False)) is sent: the peer will hold its result."""
        with self._lock:
            base = None
            if isinstance(msg, WeightsDelta):
                base = self._mirrors.get(msg.base_version)
                if base is None:
                    raise ValueError(f"no mirror of version {msg.base_version} to commit onto")
            self._commit(msg, base)

    def _commit(self, msg: WeightsDelta | WeightsFull, base: WeightsState | None) -> None:
        if isinstance(msg, WeightsFull):
            self._mirrors = {msg.version: held_compact(msg)}
        elif msg.version != msg.base_version:
            self._mirrors = {base.version: base, msg.version: apply(base, msg)}

    def _full(
        self, current: dict[str, np.ndarray], version: int, step: float | None = None
    ) -> WeightsFull:
        step = self.full_step if step is None else float(step)
        if self.always_full or step <= 0:
            return full_snapshot(current, version, self.full_dtype)
        return full_snapshot(
            current, version, self.full_dtype, zero_below=self.skip_below, step=step
        )

    def _threshold(self, name: str, n_rows: int, focus: dict[str, np.ndarray]):
        """skip_below, or (n_rows,) per-row thresholds where a focus names the tensor."""
        f = focus.get(name)
        if f is None or self.outside_below == self.skip_below:
            return self.skip_below
        f = np.asarray(f, dtype=bool).reshape(-1)
        if f.size != n_rows:  # a focus of an older layout: no focus for this tensor
            return self.skip_below
        return np.where(f, self.skip_below, self.outside_below)

    def _encode(
        self,
        current: dict[str, np.ndarray],
        version: int,
        since: int | None,
        focus: dict[str, np.ndarray],
        full: bool = False,
        full_step: float | None = None,
    ) -> tuple[WeightsDelta | WeightsFull, WeightsState | None]:
        """(message, the mirror it applies to: None for a full snapshot)."""
        base_v = max(self._mirrors) if since is None and self._mirrors else since
        base = self._mirrors.get(base_v) if base_v else None
        if base is not None and version < base.version:
            raise ValueError(f"version {version} is older than the peer's {base.version}")
        same = base is not None and _same_layout(base.tensors, current)
        if not full and version == getattr(base, "version", None) and same:
            return WeightsDelta(base_version=version, version=version, block=self.block), base
        if full or base is None or self.always_full or not same:
            return self._full(current, version, full_step), None
        entries = []
        for name, held in base.tensors.items():
            delta = np.asarray(current[name], dtype=np.float32) - held
            thr = self._threshold(name, held.size // row_len_of(held.shape), focus)
            e = quantise_delta(name, delta, mode=self.mode, block=self.block, skip_below=thr)
            if e is not None:
                entries.append(e)
        msg = WeightsDelta(
            base_version=base.version, version=version, block=self.block, entries=entries
        )
        return msg, base


def held_compact(msg: WeightsFull) -> WeightsState:
    """What a peer holds after the full snapshot ``msg``, as the sender's mirror keeps it:
    the message's float16 tensors (a coarse snapshot's large ones) as they are, since
    widening a float16 to float32 is exact (what :func:`apply` does), the others as
    float32 copies. Half the bytes of ``apply(None, msg)`` for the float16 tensors, the
    same numbers: every reader widens (``current - held`` in numpy is float32, exactly
    as against the float32 copy; :func:`apply` widens a tensor a delta changes)."""
    return WeightsState(
        version=msg.version,
        tensors={
            k: v if v.dtype == np.float16 else np.array(v, dtype=np.float32)
            for k, v in msg.tensors.items()
        },
    )


def _same_layout(held: dict[str, np.ndarray], current: dict[str, np.ndarray]) -> bool:
    return list(held) == [str(k) for k in current] and all(
        held[k].shape == np.shape(current[k]) for k in held
    )


def relative_error(state: WeightsState, current: dict[str, np.ndarray]) -> float:
    """||held - current|| / ||current|| over all tensors (0 when identical)."""
    num = sum(
        float(np.sum((state.tensors[k] - np.asarray(v, np.float32)) ** 2))
        for k, v in current.items()
    )
    den = sum(float(np.sum(np.asarray(v, np.float32) ** 2)) for v in current.values())
    return float(np.sqrt(num / den)) if den > 0 else float(np.sqrt(num))
