"""``omslam run``: register a sequence at a low frame rate and optimize a pose graph.

Each stage is a function from its config and inputs to a result, in the order ``run()`` wires them:
``extract_features`` -> ``register_odometry`` -> ``register_bridges`` -> ``decide_chain`` ->
``connect`` -> ``select_loop_candidates`` -> ``register_loops`` -> ``optimize_graph``.
``run()`` returns a ``RunResult``; writing the run folder, evaluation and fusion take that result
(``pipeline.outputs``).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..config import FeatureConfig, GraphConfig, RegistrationConfig, RunConfig, dump_config
from ..data.frame import Sequence
from ..errors import ConfigError, InputError
from ..geometry import relative, rotation_angle_deg
from ..graph.filters import EdgeDecision, Rule, decide, rejected_by_gnc
from ..graph.information import edge_information
from ..graph.pairs import loop_candidates, odometry_pairs
from ..graph.posegraph import Edge, GraphResult, chain_poses, optimize
from ..io import ensure_writable_dir, write_json, write_text
from ..registration.pairwise import PairResult
from ..trajectory import Trajectory
from .cache import (FeatureStore, FrameProvider, PairStore, object_source_key, predict_objects, registered,
                    registration_key)
from .progress import NO_PROGRESS, ProgressLike

Pair = tuple[int, int]


@dataclass
class RunSummary:
    """The run's counts and timings, as report.json and report.md show them."""

    out: Path
    frames: int
    pairs_tried: int = 0
    pairs_cached: int = 0
    odometry_failed: int = 0
    bridged: int = 0
    constant_velocity: int = 0
    loop_candidates: int = 0
    loops_kept: int = 0
    loops_rejected: dict = field(default_factory=dict)
    ate_rmse_m: float | None = None
    ate_count: int = 0
    timings: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["out"] = str(self.out)
        return d


@dataclass
class RunResult:
    """Everything a run produced: the keyframes, their trajectory, every pair tried and what the
    back end decided about it, and the optimized graph."""

    conf: RunConfig
    sequence: Sequence  # the keyframes (the subsampled sequence)
    full_sequence: Sequence
    trajectory: Trajectory
    results: dict[Pair, PairResult]
    decisions: dict[Pair, EdgeDecision]
    graph: GraphResult
    summary: RunSummary
    started: float  # time.perf_counter() when the run began (for the total time)


def select_keyframes(seq: Sequence, conf: RunConfig) -> Sequence:
    if conf.stride < 1:
        raise ConfigError("stride", "must be at least 1")
    if conf.start < 0:
        raise ConfigError("start", "must be >= 0")
    if conf.max_frames is not None and conf.max_frames < 2:
        raise ConfigError("max_frames", "must be >= 2")
    if len(seq) == 0:
        raise InputError(seq.root, "sequence has no frames")
    sub = seq.subsample(conf.stride, conf.start, conf.end, conf.max_frames)
    if len(sub) < 2:
        raise InputError(seq.root, f"stride {conf.stride} (start {conf.start}) leaves {len(sub)} of {len(seq)} "
                         "frames; at least 2 are needed")
    return sub


@dataclass
class PairRegistrar:
    """Registers keyframe pairs through the pair cache and keeps every result of the run."""

    frames: FrameProvider
    store: PairStore
    features: FeatureConfig
    registration: RegistrationConfig
    results: dict[Pair, PairResult] = field(default_factory=dict)
    cached: int = 0

    def __call__(self, i: int, j: int, context: str) -> PairResult:
        r, was_cached = registered(self.frames, self.store, i, j, context, self.features, self.registration)
        self.cached += was_cached
        self.results[(i, j)] = r
        return r

    def all(self, pairs: list[Pair], context: str, progress: ProgressLike, label: str) -> list[PairResult]:
        task = progress.add_task(label, total=len(pairs))
        out = []
        for i, j in pairs:
            out.append(self(i, j, context))
            progress.advance(task)
        return out


# ----------------------------------------------------------------------------------------------- stages


def extract_features(frames: FrameProvider, progress: ProgressLike) -> list[np.ndarray]:
    """Features of every keyframe (cached); returns their descriptors for loop-candidate ranking."""
    n = len(frames.seq)
    task = progress.add_task("features", total=n)
    descriptors = []
    for k in range(n):
        descriptors.append(frames.features_of(k).descriptors)
        progress.advance(task)
    return descriptors


def register_odometry(reg: PairRegistrar, n: int, progress: ProgressLike) -> list[int]:
    """Registers every consecutive pair; returns the i of each failed pair (i, i + 1)."""
    results = reg.all(odometry_pairs(n), "odometry", progress, "odometry pairs")
    return [r.i for r in results if not r.success]


