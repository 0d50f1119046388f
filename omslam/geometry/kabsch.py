"""Procrustes (Kabsch) fits and the iterative Kabsch filter of BundleFusion/ObjectMatch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import make_pose


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rigid T (4x4) minimizing sum w |T src - dst|^2; src, dst [N x 3], N >= 3."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    H = (src - mu_s).T @ ((dst - mu_d) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return make_pose(R, mu_d - R @ mu_s)


def residuals(T: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1)


def degeneracy(points: np.ndarray, max_ratio: float, min_spread: float) -> str | None:
    """Why a point set cannot fix a rigid pose (collinear or tiny), or None if it can.

    Covariance eigenvalues l1 >= l2 >= l3: collinear when l1 / l2 > max_ratio (BundleFusion uses 100);
    tiny when the largest standard deviation is under ``min_spread`` metres.
    """
    if len(points) < 3:
        return "fewer than 3 points"
    ev = np.sort(np.linalg.eigvalsh(np.cov(points.T)))[::-1]
    if np.sqrt(max(ev[0], 0.0)) < min_spread:
        return f"points span under {min_spread * 100:.0f} cm"
    if ev[1] <= 0 or ev[0] / ev[1] > max_ratio:
        return "points are nearly collinear"
    return None


@dataclass
class KabschResult:
    T: np.ndarray  # maps src into dst
    inliers: np.ndarray  # [N] bool
    success: bool
    reason: str = ""

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def kabsch_filter(
    src: np.ndarray,
    dst: np.ndarray,
    threshold: float,
    min_inliers: int = 5,
    max_ratio: float = 100.0,
    min_spread: float = 0.02,
    drop_fraction: float = 0.1,
) -> KabschResult:
    """Fit, then drop the worst violators and refit until every residual is under ``threshold``.

    Worst-first removal (BundleFusion) survives outlier rates that removing every violator at once
    (the ObjectMatch release) does not: a contaminated first fit makes good matches violate too.
    ``drop_fraction`` of the violators (at least one) go per round, so rounds are O(log N).
    """
    n = len(src)
    keep = np.ones(n, bool)
    T = np.eye(4)
    if n < min_inliers:
        return KabschResult(T, np.zeros(n, bool), False, f"{n} matches, {min_inliers} needed")
    while True:
        idx = np.flatnonzero(keep)
        if len(idx) < max(min_inliers, 3):
            return KabschResult(
                T,
                np.zeros(n, bool),
                False,
                f"{len(idx)} matches agree within {threshold * 100:.0f} cm, {min_inliers} needed",
            )
        T = kabsch(src[idx], dst[idx])
        r = residuals(T, src[idx], dst[idx])
        bad = np.flatnonzero(r > threshold)
        if bad.size == 0:
            break
        k = max(1, int(np.ceil(drop_fraction * bad.size)))
        worst = bad[np.argsort(-r[bad], kind="stable")[:k]]
        keep[idx[worst]] = False
    why = degeneracy(dst[keep], max_ratio, min_spread)
    if why:
        return KabschResult(T, keep, False, f"degenerate matches: {why}")
    return KabschResult(T, keep, True)
