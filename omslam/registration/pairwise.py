"""Registering one frame pair: keypoints -> Kabsch filter -> Levenberg-Marquardt -> ICP."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from ..config import FeatureConfig, RegistrationConfig
from ..data.frame import Frame
from ..features import Features, match
from ..geometry import pose_error, rotation_angle_deg
from ..graph.information import point_information
from .energy import KeypointBlock, PoseVariable, Problem
from .icp import frame_cloud, icp
from .kabsch import kabsch_filter
from .lifting import lift_matches

CONTEXTS = ("pair", "odometry", "loop")
MIN_ICP_CORRESPONDENCES = 50  # fewer: the edge's information comes from the keypoint inliers


@dataclass
class FrameData:
    """A frame with what registration needs from it, computed once: features and an ICP cloud."""

    frame: Frame
    features: Features
    cloud: object  # open3d.geometry.PointCloud (voxelized, with normals)


def prepare_frame(frame: Frame, features: Features, conf: RegistrationConfig) -> FrameData:
    cloud = frame_cloud(frame.depth, frame.K, conf.icp_voxel, conf.icp_normal_radius, conf.icp_normal_nn,
                        conf.max_depth)
    return FrameData(frame, features, cloud)


@dataclass
class PairResult:
    """T_ij maps frame-j points into frame i. ``information`` [6 x 6] is rotation-first."""

    i: int
    j: int
    T_ij: np.ndarray
    success: bool
    reason: str = ""
    context: str = "pair"
    n_matches: int = 0
    n_valid_depth: int = 0
    inliers: dict = field(default_factory=dict)  # per energy term
    icp_fitness: float = 0.0
    icp_rmse: float = float("inf")
    icp_used: bool = False
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    used_objects: bool = False
    timings: dict = field(default_factory=dict)

    @property
    def translation(self) -> float:
        return float(np.linalg.norm(self.T_ij[:3, 3]))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["T_ij"] = self.T_ij.tolist()
        d["information"] = self.information.tolist()
        d["icp_rmse"] = None if not np.isfinite(self.icp_rmse) else self.icp_rmse
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PairResult":
        d = dict(d)
        d["T_ij"] = np.array(d["T_ij"])
        d["information"] = np.array(d["information"])
        d["icp_rmse"] = float("inf") if d["icp_rmse"] is None else d["icp_rmse"]
        return cls(**d)


def kabsch_threshold(conf: RegistrationConfig, context: str) -> float:
    return {"pair": conf.kabsch_pair, "odometry": conf.kabsch_odometry, "loop": conf.kabsch_loop}[context]


def _fail(i, j, reason, context, timings, **kw) -> PairResult:
    return PairResult(i, j, np.eye(4), False, reason, context, timings=timings, **kw)


def register_pair(a: FrameData, b: FrameData, feat_conf: FeatureConfig, conf: RegistrationConfig,
                  context: str = "pair", i: int | None = None, j: int | None = None) -> PairResult:
    """Relative pose of frame b (j) in frame a (i). Never raises on bad images: failures carry a reason."""
    i = a.frame.index if i is None else i
    j = b.frame.index if j is None else j
    timings = {}
    t0 = time.perf_counter()
    if len(a.features) == 0 or len(b.features) == 0:
        return _fail(i, j, "no keypoints in one of the images (no texture?)", context, timings)
    matches, _ = match(a.features, b.features, feat_conf.extractor)
    timings["match"] = time.perf_counter() - t0
    n_matches = len(matches)
    if n_matches < conf.min_inliers:
        return _fail(i, j, f"{n_matches} keypoint matches, {conf.min_inliers} needed", context, timings,
                     n_matches=n_matches)
    t0 = time.perf_counter()
    da = np.where(a.frame.depth < conf.max_depth, a.frame.depth, 0)
    db = np.where(b.frame.depth < conf.max_depth, b.frame.depth, 0)
    p_i, p_j, _ = lift_matches(a.features.keypoints, b.features.keypoints, matches, da, db, a.frame.K)
    n_valid = len(p_i)
    kab = kabsch_filter(p_j, p_i, kabsch_threshold(conf, context), conf.min_inliers, conf.degenerate_ratio,
                        conf.min_spread)
    timings["filter"] = time.perf_counter() - t0
    if not kab.success:
        reason = "no valid depth at the matches" if n_valid == 0 else f"Kabsch filter: {kab.reason}"
        return _fail(i, j, reason, context, timings, n_matches=n_matches, n_valid_depth=n_valid,
                     inliers={"keypoints": kab.n_inliers})
    t0 = time.perf_counter()
    problem = Problem()
    problem.add_variable("camera", PoseVariable(kab.T, conf.gn_rotation))
    kp = KeypointBlock(p_i[kab.inliers], p_j[kab.inliers])
    problem.add_block(kp)
    problem.solve_robust(tuple(conf.gn_reject), min_active=conf.min_inliers, iterations=conf.gn_iterations)
    T = problem.variables["camera"].matrix
    timings["gn"] = time.perf_counter() - t0
    result = PairResult(i, j, T, True, "", context, n_matches, n_valid, {"keypoints": kp.n_active}, timings=timings,
                        information=point_information(kp.p_i[kp.active].numpy()))
    if conf.icp:
        t0 = time.perf_counter()
        r = icp(b.cloud, a.cloud, T, conf.icp_max_correspondence)
        dt_cm, dr = pose_error(r.T, T)
        result.icp_fitness, result.icp_rmse = r.fitness, r.inlier_rmse
        if r.n_correspondences >= MIN_ICP_CORRESPONDENCES:
            result.information = r.information
        # ICP must not contradict the keypoints: trusted blindly it moved TUM fr1 pairs by 1 cm on
        # average away from ground truth (BENCHMARKS.md). Its pose is kept only inside the keypoint
        # pose's 95 % confidence region, so it refines pairs with few or noisy keypoints.
        agrees = _within_confidence(kp.p_j[kp.active].numpy(), kp.p_i[kp.active].numpy(), T, r.T,
                                    conf.icp_keypoint_noise)
        if (r.fitness >= conf.icp_min_fitness and dt_cm <= conf.icp_max_shift_m * 100
                and dr <= conf.icp_max_shift_deg and agrees):
            result.T_ij, result.icp_used = r.T, True
        timings["icp"] = time.perf_counter() - t0
    return result


CHI2_6DOF_95 = 12.59


def _within_confidence(src: np.ndarray, dst: np.ndarray, T_best: np.ndarray, T_other: np.ndarray,
                       min_sigma: float) -> bool:
    """Is T_other inside the 95 % confidence region of the least-squares pose T_best?

    Gauss-Newton model: SSE(T) - SSE(T_best) ~ sigma^2 chi^2(6), sigma^2 = SSE(T_best) / (3N - 6).
    """
    def sse(T: np.ndarray) -> float:
        return float(np.sum((src @ T[:3, :3].T + T[:3, 3] - dst) ** 2))

    dof = max(3 * len(src) - 6, 1)
    sigma2 = max(sse(T_best) / dof, min_sigma**2)
    return (sse(T_other) - sse(T_best)) / sigma2 <= CHI2_6DOF_95


def relative_motion(T: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of a relative pose."""
    return float(np.linalg.norm(T[:3, 3])), rotation_angle_deg(T[:3, :3])
