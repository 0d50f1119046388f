"""``omslam run``: register a sequence at a low frame rate and optimize a pose graph.

Each stage is a function from its config and inputs to a result, in the order ``run()`` wires them:
``extract_features`` -> ``register_odometry`` -> ``register_bridges`` -> ``select_loop_candidates``
-> ``register_loops`` -> ``decide_edges`` (gates, verified chains and joins: ``graph.consensus``)
-> ``relocalize`` (keyframes nothing verified reaches) -> ``optimize_graph`` -> with ``graph.refine``,
``refine_globally`` (every pose over the keypoint tracks, ``graph.refine``) -> with
``graph.segments``, ``optimize_segments`` (the other verified chains, each on its own). No keyframe
is placed by a motion model: one that no verified edge reaches is reported as unregistered.
``run()`` returns a ``RunResult``; writing the run folder, evaluation and fusion take that result
(``pipeline.outputs``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..config import FeatureConfig, GraphConfig, RegistrationConfig, RunConfig
from ..data.frame import Sequence
from ..errors import ConfigError, InputError
from ..geometry import relative
from ..graph.consensus import (
    CHAIN_KINDS,
    Chains,
    FreeSpaceCheck,
    Resolution,
    after_backend,
    build_chains,
    doubtful,
    resolve,
    segments,
)
from ..graph.dense import DenseCloud
from ..graph.filters import EdgeDecision, Rule, gate, off_the_solution, rejected_by_gnc
from ..graph.information import edge_information, inlier_weight
from ..graph.pairs import (
    Appearance,
    loop_candidates,
    odometry_pairs,
    relocalization_candidates,
    screened_order,
)
from ..graph.posegraph import Edge, GraphResult, optimize
from ..graph.refine import build_tracks, refine
from ..registration.lifting import depth_at, within_range
from ..registration.pairwise import PairResult
from ..registration.verify import Projection, check_pose
from ..trajectory import Trajectory
from . import folder
from .cache import (
    FeatureStore,
    FrameProvider,
    PairStore,
    RefinementStore,
    calibration_key,
    inputs_digest,
    object_source_key,
    predict_objects,
    registered,
    registration_key,
)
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
    registered: int = 0  # keyframes in the trajectory
    unregistered: list = field(default_factory=list)  # names of the keyframes no verified edge reaches
    relocalization_pairs: int = 0
    loop_candidates: int = 0
    loops_skipped: int = 0  # candidates not registered: their keyframe had graph.loop_enough already
    loops_kept: int = 0
    loops_rejected: dict = field(default_factory=dict)
    # graph.refine.Refinement of the global refinement and from_cache (None: off)
    refinement: dict | None = None
    ate_rmse_m: float | None = None
    ate_count: int = 0
    ate_missing: str = "no ground truth"  # why ate_rmse_m is None (e.g. too few registered poses)
    # Per segment apart from the trajectory (RunResult.segments): its keyframes' names, its edges,
    # and once evaluated ate_rmse_m / ate_count (or ate_missing).
    segments: list = field(default_factory=list)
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
    trajectory: Trajectory  # the registered keyframes only
    results: dict[Pair, PairResult]
    decisions: dict[Pair, EdgeDecision]
    graph: GraphResult
    summary: RunSummary
    started: float  # time.perf_counter() when the run began (for the total time)
    segments: list[Segment] = field(default_factory=list)  # the other verified chains, largest first


@dataclass
class Segment:
    """A chain of keyframes that no verified edge links to the trajectory, optimized on its own."""

    graph: GraphResult  # poses in the frame of its first keyframe
    trajectory: Trajectory
    edges: int  # the edges its poses were optimized over
    refinement: dict | None = None  # as RunSummary.refinement, of its own refinement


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
        raise InputError(
            seq.root,
            f"stride {conf.stride} (start {conf.start}) leaves {len(sub)} of {len(seq)} frames; at least 2 are "
            f"needed{frame_rate_hint(seq.timestamps)}",
        )
    return sub


def median_spacing(timestamps: np.ndarray) -> float | None:
    """The median time between consecutive stamps (None where the timestamps do not say)."""
    dt = np.diff(np.asarray(timestamps, float))
    dt = dt[np.isfinite(dt) & (dt > 0)]
    return float(np.median(dt)) if len(dt) else None


def frame_rate_hint(timestamps: np.ndarray) -> str:
    """What stride gives a keyframe a second, from the frames' median spacing ("" where the
    timestamps do not say): the default stride (30) is TUM's 30 Hz, and a capture at another
    rate (omslam synth writes 1 Hz) needs its own."""
    spacing = median_spacing(timestamps)
    if spacing is None:
        return ""
    return f" (the frames are {spacing:.3g} s apart: {keeps(stride_near_a_second(spacing), spacing)})"


def stride_near_a_second(frame_spacing: float) -> int:
    """The stride whose keyframes come nearest to a second apart."""
    return max(1, round(1.0 / frame_spacing))


def keeps(stride: int, frame_spacing: float) -> str:
    """What ``stride`` keeps, said as it is (at frames 2 s apart, stride 1 keeps one every 2 s,
    not one a second)."""
    return f"stride {stride} keeps one every {stride * frame_spacing:.3g} s"


# Keyframes further apart than this (median, seconds) get a warning before the run. The presets are
# tuned at about 1 s (the paper's 1 Hz); the default stride 30 on a capture at 1.5 Hz put them 20 s
# apart, and the run registered 1 of 2 keyframes without saying why.
WIDE_KEYFRAME_SPACING = 3.0


def keyframe_spacing_warning(seq: Sequence, conf: RunConfig) -> str | None:
    """A warning where the stride puts the keyframes of ``seq`` more than WIDE_KEYFRAME_SPACING
    seconds apart and a smaller one comes nearer to a second, naming it (None otherwise: at stride
    1, or where frames lost in the middle made the gaps; and where the settings leave too few
    keyframes, which the run refuses itself)."""
    try:
        spacing = median_spacing(select_keyframes(seq, conf).timestamps)
    except (ConfigError, InputError):
        return None
    frames = median_spacing(seq.timestamps)
    if spacing is None or frames is None or spacing <= WIDE_KEYFRAME_SPACING:
        return None
    suggested = stride_near_a_second(frames)
    if suggested >= conf.stride:
        return None
    return (
        f"keyframes are {spacing:.3g} s apart (stride {conf.stride} of frames {frames:.3g} s apart), far wider "
        f"than the about 1 s the presets are tuned for: {keeps(suggested, frames)}"
    )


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
    return sorted(
        {
            (a, b)
            for i in failed
            for a in range(max(0, i - gap + 1), i + 1)
            for b in range(i + 1, min(n, i + gap + 1))
            if b - a >= 2
        }
    )


def register_bridges(
    reg: PairRegistrar, failed: list[int], n: int, conf: GraphConfig, progress: ProgressLike
) -> list[Pair]:
    bridges = bridge_pairs(failed, n, conf.bridge_gap)
    if bridges:
        reg.all(bridges, "odometry", progress, "bridging failed pairs")
    return bridges


def register_loops(
    reg: PairRegistrar, candidates: list[Pair], descriptors: list[np.ndarray], conf: GraphConfig, progress: ProgressLike
) -> list[Pair]:
    """Registers the loop-closure candidates; with ``conf.loop_enough``, each keyframe's in the order
    of the descriptor screen, until that many passed their own checks. Returns the pairs skipped."""
    if not candidates:
        return []
    if conf.loop_enough <= 0:
        reg.all(candidates, "loop", progress, "loop-closure pairs")
        return []
    task = progress.add_task("loop-closure pairs", total=len(candidates))
    skipped, passed_all = [], 0
    for pairs in screened_order(candidates, descriptors).values():
        passed = 0
        for i, j in pairs:
            if passed >= conf.loop_enough:
                skipped.append((i, j))
            elif passes(i, j, reg(i, j, "loop"), conf):
                passed += 1
            progress.advance(task)
        passed_all += passed
        # The bar's total counts skipped pairs too, so its time left holds; the text says which is which.
        progress.update(task, description=f"loop closures: {passed_all} passed, {len(skipped)} skipped")
    return skipped


def passes(i: int, j: int, r: PairResult, conf: GraphConfig) -> bool:
    """Whether a loop closure passed its own checks (``gate``) and can be an edge at all (not
    ``doubtful``): what the loop budget counts."""
    return gate(i, j, r, conf).accepted and not doubtful(r, conf)


def edge_of(d: EdgeDecision, r: PairResult, conf: GraphConfig) -> Edge:
    """The pose-graph edge of an accepted decision."""
    info = edge_information(r.information, r.T_ij, conf.edge_sigma_t) * conf.information_scale
    info = info * inlier_weight(r.inliers.get("keypoints", 0), len(r.objects), conf)
    return Edge(d.i, d.j, r.T_ij, info, d.certain, d.kind)


def gate_all(results: dict[Pair, PairResult], kinds: dict[Pair, str], conf: GraphConfig) -> dict[Pair, EdgeDecision]:
    """Each registration on its own (``graph.filters.gate``); ``kinds`` names bridges and relocalizations."""
    return {p: gate(p[0], p[1], r, conf, kinds.get(p)) for p, r in results.items()}


def chains_of(n: int, decisions: dict[Pair, EdgeDecision], results: dict[Pair, PairResult]) -> Chains:
    """The verified chains so far: keyframes joined by accepted odometry and bridge edges."""
    chain = {p: results[p].T_ij for p, d in decisions.items() if d.accepted and d.kind in CHAIN_KINDS}
    return build_chains(n, chain)


def select_loop_candidates(
    appearance: Appearance, chains: Chains, tried: dict[Pair, PairResult], conf: GraphConfig
) -> list[Pair]:
    n = len(appearance.descriptors)
    pairs = loop_candidates(
        n, appearance, chains.poses[:, :3, 3], conf.max_all_pairs, conf.candidates_per_frame, chains=chains.label
    )
    return [p for p in pairs if p not in tried]


def decide_edges(n: int, reg: PairRegistrar, kinds: dict[Pair, str], conf: GraphConfig) -> Resolution:
    return resolve(n, reg.results, gate_all(reg.results, kinds, conf), conf, free_space_check(reg))


def free_space_check(reg: PairRegistrar) -> FreeSpaceCheck:
    """``graph.consensus``'s placement check on the keyframes' depth, as a pair's own check runs
    it. A join looks at up to 64 frame pairs; the last 32 depth images are kept while it decides."""
    frames, max_depth = reg.frames, reg.registration.max_depth

    @lru_cache(maxsize=32)
    def depth(k: int) -> np.ndarray:
        return frames.depth_of(k)

    def check(i: int, j: int, T_ij: np.ndarray) -> Projection:
        return check_pose(T_ij, depth(i), depth(j), frames.seq.K, max_depth)

    return check


def relocalize(
    reg: PairRegistrar, resolution: Resolution, appearance: Appearance, conf: GraphConfig, progress: ProgressLike
) -> list[Pair]:
    """Tries each keyframe outside the registered ones against registered keyframes it has not met."""
    inside = set(resolution.registered)
    outside = [k for k in range(len(appearance.descriptors)) if k not in inside]
    pairs = relocalization_candidates(
        outside, resolution.registered, appearance, set(reg.results), conf.relocalization_pairs
    )
    if pairs:
        reg.all(pairs, "loop", progress, "relocalizing keyframes")
    return pairs


def optimize_graph(
    resolution: Resolution, results: dict[Pair, PairResult], conf: GraphConfig
) -> tuple[GraphResult, dict[Pair, EdgeDecision]]:
    """GTSAM over the accepted edges of the registered keyframes; returns the graph and the
    decisions GNC overturned."""
    decisions = resolution.decisions
    edges = [
        edge_of(d, results[p], conf)
        for p, d in sorted(decisions.items(), key=lambda kv: (kv[0][1], kv[0][0]))
        if d.accepted
    ]
    graph = optimize(resolution.registered, edges, conf, resolution.initial)
    overturned = {
        p: rejected_by_gnc(decisions[p], w, conf.backend)
        for p, w in graph.weights.items()
        if p in decisions and w < conf.gnc_min_weight
    }
    if conf.solution_check:
        row = {k: n for n, k in enumerate(graph.frames)}
        for (i, j), d in decisions.items():
            if (i, j) in overturned or i not in row or j not in row:
                continue
            off = off_the_solution(d, results[(i, j)], relative(graph.poses[row[i]], graph.poses[row[j]]), conf)
            if off is not None:
                overturned[(i, j)] = off
    return graph, overturned


def optimize_registered(
    resolution: Resolution, results: dict[Pair, PairResult], conf: GraphConfig
) -> tuple[GraphResult, dict[Pair, EdgeDecision]]:
    """The back end over the registered keyframes, again without any it cut off (every edge of
    theirs turned down), until none is; returns the graph and the final decisions."""
    graph, overturned = optimize_graph(resolution, results, conf)
    kept = after_backend(resolution, overturned)
    # Again while it cut off keyframes, or rejected edges that were still in effect (off the poses)
    while len(kept.registered) < len(graph.frames) or any(d.rule == Rule.SOLUTION for d in overturned.values()):
        graph, overturned = optimize_graph(kept, results, conf)
        kept = after_backend(kept, overturned)
    return graph, kept.decisions


def refined_points(conf: RunConfig) -> int:
    """How many points of each keyframe's ICP cloud the refinement's dense term takes (0: none)."""
    return conf.graph.refine_dense_points if conf.graph.refine else 0


def refine_globally(
    graph: GraphResult,
    decisions: dict[Pair, EdgeDecision],
    results: dict[Pair, PairResult],
    frames: FrameProvider,
    conf: RunConfig,
    store: RefinementStore,
    progress: ProgressLike = NO_PROGRESS,
) -> tuple[GraphResult, dict]:
    """The pose graph's poses refined over the keypoint matches of every accepted edge between
    registered keyframes and, with ``graph.refine_dense_points``, over their ICP clouds' depth
    (``graph.refine``, ``graph.refine.refine``); ``progress`` counts its solves (on 200 keyframes,
    a minute and more). Read from ``store`` where everything the solves would read is as before.
    Returns the refined graph and the report's refinement: the ``Refinement``'s fields and
    ``from_cache``."""
    inside = set(graph.frames)
    accepted = sorted(p for p, d in decisions.items() if d.accepted and p[0] in inside and p[1] in inside)
    matches = {p: np.asarray(results[p].keypoint_pairs, int).reshape(-1, 2) for p in accepted}
    edges = [edge_of(decisions[p], results[p], conf.graph) for p in accepted]
    dense = refined_points(conf)
    pixels, depths = {}, {}
    clouds: dict[int, DenseCloud] | None = {} if dense > 0 else None
    for k in graph.frames:  # each keyframe's depth decoded once, for its keypoints and its cloud
        depth = frames.depth_of(k)
        pixels[k] = frames.features_of(k).keypoints
        depths[k] = depth_at(within_range(depth, conf.registration.max_depth), pixels[k])
        if clouds is not None:
            clouds[k] = frames.dense_sample(k, dense, depth)
    K = frames.seq.K
    matched = {p for p in accepted if len(matches[p])}
    solves = 1 + conf.graph.refine_weight_rounds + conf.graph.refine_noise_rounds + 1  # graph.refine._solve
    task = progress.add_task("global refinement", total=solves)
    graph_in = (graph.poses, graph.frames, graph.weights)
    key = inputs_digest(graph_in, matches, pixels, depths, K, edges, sorted(matched), asdict(conf.graph), clouds)
    cached = store.get(key)
    if cached is not None:
        poses, keyframes, stats = cached
        progress.advance(task, solves)
        # the pose graph's weights and factor graph stay, as refine leaves them (pose_graph.g2o)
        return replace(graph, poses=poses, frames=keyframes), {**stats, "from_cache": True}
    done = []

    def solved() -> None:
        done.append(1)
        progress.advance(task)

    tracks = build_tracks(matches)
    refined, refinement = refine(graph, tracks, pixels, depths, K, edges, matched, conf.graph, solved, clouds)
    progress.advance(task, solves - len(done))  # the weight rounds stop once the weight settles
    stats = asdict(refinement)
    store.put(key, refined.poses, refined.frames, stats)
    return refined, {**stats, "from_cache": False}


def optimize_segments(
    resolution: Resolution,
    decisions: dict[Pair, EdgeDecision],
    results: dict[Pair, PairResult],
    conf: GraphConfig,
    refined: Callable[[GraphResult, dict[Pair, EdgeDecision]], GraphResult] | None = None,
) -> tuple[list[GraphResult], dict[Pair, EdgeDecision]]:
    """The back end over each segment (``graph.consensus.segments``) of the resolution, as over the
    registered keyframes (then ``refined``, the global refinement, where given); returns the
    segments' graphs (two keyframes or more left, largest first) and ``decisions`` with each
    segment's edges as it decided them (``Rule.SEGMENT`` for the edges its poses rest on)."""
    out = dict(decisions)
    graphs, edges_of = [], []
    for frames in segments(resolution, results, conf):
        inside = set(frames)
        edges = {p: d for p, d in resolution.outside.items() if p[0] in inside and p[1] in inside}
        part = Resolution(edges, frames, resolution.initial, resolution.chains)
        graph, decided = optimize_registered(part, results, conf)
        if len(graph.frames) >= 2:
            graphs.append(graph if refined is None else refined(graph, decided))
            edges_of.append(decided)
        else:
            out.update(decided)  # the back end left one keyframe: its edges stay unregistered
    order = sorted(range(len(graphs)), key=lambda s: (-len(graphs[s].frames), graphs[s].frames[0]))
    graphs = [graphs[s] for s in order]
    for number, s in enumerate(order, 1):
        for p, d in edges_of[s].items():
            if d.accepted:
                where = f"in segment {number} of {len(order)} ({len(graphs[number - 1].frames)} keyframes)"
                d = replace(d, accepted=False, certain=False, rule=Rule.SEGMENT, message=f"{where}: {d.message}")
            out[p] = d
    return graphs, out


