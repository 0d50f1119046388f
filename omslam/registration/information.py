"""Information of point-to-point terms (rotation first, as Open3D's ICP information)."""

from __future__ import annotations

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
    J = np.stack(
        [
            np.stack([zero, z, -y, one, zero, zero], 1),
            np.stack([-z, zero, x, zero, one, zero], 1),
            np.stack([y, -x, zero, zero, zero, one], 1),
        ],
        1,
    ).reshape(-1, 6)
    return J.T @ J
