"""Aligning an estimated trajectory to ground truth before measuring ATE."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ALIGNMENTS = ("se3", "sim3", "origin", "none")


@dataclass(frozen=True)
class Alignment:
    """x_aligned = scale * R x + t. ``matrix`` is the 4x4 Sim(3) form, as evo stores it."""

    R: np.ndarray
    t: np.ndarray
    scale: float = 1.0

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.scale * self.R
        T[:3, 3] = self.t
        return T

    def apply_points(self, p: np.ndarray) -> np.ndarray:
        return self.scale * p @ self.R.T + self.t

    def apply_poses(self, P: np.ndarray) -> np.ndarray:
        """Aligned camera-to-world poses [N x 4 x 4]; rotation part stays orthonormal."""
        out = P.copy()
        out[:, :3, :3] = self.R @ P[:, :3, :3]
        out[:, :3, 3] = self.apply_points(P[:, :3, 3])
        return out


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> Alignment:
    """Closed-form least-squares fit dst ~ s R src + t (Umeyama 1991; Horn's solution without scale).

    src, dst: [N x 3] corresponding points.
    """
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / (xs**2).sum(1).mean()) if with_scale else 1.0
    t = mu_d - scale * R @ mu_s
    return Alignment(R, t, scale)


def umeyama_poses(est_poses: np.ndarray, gt_poses: np.ndarray, arm: float = 1.0) -> Alignment:
    """Rigid fit of whole poses [N x 4 x 4]: Umeyama on camera centres and the tips of their axes
    (``arm`` metres out). Positions alone leave the rotation undetermined for a short or straight
    path, which does not matter for ATE but does for anything seen from the cameras (meshes)."""

    def augmented(P):
        c = P[:, :3, 3]
        tips = [c + arm * P[:, :3, k] for k in range(3)]
        return np.concatenate([c, *tips])

    return umeyama(augmented(est_poses), augmented(gt_poses))


def align(est_poses: np.ndarray, gt_poses: np.ndarray, method: str = "se3") -> Alignment:
    """Alignment of matched poses [N x 4 x 4] by ``method`` (one of ALIGNMENTS)."""
    if method == "se3":
        return umeyama(est_poses[:, :3, 3], gt_poses[:, :3, 3])
    if method == "sim3":
        return umeyama(est_poses[:, :3, 3], gt_poses[:, :3, 3], with_scale=True)
    if method == "origin":
        # evo's --align_origin: the first estimated pose is moved onto the first reference pose.
        T = gt_poses[0] @ np.linalg.inv(est_poses[0])
        return Alignment(T[:3, :3], T[:3, 3])
    if method == "none":
        return Alignment(np.eye(3), np.zeros(3))
    raise ValueError(f"unknown alignment {method!r}; choose from {', '.join(ALIGNMENTS)}")