def segments_apart(
    seq: Sequence,
    resolution: Resolution,
    decisions: dict[Pair, EdgeDecision],
    results: dict[Pair, PairResult],
    frames: FrameProvider,
    conf: RunConfig,
    store: RefinementStore,
) -> tuple[list[Segment], dict[Pair, EdgeDecision]]:
    """``optimize_segments`` as ``Segment``s of the keyframes ``seq``, refined as the trajectory is
    (``graph.refine``), and the decisions (none, and the decisions as given, with
    ``graph.segments`` off)."""
    if not conf.graph.segments:
        return [], decisions
    stats: dict[int, dict] = {}

    def refined(graph: GraphResult, decided: dict[Pair, EdgeDecision]) -> GraphResult:
        graph, refinement = refine_globally(graph, decided, results, frames, conf, store)
        stats[graph.frames[0]] = refinement
        return graph

    graphs, decisions = optimize_segments(
        resolution, decisions, results, conf.graph, refined if conf.graph.refine else None
    )
    apart = []
    for g in graphs:
        used = sum(1 for p, d in decisions.items() if d.rule == Rule.SEGMENT and p[0] in g.frames)
        trajectory = Trajectory.from_poses(seq.timestamps[g.frames], g.poses)
        apart.append(Segment(g, trajectory, used, stats.get(g.frames[0])))
    return apart, decisions


