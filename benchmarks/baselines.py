"""Off-the-shelf baselines on the same frames omslam runs on (benchmark only, not part of omslam).

- ``o3d-odometry``: Open3D RGB-D odometry (hybrid photometric + geometric term), frame to frame.
- ``o3d-multiway``: Open3D multiway registration, the paper's "Redwood" row: FPFH + RANSAC global
  registration of every pair, ICP refinement, a pose graph with odometry and loop-closure edges,
  and ``global_optimization`` (line process).
Each returns camera-to-world poses [N x 4 x 4] for the frames of the sequence given.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from omslam.data.frame import Sequence


def _rgbd(frame, depth_max=4.0):
    color = o3d.geometry.Image(np.ascontiguousarray(frame.color))
    depth = o3d.geometry.Image(np.ascontiguousarray(frame.depth.astype(np.float32)))
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        color, depth, depth_scale=1.0, depth_trunc=depth_max, convert_rgb_to_intensity=True
    )


def _intrinsic(seq: Sequence, frame):
    h, w = frame.depth.shape
    K = seq.K
    return o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])


def o3d_odometry(seq: Sequence) -> np.ndarray:
    frames = [seq[k] for k in range(len(seq))]
    intr = _intrinsic(seq, frames[0])
    opt = o3d.pipelines.odometry.OdometryOption(depth_max=4.0)
    poses = [np.eye(4)]
    prev = _rgbd(frames[0])
    for f in frames[1:]:
        cur = _rgbd(f)
        ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
            cur, prev, intr, np.eye(4), o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(), opt
        )
        poses.append(poses[-1] @ (T if ok else np.eye(4)))
        prev = cur
    return np.stack(poses)


def o3d_multiway(seq: Sequence, voxel: float = 0.05) -> np.ndarray:
    reg = o3d.pipelines.registration
    clouds, feats = [], []
    for k in range(len(seq)):
        f = seq[k]
        pcd = o3d.geometry.PointCloud.create_from_rgbd_image(_rgbd(f), _intrinsic(seq, f))
        pcd = pcd.voxel_down_sample(voxel)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        clouds.append(pcd)
        feats.append(reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)))
    n = len(clouds)
    graph = reg.PoseGraph()
    odom = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(odom))
    o3d.utility.random.seed(0)
    for s in range(n):
        for t in range(s + 1, n):
            res = reg.registration_ransac_based_on_feature_matching(
                clouds[t],
                clouds[s],
                feats[t],
                feats[s],
                True,
                1.4 * voxel,
                reg.TransformationEstimationPointToPoint(False),
                3,
                [
                    reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                    reg.CorrespondenceCheckerBasedOnDistance(1.4 * voxel),
                ],
                reg.RANSACConvergenceCriteria(100000, 0.999),
            )
            T = res.transformation
            if t != s + 1 and (np.allclose(T, np.eye(4))):
                continue
            icp = reg.registration_icp(clouds[t], clouds[s], 1.4 * voxel, T, reg.TransformationEstimationPointToPlane())
            T = icp.transformation
            info = reg.get_information_matrix_from_point_clouds(clouds[t], clouds[s], 1.4 * voxel, T)
            if t == s + 1:
                odom = odom @ np.asarray(T)
                graph.nodes.append(reg.PoseGraphNode(odom))
                graph.edges.append(reg.PoseGraphEdge(s, t, T, info, uncertain=False))
            elif info[5, 5] / min(len(clouds[s].points), len(clouds[t].points)) >= 0.3:
                graph.edges.append(reg.PoseGraphEdge(s, t, T, info, uncertain=True))
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=1.4 * voxel,
        edge_prune_threshold=0.25,
        preference_loop_closure=0.1,
        reference_node=0,
    )
    reg.global_optimization(
        graph, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), option
    )
    return np.stack([np.asarray(node.pose) for node in graph.nodes])
