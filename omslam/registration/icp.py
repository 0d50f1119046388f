"""ICP refinement with Open3D (point-to-plane), with fitness, RMSE and the 6x6 information matrix."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from ..geometry import depth_to_points


def frame_cloud(
    depth: np.ndarray,
    K: np.ndarray,
    voxel: float,
    normal_radius: float,
    normal_nn: int,
    max_depth: float = 4.0,
    pixel_stride: int = 2,
) -> o3d.geometry.PointCloud:
    """Voxel-downsampled cloud with normals of one depth image (built once per frame)."""
    d = np.where(depth < max_depth, depth, 0)
    pts = depth_to_points(d, K, stride=pixel_stride)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc = pc.voxel_down_sample(voxel)
    if len(pc.points) >= 3:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=normal_nn))
        # Normals must face the camera for point-to-plane terms to be consistent between frames.
        pc.orient_normals_towards_camera_location(np.zeros(3))
    return pc


@dataclass
class IcpResult:
    T: np.ndarray  # maps source (frame j) into target (frame i)
    fitness: float  # fraction of source points with a correspondence
    inlier_rmse: float
    information: np.ndarray  # [6 x 6], rotation first (Open3D and GTSAM order)
    n_correspondences: int


def icp(
    source: o3d.geometry.PointCloud,
    target: o3d.geometry.PointCloud,
    init: np.ndarray,
    max_correspondence: float,
    iterations: int = 30,
) -> IcpResult:
    if len(source.points) < 10 or len(target.points) < 10:
        return IcpResult(init, 0.0, float("inf"), np.zeros((6, 6)), 0)
    reg = o3d.pipelines.registration.registration_icp(
        source,
        target,
        max_correspondence,
        init,
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
    )
    T = np.asarray(reg.transformation).copy()
    info = np.asarray(
        o3d.pipelines.registration.get_information_matrix_from_point_clouds(source, target, max_correspondence, T)
    ).copy()
    return IcpResult(T, float(reg.fitness), float(reg.inlier_rmse), info, len(reg.correspondence_set))
