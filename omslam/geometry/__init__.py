"""Rigid-body maths on 4x4 matrices and quaternions (x y z w, as in TUM files)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ t)


def relative(P_i: np.ndarray, P_j: np.ndarray) -> np.ndarray:
    """T_ij = inv(P_i) P_j: maps frame-j points into frame i (P are camera-to-world)."""
    return invert(P_i) @ P_j


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """[N x 4] or [4] quaternions (x y z w) to [N x 3 x 3] or [3 x 3] rotations."""
    return Rotation.from_quat(q_xyzw).as_matrix()


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotations to quaternions (x y z w) with w >= 0, so output is deterministic."""
    q = Rotation.from_matrix(R).as_quat()
    return np.where(q[..., 3:4] < 0, -q, q)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation, acos((tr R - 1) / 2), in degrees."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(translation error in cm, rotation error in degrees) between two relative poses."""
    dt = float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3])) * 100.0
    dr = rotation_angle_deg(T_est[:3, :3] @ T_gt[:3, :3].T)
    return dt, dr


def backproject(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (column u, row v) with depth z [N] to camera points [N x 3]: K^-1 [u z, v z, z]."""
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=-1)


def depth_to_points(depth: np.ndarray, K: np.ndarray, stride: int = 1) -> np.ndarray:
    """All valid depth pixels [H x W] (metres, 0 = invalid) to camera points [N x 3]."""
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    z = depth[::stride, ::stride]
    ok = z > 0
    return backproject(u[ok].astype(np.float64), v[ok].astype(np.float64), z[ok].astype(np.float64), K)
