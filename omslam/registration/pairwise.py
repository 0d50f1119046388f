"""Registering one frame pair: keypoints -> Kabsch filter -> Levenberg-Marquardt -> ICP."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

from ..config import FeatureConfig, RegistrationConfig
from ..data.frame import Frame
from ..features import Features, match
from ..geometry import pose_error
from ..geometry.kabsch import KabschResult, kabsch_filter
from .energy import KeypointBlock, ObjectBlock, ObjectVariable, PoseVariable, Problem
from .icp import frame_cloud, icp
from .information import point_information
from .lifting import lift_matches, within_range
from .verify import check_pose

Context = Literal["pair", "odometry", "loop"]  # an isolated pair, consecutive keyframes, a loop closure
# Fraction of the Kabsch filter's violators dropped per refit, by registration.kabsch_removal.
KABSCH_DROP_FRACTION = {"worst_first": 0.1, "all_at_once": 1.0}


@dataclass
class FrameData:
    """A frame with what registration needs from it, computed once: features, an ICP cloud and,
    with the object term, its sampled and filtered object observations."""

    frame: Frame
    features: Features
    cloud: object  # open3d.geometry.PointCloud (voxelized, with normals)
    objects: list | None = None


def prepare_frame(frame: Frame, features: Features, conf: RegistrationConfig, objects: list | None = None) -> FrameData:
    cloud = frame_cloud(
        frame.depth, frame.K, conf.icp_voxel, conf.icp_normal_radius, conf.icp_normal_nn, conf.max_depth
    )
    if objects is not None:
        from ..objects.observation import sample

        objects = [
            o for o in objects if sample(o, frame.depth, frame.K, conf.object_procrustes, conf.object_min_points)
        ]
    return FrameData(frame, features, cloud, objects)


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
    inliers: dict = field(default_factory=dict)  # per energy term (keypoints: _support's count)
    icp_fitness: float = 0.0
    icp_rmse: float = float("inf")
    icp_used: bool = False
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    used_objects: bool = False
    free_space: float = 0.0  # fraction of points violating the other frame's free space
    overlap: float = 0.0  # fraction of points the pose puts on the other frame's observed depth
    objects: list = field(default_factory=list)  # per matched object: class, extent, depth in each frame
    # The matches behind the pose (_support's), for the global refinement: [keypoint in i, in j].
    keypoint_pairs: list = field(default_factory=list)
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
    def from_dict(cls, d: dict) -> PairResult:
        d = dict(d)
        d["T_ij"] = np.array(d["T_ij"])
        d["information"] = np.array(d["information"])
        d["icp_rmse"] = float("inf") if d["icp_rmse"] is None else d["icp_rmse"]
        return cls(**d)


def kabsch_threshold(conf: RegistrationConfig, context: str) -> float:
    return {"pair": conf.kabsch_pair, "odometry": conf.kabsch_odometry, "loop": conf.kabsch_loop}[context]


def _fail(i, j, reason, context, timings, **kw) -> PairResult:
    return PairResult(i, j, np.eye(4), False, reason, context, timings=timings, **kw)


@dataclass
class KeypointMatches:
    """Matched keypoints lifted to 3D: ``p_i``/``p_j`` [M x 3] of the matches with valid depth,
    ``pairs`` [M x 2] their keypoint indices in frame i and j, and the Kabsch filter's result
    (None when nothing was matched)."""

    p_i: np.ndarray | None = None
    p_j: np.ndarray | None = None
    pairs: np.ndarray | None = None
    kab: KabschResult | None = None
    n_matches: int = 0
    reason: str = ""

    @property
    def n_valid(self) -> int:
        return 0 if self.p_i is None else len(self.p_i)

    @property
    def ok(self) -> bool:
        return self.kab is not None and self.kab.success


def _keypoints(
    a: FrameData, b: FrameData, feat_conf: FeatureConfig, conf: RegistrationConfig, context: str, timings: dict
) -> KeypointMatches:
    """Matched, lifted and Kabsch-filtered keypoints."""
    if not conf.use_keypoints:
        return KeypointMatches(reason="keypoints disabled")
    if len(a.features) == 0 or len(b.features) == 0:
        return KeypointMatches(reason="no keypoints in one of the images (no texture?)")
    t0 = time.perf_counter()
    matches, _ = match(a.features, b.features, feat_conf)
    timings["match"] = time.perf_counter() - t0
    n_matches = len(matches)
    if n_matches < conf.min_inliers:
        return KeypointMatches(n_matches=n_matches, reason=f"{n_matches} keypoint matches, {conf.min_inliers} needed")
    t0 = time.perf_counter()
    da, db = within_range(a.frame.depth, conf.max_depth), within_range(b.frame.depth, conf.max_depth)
    p_i, p_j, valid = lift_matches(a.features.keypoints, b.features.keypoints, matches, da, db, a.frame.K)
    kab = kabsch_filter(
        p_j,
        p_i,
        kabsch_threshold(conf, context),
        conf.min_inliers,
        conf.degenerate_ratio,
        conf.min_spread,
        drop_fraction=KABSCH_DROP_FRACTION[conf.kabsch_removal],
    )
    timings["filter"] = time.perf_counter() - t0
    reason = ""
    if not kab.success:
        reason = "no valid depth at the matches" if len(p_i) == 0 else f"Kabsch filter: {kab.reason}"
    return KeypointMatches(p_i, p_j, np.asarray(matches)[valid], kab, n_matches, reason)


def _object_matches(a: FrameData, b: FrameData, conf: RegistrationConfig, context: str, keypoints_ok: bool):
    """Top matches of the two frames' objects; thresholds widen only when keypoints gave nothing."""
    if not a.objects or not b.objects:
        return []
    from ..objects.matching import match_objects

    base = conf.object_threshold_loop if context == "loop" else conf.object_threshold_pair
    steps = [base] if keypoints_ok else [base] + [w for w in conf.object_threshold_widening if w > base]
    for thr in steps:
        found = match_objects(
            a.objects, b.objects, thr, conf.object_max_scale_ratio, conf.object_use_symmetric, conf.object_top_k
        )
        if found:
            return found
    return []


