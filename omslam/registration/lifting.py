"""Lifting 2D keypoint matches to 3D with depth."""

from __future__ import annotations

import numpy as np

from ..geometry import backproject


def within_range(depth: np.ndarray, max_depth: float) -> np.ndarray:
    """The depth image with depth at or beyond ``max_depth`` set invalid (0)."""
    return np.where(depth < max_depth, depth, 0)


def depth_at(depth: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Depth at keypoints [N x 2] (x, y) by nearest lookup at (int(x), int(y)), as ObjectMatch does.

    Nearest, not bilinear: interpolating across a depth edge invents points between surfaces.
    Keypoints outside the image get depth 0 (invalid).
    """
    h, w = depth.shape
    u = np.floor(xy[:, 0]).astype(int)
    v = np.floor(xy[:, 1]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    z = np.zeros(len(xy), np.float64)
    z[inside] = depth[v[inside], u[inside]]
    return z


def lift_matches(
    kp_i: np.ndarray, kp_j: np.ndarray, matches: np.ndarray, depth_i: np.ndarray, depth_j: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3D points (p_i [M x 3], p_j [M x 3]) of matches with valid depth on both sides, and which matches."""
    a, b = kp_i[matches[:, 0]], kp_j[matches[:, 1]]
    za, zb = depth_at(depth_i, a), depth_at(depth_j, b)
    ok = (za > 0) & (zb > 0)
    ua, va = np.floor(a[ok, 0]), np.floor(a[ok, 1])
    ub, vb = np.floor(b[ok, 0]), np.floor(b[ok, 1])
    p_i = backproject(ua, va, za[ok], K)
    p_j = backproject(ub, vb, zb[ok], K)
    return p_i, p_j, np.flatnonzero(ok)
