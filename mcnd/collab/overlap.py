"""Overlap candidates between this agent's keyframes and one peer's, from global descriptors.

Descriptor similarity only RANKS pairs: on a held-out pair of agents the best
similarity of a query that overlaps nothing is as high as that of true
matches, so nothing here is trusted; the geometric check (checkpacket.py)
decides. The ranking:

1. S (N, M): cosine similarity of own x peer descriptors;
2. relative to self-similarity: each row and column loses the median
   similarity of that keyframe to its own agent's other keyframes (how alike
   unrelated views of one agent look), R = S - (b_own[i] + b_peer[j]) / 2;
3. mutual nearest neighbours of R (j is i's best and i is j's best, over the
   top ``rank`` of each side) with R >= ``min_rel``;
4. temporal consistency: a pair is supported by the mutual pairs (i', j')
   within ``window`` keyframes of it on both sides (in keyframe order) that
   keep its order (j' - j = +-(i' - i) within one keyframe: both agents
   moved through the place, in the same or opposite directions); at least
   ``min_support`` (itself included) are needed, unless one side has fewer
   keyframes than that.

    cands = find_candidates(own_ids, own_desc, peer_ids, peer_desc, OverlapParams())
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcnd.collab.descriptors import similarity_matrix


@dataclass
class OverlapParams:
    """window: keyframes either side for temporal consistency; min_support: mutual
    matches needed in the window; rank: a side's top-`rank` counts as nearest;
    min_rel: least relative score R of a candidate."""

    window: int = 2
    min_support: int = 2
    rank: int = 1
    min_rel: float = -1.0  # off: on the synthetic pair R does not separate (true -0.38..-0.24,
    # false up to -0.31), so it only ranks


@dataclass
class Candidate:
    """A ranked guess that own keyframe `my_kf` and the peer's `peer_kf` overlap.

    score: cosine similarity; rel: relative to self-similarity; support: mutual
    matches in the temporal window (itself included).
    """

    my_kf: int
    peer_kf: int
    score: float
    rel: float
    support: int


def self_baseline(desc: np.ndarray) -> np.ndarray:
    """(N, D) uint8 descriptors of one agent -> (N,) median similarity to its other keyframes
    (0 for a lone keyframe)."""
    n = len(desc)
    if n < 2:
        return np.zeros(n, np.float32)
    s = similarity_matrix(desc, desc)
    s[np.arange(n), np.arange(n)] = np.nan
    return np.nanmedian(s, axis=1).astype(np.float32)


def find_candidates(
    own_ids: np.ndarray,
    own_desc: np.ndarray,
    peer_ids: np.ndarray,
    peer_desc: np.ndarray,
    params: OverlapParams,
) -> list[Candidate]:
    """Candidate pairs, best first (relative score, then support).

    own_ids (N,), peer_ids (M,) keyframe ids in keyframe order; own_desc
    (N, D), peer_desc (M, D) uint8 descriptors of the same rows.
    """
    n, m = len(own_ids), len(peer_ids)
    if n == 0 or m == 0:
        return []
    S = similarity_matrix(own_desc, peer_desc)
    R = S - 0.5 * (self_baseline(own_desc)[:, None] + self_baseline(peer_desc)[None, :])
    k = max(1, min(params.rank, n, m))
    row_top = np.argsort(-R, axis=1)[:, :k]  # (N, k)
    col_top = np.argsort(-R, axis=0)[:k, :]  # (k, M)
    in_row = np.zeros((n, m), bool)
    in_col = np.zeros((n, m), bool)
    in_row[np.arange(n)[:, None], row_top] = True
    in_col[col_top, np.arange(m)[None, :]] = True
    mutual = in_row & in_col & (R >= params.min_rel)
    ii, jj = np.nonzero(mutual)
    need = min(params.min_support, n, m)
    w = params.window
    out = []
    pairs = list(zip(ii.tolist(), jj.tolist(), strict=True))
    for i, j in pairs:
        support = max(_diagonal_support(i, j, pairs, w, sign) for sign in (1, -1))
        if support < need:
            continue
        out.append(
            Candidate(int(own_ids[i]), int(peer_ids[j]), float(S[i, j]), float(R[i, j]), support)
        )
    out.sort(key=lambda c: (-c.rel, -c.support))
    return out


def _diagonal_support(i: int, j: int, pairs: list[tuple[int, int]], w: int, sign: int) -> int:
    """Mutual pairs (i', j') within w of (i, j) that keep its order: j' - j = sign (i' - i)
    within one keyframe (sign -1: the two agents went through the place in opposite
    directions). (i, j) itself counts."""
    return sum(
        1
        for a, b in pairs
        if abs(a - i) <= w and abs(b - j) <= w and abs((b - j) - sign * (a - i)) <= 1
    )
