"""Information matrices of pose-graph edges (rotation first, as Open3D and GTSAM order them)."""

from __future__ import annotations

import gtsam
import numpy as np

from ..config import GraphConfig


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


def inlier_weight(keypoints: int, objects: int, conf: GraphConfig) -> float:
    """Factor on an edge's information for ``conf.edge_weighting`` "inliers": its inliers (each
    matched object counting as ``edge_object_inliers``) over ``edge_inliers_ref``.

    ``edge_information`` fixes every edge's translation variance, so an edge carried by 15 matches
    weighed as much as one carried by 400; on fr3_cabinet58 their errors differ by that much
    (BENCHMARKS.md). Linear, as for independent points; the matches of one pair are correlated, which
    the tolerance ``edge_sigma_t`` (not the points' own noise) already stands for."""
    if conf.edge_weighting == "fixed":
        return 1.0
    return max(matched_evidence(keypoints, objects, conf), 1) / conf.edge_inliers_ref


def matched_evidence(keypoints: int, objects: int, conf: GraphConfig) -> int:
    """What an edge's matches count for: its keypoint inliers, a matched object as
    ``edge_object_inliers`` of them."""
    return keypoints + conf.edge_object_inliers * objects