def _joint_problem(a: FrameData, b: FrameData, p_i, p_j, kab, obj_matches: list, conf: RegistrationConfig):
    """The energy of the pair: a camera pose from Kabsch (or the first object match), the keypoint
    inliers and a 9-DoF variable per matched object; with ``object_init`` zero everything starts at
    zero as in the release (camera and objects at the identity, scales 1). Returns (problem,
    keypoint block or None, [(object block, its observation in a)])."""
    if conf.object_init == "zero":
        T0 = np.eye(4)
    elif kab is not None and kab.success:
        T0 = kab.T
    else:
        m = obj_matches[0]
        assert a.objects is not None and b.objects is not None  # matches exist only between observed objects
        T0 = a.objects[m.a].pose @ np.linalg.inv(b.objects[m.b].pose)
    problem = Problem()
    problem.add_variable("camera", PoseVariable(T0, conf.gn_rotation))
    kp = None
    if kab is not None and kab.success:
        kp = KeypointBlock(p_i[kab.inliers], p_j[kab.inliers])
        problem.add_block(kp)
    obj_blocks = []
    for k, m in enumerate(obj_matches):
        assert a.objects is not None and b.objects is not None
        oa, ob = a.objects[m.a], b.objects[m.b]
        name = f"object{k}"
        if conf.object_init == "zero":
            problem.add_variable(name, ObjectVariable(np.eye(4), np.ones(3), conf.gn_rotation))
        else:
            problem.add_variable(name, ObjectVariable(oa.pose, np.abs(oa.scale), conf.gn_rotation))
        blk = ObjectBlock(
            oa.points_noc,
            oa.points_cam,
            ob.points_noc,
            ob.points_cam,
            name,
            conf.object_weight,
            reject_floor=conf.object_reject_floor,
        )
        problem.add_block(blk)
        obj_blocks.append((blk, oa))
    return problem, kp, obj_blocks


def _solved(a: FrameData, b: FrameData, p_i, p_j, kab, obj_matches: list, conf: RegistrationConfig):
    """The joint problem, solved with the residual-rejection schedule (``kab`` None: objects alone)."""
    problem, kp, obj_blocks = _joint_problem(a, b, p_i, p_j, kab, obj_matches, conf)
    problem.solve_robust(
        tuple(conf.gn_reject),
        min_active=conf.min_inliers,
        tighter={KeypointBlock.name: tuple(conf.gn_reject_keypoints)},
        tighter_min_active=conf.gn_reject_keypoints_min,
        iterations=conf.gn_iterations,
    )
    return problem, kp, obj_blocks


