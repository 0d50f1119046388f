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
    poses: np.ndarray  # [N x 4 x 4] camera-to-world, first keyframe at the identity
    weights: dict = field(default_factory=dict)  # (i, j) -> GNC weight of uncertain edges
    iterations: int = 0
    graph: object = None
    values: object = None


def chain_poses(n: int, edges: list[Edge]) -> np.ndarray:
    """Initial estimate: compose edges along the keyframe order (first edge reaching each frame)."""
    poses = [None] * n
    poses[0] = np.eye(4)
    by_target = {}
    for e in sorted(edges, key=lambda e: (e.j - e.i, e.i)):
        by_target.setdefault(e.j, e)
    for k in range(1, n):
        e = by_target.get(k)
        if e is not None and poses[e.i] is not None:
            poses[k] = poses[e.i] @ e.T_ij
        else:
            poses[k] = poses[k - 1].copy()
    return np.stack(poses)


def robust_kernel(conf: GraphConfig):
    m = gtsam.noiseModel.mEstimator
    return {"cauchy": lambda: m.Cauchy.Create(conf.cauchy_k), "huber": lambda: m.Huber.Create(conf.huber_k),
            "dcs": lambda: m.DCS.Create(conf.dcs_phi)}[conf.robust]()


def optimize(n: int, edges: list[Edge], conf: GraphConfig, initial: np.ndarray | None = None) -> GraphResult:
    """Optimize keyframe poses; certain edges are Gaussian (GNC known inliers), uncertain ones robust
    (``conf.robust``)."""
    robust = conf.robust
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)))
    known, uncertain_idx = [0], {}
    for e in edges:
        noise = gtsam.noiseModel.Gaussian.Information(e.information)
        if not e.certain and robust in ("cauchy", "huber", "dcs"):
            noise = gtsam.noiseModel.Robust.Create(robust_kernel(conf), noise)
        idx = graph.size()
        graph.add(gtsam.BetweenFactorPose3(e.i, e.j, gtsam.Pose3(e.T_ij), noise))
        (known.append(idx) if e.certain else uncertain_idx.__setitem__(idx, (e.i, e.j)))
    init_poses = chain_poses(n, edges) if initial is None else initial
    values = gtsam.Values()
    for k in range(n):
        values.insert(k, gtsam.Pose3(init_poses[k]))
    weights = {}
    if robust == "gnc" and uncertain_idx:
        params = gtsam.GncLMParams()
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers(known)
        opt = gtsam.GncLMOptimizer(graph, values, params)
        result = opt.optimize()
        w = opt.getWeights()
        weights = {pair: float(w[idx]) for idx, pair in uncertain_idx.items()}
        iterations = 0
    else:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams())
        result = opt.optimize()
        iterations = opt.iterations()
        weights = {pair: 1.0 for pair in uncertain_idx.values()}
    poses = np.stack([result.atPose3(k).matrix() for k in range(n)])
    return GraphResult(poses, weights, iterations, gaussian_graph(graph), result)


def gaussian_graph(graph: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
    """The same factors with robust wrappers removed: g2o files hold Gaussian information only."""
    plain = gtsam.NonlinearFactorGraph()
    for k in range(graph.size()):
        f = graph.at(k)
        model = f.noiseModel()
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
        gtsam.writeG2o(result.graph, result.values, str(tmp))
