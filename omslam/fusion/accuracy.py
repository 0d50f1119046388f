"""Geometric accuracy of a reconstruction against a reference (both as point sets)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def compare_points(est: np.ndarray, ref: np.ndarray, threshold: float = 0.05) -> dict:
    """est, ref [N x 3]: accuracy (est -> ref), completeness (ref -> est), Chamfer, F-score at ``threshold``."""
    d_acc = cKDTree(ref).query(est, workers=-1)[0]
    d_comp = cKDTree(est).query(ref, workers=-1)[0]
    precision = float((d_acc < threshold).mean())
    recall = float((d_comp < threshold).mean())
    f = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return {
        "accuracy_mean_m": float(d_acc.mean()),
        "accuracy_median_m": float(np.median(d_acc)),
        "completeness_mean_m": float(d_comp.mean()),
        "completeness_median_m": float(np.median(d_comp)),
        "chamfer_m": float(d_acc.mean() + d_comp.mean()),
        "precision": precision,
        "recall": recall,
        "fscore": f,
        "threshold_m": threshold,
        "points_est": int(len(est)),
        "points_ref": int(len(ref)),
    }
