"""Information matrices of pose-graph edges (rotation first, as Open3D and GTSAM order them)."""

from __future__ import annotations

import gtsam
import numpy as np


def point_information(points: np.ndarray) -> np.ndarray:
    """Gauss-Newton information [6 x 6] of point-to-point terms at ``points`` [N x 3] for a left
    perturbation exp(xi) T: d(R p + t) = [-[p]x, I] xi (the form Open3D's ICP information has)."""
    p = np.asarray(points, float).reshape(-1, 3)
    info = np.zeros((6, 6))
    if len(p) == 0:
        return info
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    zero, one = np.zeros_like(x), np.ones_like(x)
    # J rows for each point: [-[p]x | I]
    J = np.stack([
        np.stack([zero, z, -y, one, zero, zero], 1),
        np.stack([-z, zero, x, zero, one, zero], 1),
        np.stack([y, -x, zero, zero, zero, one], 1),
    ], 1).reshape(-1, 6)
    return J.T @ J


def edge_information(info_left: np.ndarray, T_ij: np.ndarray, sigma_t: float) -> np.ndarray:
    """Information of a BetweenFactor on T_ij from an information in the frame of i (Open3D's, left).

    GTSAM perturbs on the right (T exp(xi)): xi_left = Ad(T) xi_right, so I_right = Ad^T I_left Ad.
    The scale is set by a physical tolerance: the translation block's mean variance becomes
    ``sigma_t``^2, because ICP's raw information counts correlated correspondences as independent.
    """
    Ad = gtsam.Pose3(T_ij).AdjointMap()
    info = Ad.T @ info_left @ Ad
    info = 0.5 * (info + info.T)
    tt = np.trace(info[3:, 3:])
    if not np.isfinite(tt) or tt <= 0:
        return np.diag([1 / 0.05**2] * 3 + [1 / sigma_t**2] * 3)
    info = info * (3.0 / (sigma_t**2 * tt))
    return info + 1e-6 * np.eye(6)


