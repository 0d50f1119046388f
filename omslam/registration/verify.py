"""Geometric verification of a relative pose by free-space violations.

With the right pose, frame j's surface points seen from frame i lie on or behind the surfaces
frame i observed; with a wrong one many land in front of them, in space frame i saw to be empty.
On TUM fr3/cabinet pairs 4 and 8 keyframes apart (BENCHMARKS.md), a threshold of 0.15 on the
larger of the two directions' violating fractions kept every correct pose and 29 % of the wrong
ones (0.10: 97 % and 8 %).

The same projection gives the overlap a pose predicts: ICP's fitness (the fraction of points with a
partner) can only be as high as that, so a low fitness is judged against it, not on its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import depth_to_points


@dataclass(frozen=True)
class Projection:
    """Frame j's points mapped into frame i by a pose: what the pose predicts frame i should see."""

    overlap: float  # fraction of j's points that land on depth i observed (the overlap the pose predicts)
    violating: float  # of those, the fraction in front of i's surface (in space i saw empty); 0 if too few


def project(
    T_ij: np.ndarray,
    depth_i: np.ndarray,
    depth_j: np.ndarray,
    K: np.ndarray,
    max_depth: float,
    stride: int = 8,
    tolerance: float = 0.10,
    relative: float = 0.05,
    min_points: int = 50,
) -> Projection:
    """Frame j's points (every ``stride``-th pixel within ``max_depth``) mapped into i by T_ij; a
    point violates when it lies in front of i's observed depth by more than ``tolerance + relative *
    depth``."""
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
    overlap = float(seen.sum() / max(len(p), 1))
    if seen.sum() < min_points:
        return Projection(overlap, 0.0)
    return Projection(overlap, float(np.mean(zq[seen] < z[seen] - tolerance - relative * z[seen])))


def check_pose(
    T_ij: np.ndarray, depth_i: np.ndarray, depth_j: np.ndarray, K: np.ndarray, max_depth: float
) -> Projection:
    """Both directions: the larger predicted overlap and the larger violating fraction."""
    a = project(T_ij, depth_i, depth_j, K, max_depth)
    b = project(np.linalg.inv(T_ij), depth_j, depth_i, K, max_depth)
    return Projection(max(a.overlap, b.overlap), max(a.violating, b.violating))