# ----------------------------------------------------------------------------------------------- wiring


def count(
    summary: RunSummary, seq: Sequence, reg: PairRegistrar, decisions: dict[Pair, EdgeDecision], registered: list[int]
) -> None:
    """The run's counts of pairs, decisions and registered keyframes into ``summary``."""
    summary.pairs_tried, summary.pairs_cached = len(reg.results), reg.cached
    summary.bridged = sum(1 for d in decisions.values() if d.kind == "bridge" and d.accepted)
    summary.registered = len(registered)
    inside = set(registered)
    summary.unregistered = [r.name for k, r in enumerate(seq.records) if k not in inside]
    for d in decisions.values():
        if d.kind in ("loop", "relocalization") and d.rule != Rule.SEGMENT:
            if d.accepted:
                summary.loops_kept += 1
            else:
                summary.loops_rejected[d.rule.value] = summary.loops_rejected.get(d.rule.value, 0) + 1


@contextmanager
def _timed(timings: dict, name: str):
    t0 = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - t0


def pair_registrar(conf: RunConfig, seq: Sequence, cache: Path, objects) -> PairRegistrar:
    """The run's registrar: its frames (keeping the dense term's samples, ``refined_points``) and the
    feature and pair caches in ``cache``, keyed by every setting that changes a pair's result."""
    frames = FrameProvider(
        seq, FeatureStore(cache, conf.features), conf.registration, objects=objects, dense_points=refined_points(conf)
    )
    key = registration_key(conf.features, conf.registration, object_source_key(conf, objects), calibration_key(seq))
    return PairRegistrar(frames, PairStore(cache, key), conf.features, conf.registration)


