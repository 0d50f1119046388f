"""The GTSAM pose graph: a Pose3 per keyframe, BetweenFactorPose3 per edge, robust loop closures."""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from ..config import GraphConfig

PRIOR_SIGMA = 1e-4


@dataclass
class Edge:
    i: int
    j: int
    T_ij: np.ndarray
    information: np.ndarray
    certain: bool
    kind: str


@dataclass
class GraphResult:
    poses: np.ndarray  # [M x 4 x 4] camera-to-world of ``frames``, the first at the identity
    frames: list[int] = field(default_factory=list)  # the keyframes optimized (``poses`` rows), in order
    weights: dict = field(default_factory=dict)  # (i, j) -> GNC weight of uncertain edges
    iterations: int = 0
    graph: gtsam.NonlinearFactorGraph | None = None
    values: gtsam.Values | None = None


def robust_kernel(conf: GraphConfig):
    m = gtsam.noiseModel.mEstimator
    return {
        "cauchy": lambda: m.Cauchy.Create(conf.cauchy_k),
        "huber": lambda: m.Huber.Create(conf.huber_k),
        "dcs": lambda: m.DCS.Create(conf.dcs_phi),
    }[conf.robust]()


def optimize(frames: list[int], edges: list[Edge], conf: GraphConfig, initial: np.ndarray | None = None) -> GraphResult:
    """Optimize the poses of ``frames`` (keyframe indices, the first fixed at the identity) over
    ``edges`` between them with ``conf.backend``. GTSAM: certain edges are Gaussian (GNC known
    inliers), uncertain ones robust (``conf.robust``). Open3D: the paper's global_optimization, the
    uncertain edges under its line process. ``initial`` [N x 4 x 4] is indexed by keyframe
    (default: the edges' spanning tree)."""
    if initial is None:
        from .consensus import build_chains

        initial = build_chains(max(frames) + 1, {(e.i, e.j): e.T_ij for e in edges}).poses
    if conf.backend == "open3d":
        return optimize_open3d(frames, edges, conf, initial)
    robust = conf.robust
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(frames[0], gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)))
    known: list[int] = [0]
    uncertain_idx: dict[int, tuple[int, int]] = {}
    for e in edges:
        noise: gtsam.noiseModel.Base = gtsam.noiseModel.Gaussian.Information(e.information)
        if not e.certain and robust in ("cauchy", "huber", "dcs"):
            noise = gtsam.noiseModel.Robust.Create(robust_kernel(conf), noise)
        idx = graph.size()
        graph.add(gtsam.BetweenFactorPose3(e.i, e.j, gtsam.Pose3(e.T_ij), noise))
        (known.append(idx) if e.certain else uncertain_idx.__setitem__(idx, (e.i, e.j)))
    values = gtsam.Values()
    for k in frames:
        values.insert(k, gtsam.Pose3(initial[k]))
    weights = {}
    if robust == "gnc" and uncertain_idx:
        params = gtsam.GncLMParams()
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers(known)
        gnc = gtsam.GncLMOptimizer(graph, values, params)
        result = gnc.optimize()
        w = gnc.getWeights()
        weights = {pair: float(w[idx]) for idx, pair in uncertain_idx.items()}
        iterations = 0
    else:
        lm = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams())
        result = lm.optimize()
        iterations = lm.iterations()
        weights = {pair: 1.0 for pair in uncertain_idx.values()}
    poses = np.stack([result.atPose3(k).matrix() for k in frames])
    return GraphResult(poses, list(frames), weights, iterations, gaussian_graph(graph), result)


def gaussian_graph(graph: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
    """The same factors with robust wrappers removed: g2o files hold Gaussian information only."""
    plain = gtsam.NonlinearFactorGraph()
    for k in range(graph.size()):
        f = graph.at(k)
        model = f.noiseModel()  # type: ignore[attr-defined]
        if isinstance(model, gtsam.noiseModel.Robust):
            model = model.noise()
        if isinstance(f, gtsam.BetweenFactorPose3):
            plain.add(gtsam.BetweenFactorPose3(f.keys()[0], f.keys()[1], f.measured(), model))
        else:
            plain.add(f)
    return plain


def write_g2o(path, result: GraphResult) -> None:
    from ..io import atomic_path

    with atomic_path(path) as tmp:
        assert result.graph is not None and result.values is not None
        gtsam.writeG2o(result.graph, result.values, str(tmp))


def optimize_open3d(frames: list[int], edges: list[Edge], conf: GraphConfig, initial: np.ndarray) -> GraphResult:
    """Open3D's global_optimization (LM with a line process on the uncertain edges) on the same
    edges, with the paper's settings. Weights: 1 for an uncertain edge it kept, 0 for one it pruned.
    The returned factor graph (for pose_graph.g2o) is the Gaussian one of the same edges."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    node = {k: n for n, k in enumerate(frames)}
    graph = reg.PoseGraph()
    for k in frames:
        graph.nodes.append(reg.PoseGraphNode(np.asarray(initial[k], float)))
    for e in edges:
        # Open3D's edge maps source points into the target frame: T_ij maps frame j into frame i.
        graph.edges.append(reg.PoseGraphEdge(node[e.j], node[e.i], e.T_ij, e.information, uncertain=not e.certain))
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=conf.open3d_max_correspondence_distance,
        edge_prune_threshold=conf.open3d_edge_prune_threshold,
        preference_loop_closure=conf.open3d_loop_preference,
        reference_node=0,
    )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(
            graph, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), option
        )
    kept = {(frames[g.target_node_id], frames[g.source_node_id]) for g in graph.edges}
    weights = {(e.i, e.j): float((e.i, e.j) in kept) for e in edges if not e.certain}
    poses = np.stack([np.asarray(n.pose) for n in graph.nodes])
    poses = np.linalg.inv(poses[0]) @ poses  # the first keyframe at the identity, as with GTSAM
    factors = gtsam.NonlinearFactorGraph()
    factors.add(gtsam.PriorFactorPose3(frames[0], gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)))
    for e in edges:
        noise = gtsam.noiseModel.Gaussian.Information(e.information)
        factors.add(gtsam.BetweenFactorPose3(e.i, e.j, gtsam.Pose3(e.T_ij), noise))
    values = gtsam.Values()
    for k, P in zip(frames, poses):
        values.insert(k, gtsam.Pose3(P))
    return GraphResult(poses, list(frames), weights, 0, factors, values)
