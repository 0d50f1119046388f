"""Poses for every frame from a keyframe trajectory: slerp + linear within a bounded gap."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..geometry import make_pose
from ..trajectory import Trajectory


def interpolate_poses(traj: Trajectory, stamps: np.ndarray, max_gap: float, max_extrapolation: float = 0.02):
    """Camera-to-world poses at ``stamps`` [M] and a mask of which stamps got one.

    A stamp gets a pose if it lies between two trajectory stamps at most ``max_gap`` seconds apart,
    or within ``max_extrapolation`` of a trajectory stamp (then that pose is used as it is).
    """
    stamps = np.asarray(stamps, float)
    n = len(traj)
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    ok = np.zeros(len(stamps), bool)
    if n == 0:
        return poses, ok
    rots = Rotation.from_quat(traj.quats)
    k = np.searchsorted(traj.stamps, stamps, side="right") - 1  # traj.stamps[k] <= s < traj.stamps[k + 1]
    for m, s in enumerate(stamps):
        i = k[m]
        near = np.abs(traj.stamps - s).argmin()
        if abs(traj.stamps[near] - s) <= max_extrapolation:
            poses[m] = make_pose(rots[near].as_matrix(), traj.positions[near])
            ok[m] = True
            continue
        if i < 0 or i >= n - 1:
            continue
        t0, t1 = traj.stamps[i], traj.stamps[i + 1]
        if t1 - t0 > max_gap:
            continue
        a = (s - t0) / (t1 - t0)
        R = Slerp([t0, t1], rots[[i, i + 1]])([s])[0].as_matrix()
        poses[m] = make_pose(R, (1 - a) * traj.positions[i] + a * traj.positions[i + 1])
        ok[m] = True
    return poses, ok