def bridge_pairs(failed: list[int], n: int, gap: int) -> list[Pair]:
    """Pairs that jump over each failed odometry pair (i, i + 1), up to ``gap`` frames either side."""
    return sorted({(a, b) for i in failed for a in range(max(0, i - gap + 1), i + 1)
                   for b in range(i + 1, min(n, i + gap + 1)) if b - a >= 2})


def register_bridges(reg: PairRegistrar, failed: list[int], n: int, conf: GraphConfig,
                     progress: ProgressLike) -> list[Pair]:
    bridges = bridge_pairs(failed, n, conf.bridge_gap)
    if bridges:
        reg.all(bridges, "odometry", progress, "bridging failed pairs")
    return bridges


def edge_of(d: EdgeDecision, r: PairResult, conf: GraphConfig) -> Edge:
    """The pose-graph edge of an accepted decision."""
    info = edge_information(r.information, r.T_ij, conf.edge_sigma_t) * conf.information_scale
    return Edge(d.i, d.j, r.T_ij, info, d.certain, d.kind)


def decide_chain(results: dict[Pair, PairResult], n: int, bridges: list[Pair],
                 conf: GraphConfig) -> tuple[dict[Pair, EdgeDecision], list[Edge]]:
    """Decisions and edges of the odometry pairs and of the bridges."""
    decisions: dict[Pair, EdgeDecision] = {}
    edges: list[Edge] = []
    for (i, j), kind in [(p, None) for p in odometry_pairs(n)] + [(p, "bridge") for p in bridges]:
        d = decide(i, j, results[(i, j)], conf)
        if kind:
            d = replace(d, kind=kind)
        decisions[(i, j)] = d
        if d.accepted:
            edges.append(edge_of(d, results[(i, j)], conf))
    return decisions, edges


@dataclass
class Connectivity:
    edges: list[Edge]  # the weak edges added
    decisions: dict[Pair, EdgeDecision]  # the odometry decisions those edges annotate
    initial: np.ndarray  # [N x 4 x 4] chained initial poses
    travel: np.ndarray  # [N x 2] cumulative path (m) and turn (deg) along the chain


def connect(n: int, edges: list[Edge], decisions: dict[Pair, EdgeDecision], conf: GraphConfig) -> Connectivity:
    """A frame no edge reaches gets a weak constant-velocity edge, so the graph stays connected;
    then the chained initial poses and the travel along them."""
    reached = {e.j for e in edges if e.i < e.j}
    weak: list[Edge] = []
    notes: dict[Pair, EdgeDecision] = {}
    sr, st = np.radians(conf.constant_velocity_sigma_deg), conf.constant_velocity_sigma_m
    info = np.diag([1 / sr**2] * 3 + [1 / st**2] * 3)
    for k in range(1, n):
        if k in reached:
            continue
        prev = next((e.T_ij for e in edges + weak if e.j == k - 1 and e.i == k - 2), np.eye(4))
        weak.append(Edge(k - 1, k, prev, info, True, "constant-velocity"))
        d = decisions[(k - 1, k)]
        notes[(k - 1, k)] = replace(d, message=d.message + "; frame bridged by a weak constant-velocity edge")
    initial = chain_poses(n, edges + weak)
    return Connectivity(weak, notes, initial, chain_travel(initial))


def chain_travel(chain: np.ndarray) -> np.ndarray:
    """[N x 2] cumulative path length (m) and turn (deg) along the chain, so the travel between any
    two keyframes is one subtraction (loop candidates ask for it thousands of times)."""
    steps = [relative(chain[k], chain[k + 1]) for k in range(len(chain) - 1)]
    per_step = np.array([[np.linalg.norm(T[:3, 3]), rotation_angle_deg(T[:3, :3])] for T in steps]).reshape(-1, 2)
    return np.vstack([np.zeros((1, 2)), np.cumsum(per_step, axis=0)])


def select_loop_candidates(descriptors: list[np.ndarray], initial: np.ndarray, tried: dict[Pair, PairResult],
                           conf: GraphConfig) -> list[Pair]:
    n = len(descriptors)
    return [p for p in loop_candidates(n, descriptors, initial[:, :3, 3], conf.max_all_pairs,
                                       conf.candidates_per_frame) if p not in tried]


