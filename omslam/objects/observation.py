"""One detected object in one frame, and the NOC-depth correspondences it contributes.

A NOC is the object-frame point divided by the object's extent, in [-0.5, 0.5]^3; the object
point is NOC * |scale|.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry import backproject
from ..geometry.kabsch import kabsch, kabsch_filter

GRID = 32


def mask_box(mask: np.ndarray) -> np.ndarray:
    """Box (x0, y0, x1, y1) of a non-empty [H x W] mask in pixel edges: x1, y1 exclusive."""
    v, u = np.nonzero(mask)
    return np.array([u.min(), v.min(), u.max() + 1, v.max() + 1], float)


@dataclass
class ObjectObservation:
    """cls: class name; mask [H x W] bool; noc [H x W x 3] (valid inside the mask) or None when the
    NOCs come as a grid; scale (3); symmetry: none | 2-fold | 4-fold | infinite; embedding [D] or
    None; instance: ground-truth id or None. A network predicts NOCs on a 32 x 32 lattice over its
    box: grid_uv [M x 2] pixel coordinates (u, v) and grid_noc [M x 3] (zero = not on the object)."""

    cls: str
    class_id: int
    mask: np.ndarray
    noc: np.ndarray | None
    scale: np.ndarray
    symmetry: str = "none"
    embedding: np.ndarray | None = None
    score: float = 1.0
    instance: int | None = None
    grid_uv: np.ndarray | None = None
    grid_noc: np.ndarray | None = None
    # filled by ``sample``:
    points_noc: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [K x 3]
    points_cam: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [K x 3] back-projected depth
    pose: np.ndarray | None = None  # 4x4 object -> camera from the intra-frame Procrustes fit

    @property
    def box(self) -> tuple[int, int, int, int]:
        """Inclusive pixel bounds (u0, v0, u1, v1) of the mask."""
        x0, y0, x1, y1 = mask_box(self.mask)
        return int(x0), int(y0), int(x1) - 1, int(y1) - 1

    @property
    def n_points(self) -> int:
        return len(self.points_noc)


def grid_sample(obs: ObjectObservation, depth: np.ndarray, K: np.ndarray, grid: int = GRID):
    """NOC and camera points on a ``grid`` x ``grid`` lattice over the box; pixels with zero NOC,
    outside the mask or with invalid depth are dropped. Returns (noc [K x 3], points [K x 3])."""
    if obs.grid_uv is not None:
        return _predicted_grid(obs, depth, K)
    if not obs.mask.any():
        return np.zeros((0, 3)), np.zeros((0, 3))
    u0, v0, u1, v1 = obs.box
    us = np.unique(np.round(np.linspace(u0, u1, grid)).astype(int))
    vs = np.unique(np.round(np.linspace(v0, v1, grid)).astype(int))
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    uu, vv = uu.ravel(), vv.ravel()
    z = depth[vv, uu].astype(np.float64)
    assert obs.noc is not None  # an observation has a NOC image or a NOC grid
    noc = obs.noc[vv, uu].astype(np.float64)
    ok = obs.mask[vv, uu] & (z > 0) & np.any(noc != 0, axis=1)
    pts = backproject(uu[ok].astype(float), vv[ok].astype(float), z[ok], K)
    return noc[ok], pts


def _predicted_grid(obs: ObjectObservation, depth: np.ndarray, K: np.ndarray):
    """A network's lattice: depth at the nearest integer pixel of each cell centre."""
    h, w = depth.shape
    assert obs.grid_uv is not None and obs.grid_noc is not None
    uu = np.clip(np.floor(obs.grid_uv[:, 0]).astype(int), 0, w - 1)
    vv = np.clip(np.floor(obs.grid_uv[:, 1]).astype(int), 0, h - 1)
    z = depth[vv, uu].astype(np.float64)
    noc = obs.grid_noc.astype(np.float64)
    ok = (z > 0) & np.any(noc != 0, axis=1)
    return noc[ok], backproject(uu[ok].astype(float), vv[ok].astype(float), z[ok], K)


def procrustes_filter(
    noc: np.ndarray, pts: np.ndarray, scale: np.ndarray, threshold: float = 0.20, min_points: int = 15
):
    """Fit NOC * scale -> depth points rigidly, dropping points with error > threshold until stable.
    Returns (keep mask, object->camera pose) or (None, None) if fewer than ``min_points`` survive."""
    if len(noc) < min_points:
        return None, None
    obj = noc * np.abs(scale)
    res = kabsch_filter(obj, pts, threshold, min_points, max_ratio=1e9, min_spread=0.0, drop_fraction=1.0)
    if not res.success:
        return None, None
    return res.inliers, kabsch(obj[res.inliers], pts[res.inliers])


def sample(
    obs: ObjectObservation, depth: np.ndarray, K: np.ndarray, threshold: float = 0.20, min_points: int = 15
) -> bool:
    """Grid-sample and Procrustes-filter ``obs`` in place; False when the instance is dropped."""
    noc, pts = grid_sample(obs, depth, K)
    keep, pose = procrustes_filter(noc, pts, obs.scale, threshold, min_points)
    if keep is None:
        obs.points_noc, obs.points_cam, obs.pose = np.zeros((0, 3)), np.zeros((0, 3)), None
        return False
    obs.points_noc, obs.points_cam, obs.pose = noc[keep], pts[keep], pose
    return True