def _support(problem: Problem, kp: KeypointBlock, conf: RegistrationConfig) -> np.ndarray:
    """[N] bool: the keypoint matches the final pose explains within the shared cut (gn_reject's
    last distance), the evidence an edge's weight, the graph's inlier thresholds and ICP's
    confidence test count. The keypoint-only tightening removes matches from the solve, not from
    the evidence: counted from the trimmed set, ICP's confidence region shrank and good ICP poses
    were refused (BENCHMARKS.md, 2026-12-14)."""
    if not conf.gn_reject or not conf.gn_reject_keypoints:
        return kp.active
    return kp.active | (kp.errors(problem.current_values()) <= min(conf.gn_reject))


def _support_pairs(km: KeypointMatches, support: np.ndarray) -> list[list[int]]:
    """The keypoint indices [[in i, in j], ...] of the support matches (the keypoint block holds
    the Kabsch inliers, in order)."""
    assert km.pairs is not None and km.kab is not None
    return km.pairs[km.kab.inliers][support].astype(int).tolist()


def _objects_alone_if_better(joint, solve_alone, a: FrameData, b: FrameData, conf: RegistrationConfig):
    """The joint solution (started from Kabsch), or the objects' alone (``solve_alone()``) where the
    other frame's free space contradicts that pose by ``object_alone_margin`` less. At low overlap a
    handful of wrong keypoint matches outweigh every object point (each term sums to its weight, the
    keypoints' 100 times the objects'), and the joint pose follows them (BENCHMARKS.md, furnished
    rooms). Solved alone only where the joint pose is contradicted by more than the margin: nothing
    can beat it by the margin otherwise, and the second solve would double the energy's cost."""

    def violating(solved) -> float:
        T = solved[0].variables["camera"].matrix
        return check_pose(T, a.frame.depth, b.frame.depth, a.frame.K, conf.max_depth).violating

    v_joint = violating(joint)
    if v_joint <= conf.object_alone_margin:
        return joint
    alone = solve_alone()
    return alone if violating(alone) < v_joint - conf.object_alone_margin else joint


def _object_summaries(problem: Problem, obj_blocks: list, T: np.ndarray) -> list[dict]:
    """Per matched object: class, optimized extent and depth in each frame (for the paper's filters)."""
    out = []
    for blk, oa in obj_blocks:
        var = problem.variables[blk.variable]
        assert isinstance(var, ObjectVariable)
        t_o = var.matrix[:3, 3]
        t_in_j = np.linalg.inv(T)[:3, :3] @ t_o + np.linalg.inv(T)[:3, 3]
        out.append(
            {
                "class": oa.cls,
                "instance": oa.instance,
                "extent": np.abs(var.scale).tolist(),
                "z_i": float(t_o[2]),
                "z_j": float(t_in_j[2]),
                "points": blk.n_active,
            }
        )
    return out


def _refine_with_icp(
    result: PairResult, a: FrameData, b: FrameData, kp, support: np.ndarray | None, conf: RegistrationConfig
) -> None:
    T = result.T_ij
    r = icp(b.cloud, a.cloud, T, conf.icp_max_correspondence)
    dt_cm, dr = pose_error(r.T, T)
    result.icp_fitness, result.icp_rmse = r.fitness, r.inlier_rmse
    if r.n_correspondences >= conf.icp_min_correspondences:
        result.information = r.information
    # ICP must not contradict the keypoints: trusted blindly it moved TUM fr1 pairs by 1 cm on
    # average away from ground truth (BENCHMARKS.md). Its pose is kept only inside the keypoint
    # pose's 95 % confidence region, so it refines pairs with few or noisy keypoints.
    agrees = kp is None or _within_confidence(kp.p_j[support], kp.p_i[support], T, r.T, conf.icp_keypoint_noise)
    if r.fitness >= conf.icp_min_fitness and dt_cm <= conf.icp_max_shift_m * 100 and dr <= conf.icp_max_shift_deg:
        if agrees:
            result.T_ij, result.icp_used = r.T, True


def _verify(result: PairResult, a: FrameData, b: FrameData, conf: RegistrationConfig) -> None:
    """The overlap the pose predicts, and the free-space check that fails it."""
    check = check_pose(result.T_ij, a.frame.depth, b.frame.depth, a.frame.K, conf.max_depth)
    result.free_space, result.overlap = check.violating, check.overlap
    if result.free_space > conf.max_free_space_violation:
        result.success = False
        result.reason = (
            f"geometric check: {100 * result.free_space:.0f} % of the points lie in space the "
            f"other frame saw empty (> {100 * conf.max_free_space_violation:.0f} %)"
        )


