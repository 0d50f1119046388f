"""Matching the stamps of two trajectories.

``tum``: TUM's associate.py — every pair with |a - (b + offset)| < max_diff (strict), taken greedily
by increasing difference, one-to-one.
``evo``: evo's sync.associate_trajectories — for each stamp of the shorter list the nearest stamp of
the longer one, kept when the difference is <= max_diff; not guaranteed one-to-one.
"""

from __future__ import annotations

import numpy as np


def associate_tum(a: np.ndarray, b: np.ndarray, max_diff: float = 0.02, offset: float = 0.0):
    """Index arrays (ia, ib) of matched stamps, ordered by ``a``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float) + offset
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    # Only neighbours in time can be within max_diff, so search a window around each stamp.
    order_b = np.argsort(b, kind="stable")
    sb = b[order_b]
    cand = []
    lo = np.searchsorted(sb, a - max_diff, side="left")
    hi = np.searchsorted(sb, a + max_diff, side="right")
    for i in range(len(a)):
        for k in range(lo[i], hi[i]):
            d = abs(a[i] - sb[k])
            if d < max_diff:
                cand.append((d, i, int(order_b[k])))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    if not pairs:
        return np.zeros(0, int), np.zeros(0, int)
    ia, ib = np.array(pairs, dtype=int).T
    return ia, ib


def associate_evo(a: np.ndarray, b: np.ndarray, max_diff: float = 0.01, offset: float = 0.0):
    """evo's rule: nearest stamp of the longer list for each stamp of the shorter one."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float) + offset
    # As evo: with equal lengths the second list (b) is the one searched from.
    swap = len(a) >= len(b)
    short, long_ = (b, a) if swap else (a, b)
    if len(short) == 0 or len(long_) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(long_, kind="stable")
    sl = long_[order]
    pos = np.clip(np.searchsorted(sl, short, side="right"), 1, len(sl) - 1) if len(sl) > 1 else np.zeros(len(short), int)
    lower = np.maximum(pos - 1, 0)
    # Ties go to the earlier stamp, as in evo.
    take_upper = np.abs(sl[pos] - short) < np.abs(short - sl[lower])
    nearest = order[np.where(take_upper, pos, lower)]
    keep = np.abs(long_[nearest] - short) <= max_diff
    i_short = np.flatnonzero(keep)
    i_long = nearest[keep]
    return (i_long, i_short) if swap else (i_short, i_long)


ASSOCIATIONS = {"tum": associate_tum, "evo": associate_evo}
