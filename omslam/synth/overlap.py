"""Overlap of two views from ground-truth geometry, and overlap-binned pair sampling."""

from __future__ import annotations

import numpy as np

from ..geometry import backproject, invert

BINS = (("<=10%", 0.0, 0.10), ("10-30%", 0.10, 0.30), (">=30%", 0.30, 1.0 + 1e-9))


def visible_fraction(
    depth_i: np.ndarray,
    P_i: np.ndarray,
    depth_j: np.ndarray,
    P_j: np.ndarray,
    K: np.ndarray,
    stride: int = 4,
    tolerance: float = 0.05,
) -> float:
    """Fraction of frame i's valid pixels whose surface point is seen by frame j (inside its image, in
    front, and not hidden: |z - depth_j| < tolerance * z)."""
    h, w = depth_i.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth_i[::stride, ::stride]
    ok = z > 0
    if not ok.any():
        return 0.0
    p = backproject(u[ok].astype(float), v[ok].astype(float), z[ok].astype(float), K)
    T = invert(P_j) @ P_i
    q = p @ T[:3, :3].T + T[:3, 3]
    front = q[:, 2] > 1e-6
    uj = np.full(len(q), -1.0)
    vj = np.full(len(q), -1.0)
    uj[front] = K[0, 0] * q[front, 0] / q[front, 2] + K[0, 2]
    vj[front] = K[1, 1] * q[front, 1] / q[front, 2] + K[1, 2]
    ui, vi = np.floor(uj).astype(int), np.floor(vj).astype(int)
    inside = front & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    seen = np.zeros(len(q), bool)
    dj = depth_j[vi[inside], ui[inside]]
    seen[inside] = (dj > 0) & (np.abs(dj - q[inside, 2]) < tolerance * q[inside, 2])
    return float(seen.mean())


def overlap(depth_i, P_i, depth_j, P_j, K, stride: int = 4) -> float:
    """Symmetric overlap: the mean of the two directions' visible fractions."""
    return 0.5 * (
        visible_fraction(depth_i, P_i, depth_j, P_j, K, stride)
        + visible_fraction(depth_j, P_j, depth_i, P_i, K, stride)
    )


def bin_of(value: float) -> str:
    for name, lo, hi in BINS:
        if lo <= value < hi or (name == "<=10%" and value <= hi):
            return name
    return BINS[-1][0]


def sample_pairs(
    depths: list[np.ndarray],
    poses: np.ndarray,
    K: np.ndarray,
    per_bin: int,
    rng: np.random.Generator,
    max_tries: int | None = None,
    min_gap: int = 1,
) -> list[tuple[int, int, float]]:
    """Up to ``per_bin`` pairs (i < j) in each overlap bin; pairs with no overlap at all are not
    used (they cannot be registered by anything)."""
    n = len(depths)
    want = {name: per_bin for name, _, _ in BINS}
    out: list[tuple[int, int, float]] = []
    seen = set()
    tries = max_tries or 60 * per_bin * len(BINS)
    for _ in range(tries):
        if not any(want.values()):
            break
        i, j = sorted(rng.choice(n, 2, replace=False).tolist())
        if j - i < min_gap or (i, j) in seen:
            continue
        seen.add((i, j))
        o = overlap(depths[i], poses[i], depths[j], poses[j], K, stride=8)
        b = bin_of(o)
        if o > 0.01 and want[b] > 0:
            want[b] -= 1
            out.append((i, j, o))
    return sorted(out)