def segment_summaries(seq: Sequence, apart: list[Segment]) -> list[dict]:
    """``summary.segments``: each segment's keyframe names, edge count and refinement."""
    return [
        {"keyframes": [seq.records[k].name for k in s.graph.frames], "edges": s.edges, "refinement": s.refinement}
        for s in apart
    ]


# The wiring: each stage once, in order, each timed, with nothing but the passing of results
# between them.
def run(
    conf: RunConfig,
    sequence: Sequence,
    out: Path,
    K: np.ndarray | None = None,
    progress: ProgressLike = NO_PROGRESS,
    force: bool = False,
) -> RunResult:
    """Registers the keyframes of ``sequence`` (the full sequence; ``conf`` picks the keyframes)
    and optimizes their pose graph. ``out`` holds the caches, config.yaml and run.json
    (``pipeline.folder``: a folder omslam did not make is refused unless ``force``)."""
    t_start = time.perf_counter()
    seq = select_keyframes(sequence, conf)
    out = folder.start(conf, seq, out, K, force)
    n, cache = len(seq), out / "cache"
    summary = RunSummary(out, n)
    timings = summary.timings
    from ..objects.sources import source_for

    objects = source_for(conf.objects, seq, out / "objects")
    reg = pair_registrar(conf, seq, cache, objects)
    frames, refinements = reg.frames, RefinementStore(cache)

    with _timed(timings, "features"):
        descriptors = extract_features(frames, progress)
    appearance = Appearance(descriptors)  # bag of words, built once if candidates or relocalization need it
    if getattr(objects, "is_network", False):  # predict every keyframe once, in batches, into the cache
        with _timed(timings, "objects"):
            predict_objects(objects, seq, progress)
    with _timed(timings, "odometry"):
        failed = register_odometry(reg, n, progress)
        bridges = register_bridges(reg, failed, n, conf.graph, progress)
    kinds: dict[Pair, str] = {p: "bridge" for p in bridges}
    with _timed(timings, "loops"):
        chains = chains_of(n, gate_all(reg.results, kinds, conf.graph), reg.results)
        candidates = select_loop_candidates(appearance, chains, reg.results, conf.graph)
        summary.loops_skipped = len(register_loops(reg, candidates, descriptors, conf.graph, progress))
    with _timed(timings, "decisions"):
        resolution = decide_edges(n, reg, kinds, conf.graph)
    if len(resolution.registered) < n:
        with _timed(timings, "relocalization"):
            relocalized = relocalize(reg, resolution, appearance, conf.graph, progress)
            kinds.update({p: "relocalization" for p in relocalized})
            if relocalized:
                resolution = decide_edges(n, reg, kinds, conf.graph)
        summary.relocalization_pairs = len(relocalized)
    with _timed(timings, "graph"):
        graph, decisions = optimize_registered(resolution, reg.results, conf.graph)
    if conf.graph.refine:
        with _timed(timings, "refine"):
            graph, summary.refinement = refine_globally(
                graph, decisions, reg.results, frames, conf, refinements, progress
            )
    with _timed(timings, "segments"):
        apart, decisions = segments_apart(seq, resolution, decisions, reg.results, frames, conf, refinements)
    count(summary, seq, reg, decisions, graph.frames)
    summary.segments = segment_summaries(seq, apart)
    summary.odometry_failed, summary.loop_candidates = len(failed), len(candidates)
    trajectory = Trajectory.from_poses(seq.timestamps[graph.frames], graph.poses)
    return RunResult(conf, seq, sequence, trajectory, reg.results, decisions, graph, summary, t_start, apart)


__all__ = ["RunResult", "RunSummary", "run", "select_keyframes", "Rule"]
