"""The refinement's dense term: point-to-plane residuals between the depth of overlapping keyframes,
re-associated at the current poses (BundleFusion's geometric term, on the accepted edges).

For an accepted edge (i, j), each sampled point p of keyframe i is moved into keyframe j by the two
poses being solved, x = P_j^-1 P_i p, and paired with the nearest sampled point q of keyframe j
within ``max_distance`` whose normal n is within ``max_angle_deg`` of the moved point's; its
residual is n . (x - q), metres along the surface normal. The pairing is fixed within a solve and
made again at the next solve's start, from that solve's poses, as ICP's is. Within a solve an
edge's pairs are one between factor (``summary``), so the solver's cost stays that of the edges;
each pair's robust weight is set where it is paired (Huber at the term's noise).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from ..config import DenseNoise
from .robust import HUBER_K


@dataclass
class DenseCloud:
    """A keyframe's sampled depth: ``points`` [N x 3] and unit ``normals`` [N x 3] facing the camera,
    both in the keyframe's camera frame."""

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree = field(init=False, repr=False)

    def __post_init__(self):
        assert self.points.shape == self.normals.shape and self.points.shape[1:] == (3,)
        self.tree = cKDTree(self.points) if len(self.points) else cKDTree(np.zeros((1, 3)))


def sampled(points: np.ndarray, normals: np.ndarray, count: int) -> DenseCloud:
    """At most ``count`` of a keyframe's points with their normals, at even steps through the
    cloud's order (deterministic)."""
    if len(points) > count:
        keep = np.linspace(0, len(points) - 1, count).round().astype(int)
        points, normals = points[keep], normals[keep]
    return DenseCloud(np.asarray(points, float), np.asarray(normals, float))


@dataclass
class Pairing:
    """An edge's dense pairs at one solve: ``p`` [M x 3] in keyframe i, ``q`` and ``n`` [M x 3] in
    keyframe j, ``w`` [M] each pair's weight (robust, over its noise scale squared), ``scale`` [M]
    its noise in units of the term's noise at 1 m (``pair``)."""

    i: int
    j: int
    p: np.ndarray
    q: np.ndarray
    n: np.ndarray
    w: np.ndarray
    scale: np.ndarray


def pair(
    i: int,
    j: int,
    src: DenseCloud,
    dst: DenseCloud,
    T_ji: np.ndarray,
    max_distance: float,
    max_angle_deg: float,
    sigma: float,
    noise: DenseNoise = "constant",
) -> Pairing:
    """The pairs of keyframe i's points with keyframe j's at ``T_ji`` (maps i's points into j), each
    weighted by Huber at its noise on its point-to-plane residual. The noise is ``sigma`` (m), or
    with ``noise`` "depth" ``sigma`` at 1 m growing with the square of the two points' depths (their
    mean), as a depth sensor's does."""
    moved = src.points @ T_ji[:3, :3].T + T_ji[:3, 3]
    turned = src.normals @ T_ji[:3, :3].T
    dist, idx = dst.tree.query(moved, distance_upper_bound=max_distance)
    ok = np.isfinite(dist) & (idx < len(dst.points))
    idx = np.where(ok, idx, 0)
    ok &= np.einsum("ij,ij->i", turned, dst.normals[idx]) >= np.cos(np.radians(max_angle_deg))
    p, q, n = src.points[ok], dst.points[idx[ok]], dst.normals[idx[ok]]
    scale = (p[:, 2] ** 2 + q[:, 2] ** 2) / 2 if noise == "depth" else np.ones(len(p))
    r = np.abs(np.einsum("ij,ij->i", moved[ok] - q, n)) / scale
    w = np.minimum(1.0, HUBER_K * sigma / np.maximum(r, 1e-12)) / scale**2
    return Pairing(i, j, p, q, n, w, scale)


def residuals(pairing: Pairing, P_i: np.ndarray, P_j: np.ndarray) -> np.ndarray:
    """[M] point-to-plane residuals (m) of ``pairing`` at the camera-to-world poses P_i, P_j."""
    return rows(pairing, np.linalg.solve(P_j, P_i))[0]


def rows(pairing: Pairing, T_ji: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pairs' residuals [M] at ``T_ji`` and their derivatives [M x 6] in the tangent of T_ji
    (GTSAM's Pose3: rotation first, the perturbation on the right, T_ji Exp(xi)): for
    x = R p + t and m = R^T n, the row is (p x m, m)."""
    R, t = T_ji[:3, :3], T_ji[:3, 3]
    x = pairing.p @ R.T + t
    m = pairing.n @ R
    return np.einsum("ij,ij->i", x - pairing.q, pairing.n), np.hstack([np.cross(pairing.p, m), m])


def summary(pairing: Pairing, T_ji: np.ndarray, sigma: float, iterations: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """The pairs' weighted point-to-plane energy, sum w r^2 / sigma^2, as a function of the
    relative pose: its minimum T* (Gauss-Newton from ``T_ji``) and its Gauss-Newton Hessian H
    [6 x 6] there, so that the energy is (xi^T H xi) for T* Exp(xi), up to terms of third order.
    That is a between factor on (j, i) at T* with information H: the pairs' whole say about the
    two poses, at the cost of one factor of 6 rows (a factor of the pairs' own rows, one Python
    call each in every iteration, made the refinement 2.5 times as slow). Directions the pairs
    leave free (one plane: a slide along it) have no information."""
    w = pairing.w / sigma**2
    T = T_ji.copy()
    for _ in range(iterations):
        r, J = rows(pairing, T)
        H = J.T @ (w[:, None] * J)
        step = -np.linalg.lstsq(H, J.T @ (w * r), rcond=1e-10)[0]
        T = T @ se3_exp(step)
        if np.abs(step).max() < 1e-10:
            break
    _, J = rows(pairing, T)
    return T, J.T @ (w[:, None] * J)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exp of xi = (rotation, translation) as GTSAM's Pose3 retracts it (the rotation by Rodrigues,
    the translation rotated along)."""
    return np.asarray(gtsam.Pose3.Expmap(np.asarray(xi, float)).matrix())