def _solved_result(i: int, j: int, context: str, km: KeypointMatches, solved, conf: RegistrationConfig, timings):
    """The PairResult of a solved joint problem (before ICP and the free-space check), with the
    keypoint block and its support matches ([N] bool, None without keypoints) that ICP needs."""
    problem, kp, obj_blocks = solved
    T = problem.variables["camera"].matrix
    support = _support(problem, kp, conf) if kp else None
    inliers = {"keypoints": int(support.sum()) if support is not None else 0}
    obj_blocks = [(blk, oa) for blk, oa in obj_blocks if blk.n_active > 0]  # dropped: contradicted by the rest
    if obj_blocks:
        inliers["objects"] = sum(blk.n_active for blk, _ in obj_blocks)
    info_points = kp.p_i[kp.active] if kp else np.concatenate([blk.d[~blk.in_j & blk.active] for blk, _ in obj_blocks])
    result = PairResult(
        i,
        j,
        T,
        True,
        "",
        context,
        km.n_matches,
        km.n_valid,
        inliers,
        timings=timings,
        information=point_information(info_points),
        used_objects=bool(obj_blocks),
    )
    result.objects = _object_summaries(problem, obj_blocks, T)
    if support is not None:
        result.keypoint_pairs = _support_pairs(km, support)
    return result, kp, support


def register_pair(
    a: FrameData,
    b: FrameData,
    feat_conf: FeatureConfig,
    conf: RegistrationConfig,
    context: str = "pair",
    i: int | None = None,
    j: int | None = None,
) -> PairResult:
    """Relative pose of frame b (j) in frame a (i). Never raises on bad images: failures carry a reason."""
    i = a.frame.index if i is None else i
    j = b.frame.index if j is None else j
    timings: dict[str, float] = {}
    km = _keypoints(a, b, feat_conf, conf, context, timings)
    p_i, p_j, kab, n_matches, n_valid, kp_reason = km.p_i, km.p_j, km.kab, km.n_matches, km.n_valid, km.reason
    kp_ok = km.ok
    t0 = time.perf_counter()
    obj_matches = _object_matches(a, b, conf, context, kp_ok)
    if obj_matches:
        timings["objects"] = time.perf_counter() - t0
    if not kp_ok and not obj_matches:
        reason = kp_reason + ("; no object match" if a.objects is not None else "")
        n_kp = 0 if kab is None else kab.n_inliers
        return _fail(
            i, j, reason, context, timings, n_matches=n_matches, n_valid_depth=n_valid, inliers={"keypoints": n_kp}
        )
    t0 = time.perf_counter()
    solved = _solved(a, b, p_i, p_j, kab, obj_matches, conf)
    if kp_ok and obj_matches and conf.object_alone_alternative:
        solved = _objects_alone_if_better(solved, lambda: _solved(a, b, p_i, p_j, None, obj_matches, conf), a, b, conf)
    timings["gn"] = time.perf_counter() - t0
    result, kp, support = _solved_result(i, j, context, km, solved, conf, timings)
    if conf.icp:
        t0 = time.perf_counter()
        _refine_with_icp(result, a, b, kp, support, conf)
        timings["icp"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _verify(result, a, b, conf)
    timings["verify"] = time.perf_counter() - t0
    return result


CHI2_6DOF_95 = 12.59


def _within_confidence(
    src: np.ndarray, dst: np.ndarray, T_best: np.ndarray, T_other: np.ndarray, min_sigma: float
) -> bool:
    """Is T_other inside the 95 % confidence region of the least-squares pose T_best?

    Gauss-Newton model: SSE(T) - SSE(T_best) ~ sigma^2 chi^2(6), sigma^2 = SSE(T_best) / (3N - 6).
    """

    def sse(T: np.ndarray) -> float:
        return float(np.sum((src @ T[:3, :3].T + T[:3, 3] - dst) ** 2))

    dof = max(3 * len(src) - 6, 1)
    sigma2 = max(sse(T_best) / dof, min_sigma**2)
    return (sse(T_other) - sse(T_best)) / sigma2 <= CHI2_6DOF_95
