"""Geometric verification of a relative pose by free-space violations.

With the right pose, frame j's surface points seen from frame i lie on or behind the surfaces
frame i observed; with a wrong one many land in front of them, in space frame i saw to be empty.
On TUM fr3/cabinet pairs 4 and 8 keyframes apart (BENCHMARKS.md), a threshold of 0.15 on the
larger of the two directions' violating fractions kept every correct pose and 29 % of the wrong
ones (0.10: 97 % and 8 %).
"""

from __future__ import annotations

import numpy as np

from ..geometry import depth_to_points


def violating_fraction(T_ij: np.ndarray, depth_i: np.ndarray, depth_j: np.ndarray, K: np.ndarray,
                       max_depth: float, stride: int = 8, tolerance: float = 0.10, relative: float = 0.05,
                       min_points: int = 50) -> float:
    """Fraction of frame j's points (mapped into i by T_ij) that fall inside i's image in front of
    i's observed depth by more than ``tolerance + relative * depth``; 0 with too few such points."""
    p = depth_to_points(np.where(depth_j < max_depth, depth_j, 0), K, stride)
    q = p @ T_ij[:3, :3].T + T_ij[:3, 3]
    q = q[q[:, 2] > 0.1]
    u = np.floor(K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2]).astype(int)
    v = np.floor(K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]).astype(int)
    h, w = depth_i.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    z = depth_i[v[inside], u[inside]]
    zq = q[inside, 2]
    seen = z > 0
    if seen.sum() < min_points:
        return 0.0
    return float(np.mean(zq[seen] < z[seen] - tolerance - relative * z[seen]))


def free_space_violation(T_ij: np.ndarray, depth_i: np.ndarray, depth_j: np.ndarray, K: np.ndarray,
                         max_depth: float) -> float:
    """The larger violating fraction of the two directions."""
    return max(violating_fraction(T_ij, depth_i, depth_j, K, max_depth),
               violating_fraction(np.linalg.inv(T_ij), depth_j, depth_i, K, max_depth))