def register_loops(reg: PairRegistrar, candidates: list[Pair], chain: Connectivity, conf: GraphConfig,
                   progress: ProgressLike) -> tuple[dict[Pair, EdgeDecision], list[Edge]]:
    """Registers each candidate and decides it against the odometry chain's travel between the two."""
    decisions: dict[Pair, EdgeDecision] = {}
    edges: list[Edge] = []
    task = progress.add_task("loop-closure pairs", total=len(candidates))
    for i, j in candidates:
        r = reg(i, j, "loop")
        path_m, turn_deg = chain.travel[j] - chain.travel[i]
        d = decide(i, j, r, conf, relative(chain.initial[i], chain.initial[j]), float(path_m), float(turn_deg))
        decisions[(i, j)] = d
        if d.accepted:
            edges.append(edge_of(d, r, conf))
        progress.advance(task)
    return decisions, edges


def optimize_graph(n: int, edges: list[Edge], initial: np.ndarray, decisions: dict[Pair, EdgeDecision],
                   conf: GraphConfig) -> tuple[GraphResult, dict[Pair, EdgeDecision]]:
    """GTSAM on all edges; returns the graph and the decisions that GNC overturned."""
    graph = optimize(n, edges, conf, initial)
    overturned = {p: rejected_by_gnc(decisions[p], w) for p, w in graph.weights.items()
                  if p in decisions and w < conf.gnc_min_weight}
    return graph, overturned


# ----------------------------------------------------------------------------------------------- wiring


@contextmanager
def _timed(timings: dict, name: str):
    t0 = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - t0


def prepare_run_folder(conf: RunConfig, seq: Sequence, out: Path, K: np.ndarray | None) -> Path:
    out = ensure_writable_dir(out)
    write_text(out / "config.yaml", dump_config(conf))
    write_json(out / "run.json", {"data": str(Path(seq.root).resolve()),
                                  "intrinsics": None if K is None else np.asarray(K).tolist()})
    return out


def run(conf: RunConfig, sequence: Sequence, out: Path, K: np.ndarray | None = None,
        progress: ProgressLike = NO_PROGRESS) -> RunResult:
    """Registers the keyframes of ``sequence`` (the full sequence; ``conf`` picks the keyframes)
    and optimizes their pose graph. ``out`` holds the caches, config.yaml and run.json."""
    t_start = time.perf_counter()
    seq = select_keyframes(sequence, conf)
    out = prepare_run_folder(conf, sequence, out, K)
    n = len(seq)
    summary = RunSummary(out, n)
    timings = summary.timings
    cache = out / "cache"
    from ..objects.sources import source_for

    objects = source_for(conf.objects, seq, out / "objects")
    frames = FrameProvider(seq, FeatureStore(cache, conf.features), conf.registration, objects=objects)
    store = PairStore(cache, registration_key(conf.features, conf.registration, object_source_key(conf, objects)))
    reg = PairRegistrar(frames, store, conf.features, conf.registration)

    with _timed(timings, "features"):
        descriptors = extract_features(frames, progress)
    if getattr(objects, "is_network", False):  # predict every keyframe once, in batches, into the cache
        with _timed(timings, "objects"):
            predict_objects(objects, seq, progress)
    with _timed(timings, "odometry"):
        failed = register_odometry(reg, n, progress)
        bridges = register_bridges(reg, failed, n, conf.graph, progress)
    decisions, edges = decide_chain(reg.results, n, bridges, conf.graph)
    chain = connect(n, edges, decisions, conf.graph)
    decisions.update(chain.decisions)
    edges += chain.edges
    with _timed(timings, "loops"):
        candidates = select_loop_candidates(descriptors, chain.initial, reg.results, conf.graph)
        loop_decisions, loop_edges = register_loops(reg, candidates, chain, conf.graph, progress)
    decisions.update(loop_decisions)
    edges += loop_edges
    with _timed(timings, "graph"):
        graph, overturned = optimize_graph(n, edges, chain.initial, decisions, conf.graph)
    decisions.update(overturned)

    summary.pairs_tried, summary.pairs_cached = len(reg.results), reg.cached
    summary.odometry_failed = len(failed)
    summary.bridged = sum(1 for d in decisions.values() if d.kind == "bridge" and d.accepted)
    summary.constant_velocity = len(chain.edges)
    summary.loop_candidates = len(candidates)
    for d in decisions.values():
        if d.kind == "loop":
            if d.accepted:
                summary.loops_kept += 1
            else:
                summary.loops_rejected[d.rule.value] = summary.loops_rejected.get(d.rule.value, 0) + 1
    trajectory = Trajectory.from_poses(seq.timestamps, graph.poses)
    return RunResult(conf, seq, sequence, trajectory, reg.results, decisions, graph, summary, t_start)


__all__ = ["RunResult", "RunSummary", "run", "select_keyframes", "Rule"]
