"""Global refinement after the pose graph: every keyframe pose and a 3D point per keypoint track,
over all the keypoint matches behind the accepted edges, in one sparse problem (GTSAM).

The pose graph summarizes each edge as one relative pose and an information matrix, fixed once the
pair is registered. Here the matches themselves stay in the problem: a keypoint matched across
several keyframes is one landmark (a track, joined over every accepted edge), observed in each
keyframe as a pixel and a depth. That observation is GTSAM's RGB-D model, a stereo measurement
(u, u - f b / z, v) on a virtual baseline ``b`` (``GenericStereoFactor3D``): pixel noise on u and v,
and a disparity noise that makes depth noise grow with the square of the depth, as a structured-
light or stereo sensor's does. Each observation is robust (Huber, then Tukey at the noise the
residuals show), so a match the pairwise registration kept but the whole sequence contradicts
loses its weight instead of bending the poses. Edges without keypoint matches (objects alone) stay
in as their pose-graph between factors, as do the edges of a keyframe that too few observations
hold. The other accepted edges stay in too, as between factors beside their keypoints, their
information times a weight: they carry what the keypoints do not (ICP's dense fit, the objects),
and without them the refinement lost on sequences where the pose graph was already right
(BENCHMARKS.md, session 14). The weight starts at ``refine_edge_weight`` and is then estimated from
the solution, as a variance component (``refine_weight_rounds``): where ICP's edges fit the
keypoints' solution better than their weighted information says, as on exact synthetic depth,
they are weighted more (BENCHMARKS.md, session 16). With ``refine_dense_points`` the depth itself
is in the problem too (``graph.dense``): point-to-plane pairs between the keyframes of every
accepted edge, paired again at each solve's start from its poses, at the noise their residuals
show, times ``refine_dense_weight``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from ..config import GraphConfig
from ..geometry import backproject
from . import dense as dense_term
from .dense import DenseCloud
from .posegraph import PRIOR_SIGMA, Edge, GraphResult
from .robust import HUBER_K, mad_sigma

# The virtual stereo baseline (m) that turns a depth into a disparity; only its product with the
# disparity noise matters, that product is set from graph.refine_depth_sigma.
VIRTUAL_BASELINE = 0.1
NOISE_FLOOR = 0.05  # px: an estimated noise never goes below this (exact synthetic data has none)
# The kept edges' weight rounds stop once it changes by less than this factor; it stays within
# WEIGHT_RANGE (an edge weighted like a keypoint term on exact synthetic data would be a constraint).
WEIGHT_TOLERANCE = 1.05
WEIGHT_RANGE = (1.0, 3000.0)
DENSE_FLOOR = 0.0005  # m: the dense term's estimated noise never goes below this
DENSE_MIN_PAIRS = 12  # an edge with fewer dense pairs has no dense factor (6 unknowns)
DENSE_RIDGE = 1e-9  # of its trace, added to a dense factor's information: a direction its pairs leave free stays free

Observation = tuple[int, int]  # (keyframe, keypoint index in it)


@dataclass
class Tracks:
    """Keypoint tracks: ``members[t]`` the (keyframe, keypoint) observations of track t."""

    members: list[list[Observation]]
    refused: int = 0  # matches that would have put two keypoints of one keyframe in one track


def build_tracks(matches: dict[tuple[int, int], np.ndarray]) -> Tracks:
    """Joins pairwise keypoint matches (``(i, j) -> [M x 2]`` keypoint indices in i and j) into
    tracks, edge by edge in order. A match that would give a track two keypoints of one keyframe is
    refused (one of the matches is wrong, and a track cannot say which), the rest of both tracks
    kept."""
    pairs = [
        (i, j, int(a), int(b)) for (i, j), m in sorted(matches.items()) for a, b in np.asarray(m, int).reshape(-1, 2)
    ]
    track_of: dict[Observation, int] = {}
    members: list[list[Observation]] = []
    frames_of: list[set[int]] = []
    refused = 0
    for i, j, a, b in pairs:
        x, y = (i, a), (j, b)
        tx, ty = track_of.get(x), track_of.get(y)
        if tx is None and ty is None:
            track_of[x] = track_of[y] = len(members)
            members.append([x, y])
            frames_of.append({i, j})
        elif tx is not None and ty is not None:
            if tx == ty:
                continue
            if frames_of[tx] & frames_of[ty]:
                refused += 1
                continue
            if len(members[tx]) < len(members[ty]):
                tx, ty = ty, tx
            for o in members[ty]:
                track_of[o] = tx
            members[tx] += members[ty]
            frames_of[tx] |= frames_of[ty]
            members[ty], frames_of[ty] = [], set()
        else:
            t, new = (tx, y) if tx is not None else (ty, x)
            assert t is not None
            if new[0] in frames_of[t]:
                refused += 1
                continue
            track_of[new] = t
            members[t].append(new)
            frames_of[t].add(new[0])
    return Tracks([sorted(t) for t in members if t], refused)


def stereo_noise(pixel_sigma: float, disparity_sigma: float, kernel: str, k: float) -> gtsam.noiseModel.Base:
    """The (u_left, u_right, v) noise: pixel noise shared by u_left and u_right (the same pixel),
    a disparity noise on u_right alone (a constant disparity noise is a depth noise that grows with
    the square of the depth), robust (``kernel`` of width ``k``)."""
    sp, sd = pixel_sigma, disparity_sigma
    cov = np.array([[sp**2, sp**2, 0.0], [sp**2, sp**2 + sd**2, 0.0], [0.0, 0.0, sp**2]])
    gauss = gtsam.noiseModel.Gaussian.Covariance(cov)
    m = gtsam.noiseModel.mEstimator
    robust = m.Tukey.Create(k) if kernel == "tukey" else m.Huber.Create(k)
    return gtsam.noiseModel.Robust.Create(robust, gauss)


def robust_sigmas(errors: np.ndarray) -> tuple[float, float]:
    """Pixel and disparity noise (px) from stereo residuals ``errors`` [N x 3] (u_left, u_right, v),
    each ``robust.mad_sigma``, never under NOISE_FLOOR."""
    pixel = np.concatenate([errors[:, 0], errors[:, 2]])
    return mad_sigma(pixel, NOISE_FLOOR), mad_sigma(errors[:, 0] - errors[:, 1], NOISE_FLOOR)


def _landmark_key(t: int) -> int:
    return gtsam.symbol("l", t)


@dataclass
class Refinement:
    """What the refinement used and did. ``failed``: why it kept the pose graph's poses ("" if it
    did not)."""

    tracks: int = 0  # tracks with at least two registered observations
    observations: int = 0
    refused: int = 0  # matches refused while joining tracks
    between: int = 0  # edges kept as between factors
    over_budget: int = 0  # observations left out (refine_max_observations, and weak keyframes' few)
    iterations: int = 0
    pixel_sigma: float = 0.0  # px, the noise of the last round
    depth_sigma: float = 0.0  # m at 1 m depth, the noise of the last round
    edge_weight: float = 0.0  # the kept edges' weight the last round solved with (0: none kept)
    dense_pairs: int = 0  # the dense term's point pairs in the last solve (0: off)
    dense_sigma: float = 0.0  # m, the dense term's noise in the last solve
    failed: str = ""


@dataclass
class DenseTerm:
    """The dense term's inputs: each keyframe's sampled cloud and the edges (i, j) it pairs."""

    clouds: dict[int, DenseCloud]
    edges: list[tuple[int, int]]
    sigma: float  # m, the noise the next solve pairs and weighs at
    conf: GraphConfig

    def factors(self, values: gtsam.Values) -> tuple[list, list]:
        """The pairings at ``values`` and their between factors (``dense.summary``)."""
        conf = self.conf
        pose = {k: values.atPose3(k).matrix() for k in self.clouds}
        pairings, factors = [], []
        for i, j in self.edges:
            T_ji = np.linalg.solve(pose[j], pose[i])
            p = dense_term.pair(
                i,
                j,
                self.clouds[i],
                self.clouds[j],
                T_ji,
                conf.refine_dense_max_distance,
                conf.refine_dense_max_angle_deg,
                self.sigma,
                conf.refine_dense_noise,
            )
            if len(p.p) < DENSE_MIN_PAIRS:
                continue
            T, H = dense_term.summary(p, T_ji, self.sigma)
            H = conf.refine_dense_weight * H
            H += DENSE_RIDGE * np.trace(H) * np.eye(6)
            pairings.append(p)
            factors.append(gtsam.BetweenFactorPose3(j, i, gtsam.Pose3(T), gtsam.noiseModel.Gaussian.Information(H)))
        return pairings, factors

    def settle(self, pairings: list, values: gtsam.Values, stats: Refinement) -> None:
        """The noise that the solution ``values`` shows on the pairs it was solved with."""
        errors = [
            dense_term.residuals(p, values.atPose3(p.i).matrix(), values.atPose3(p.j).matrix()) / p.scale
            for p in pairings
        ]
        self.sigma = mad_sigma(np.concatenate(errors) if errors else np.zeros(0), DENSE_FLOOR)
        stats.dense_pairs, stats.dense_sigma = sum(len(p.p) for p in pairings), self.sigma


def _observed(tracks: Tracks, frames: set[int], depths: dict[int, np.ndarray]) -> list[list[Observation]]:
    """Each track's observations in ``frames`` with a depth; tracks left with two or more."""
    out = []
    for obs in tracks.members:
        kept = [(k, n) for k, n in obs if k in frames and depths[k][n] > 0]
        if len(kept) >= 2:
            out.append(kept)
    return out


def within_budget(observed: list[list[Observation]], frames: list[int], budget: int) -> list[list[Observation]]:
    """At most ``budget`` observations (``refine_max_observations``): all of them where they fit;
    otherwise the longest tracks first, each keyframe up to its share of the budget (a track keeps
    its observations in keyframes under their share, if two or more). The refinement's memory,
    about 3 KB an observation (BENCHMARKS.md, session 14), is then bounded by the setting, not by
    the sequence's length."""
    if sum(len(t) for t in observed) <= budget:
        return observed
    share = max(1, budget // max(1, len(frames)))
    used = dict.fromkeys(frames, 0)
    kept = []
    for track in sorted(observed, key=lambda t: (-len(t), t)):
        fits = [(k, n) for k, n in track if used[k] < share]
        if len(fits) >= 2:
            kept.append(fits)
            for k, _ in fits:
                used[k] += 1
    return kept


def _counts(observed: list[list[Observation]], frames: list[int]) -> dict[int, int]:
    per_frame = dict.fromkeys(frames, 0)
    for obs in observed:
        for k, _ in obs:
            per_frame[k] += 1
    return per_frame


def _problem(frames, pose_of, observed, pixels, depths, K, held):
    """Initial values (poses, each landmark at the mean of its observations in the world), the
    stereo measurements [(keyframe, landmark key, StereoPoint2)] and the fixed factors (the gauge
    and the ``held`` edges' between factors, at their own information)."""
    fb = K[0, 0] * VIRTUAL_BASELINE
    values = gtsam.Values()
    for k in frames:
        values.insert(k, gtsam.Pose3(pose_of[k]))
    frame_of = np.array([k for obs in observed for k, _ in obs], int)
    track_of = np.array([t for t, obs in enumerate(observed) for _ in obs], int)
    uv = np.array([pixels[k][n] for obs in observed for k, n in obs], float).reshape(-1, 2)
    z = np.array([depths[k][n] for obs in observed for k, n in obs], float)
    world = np.zeros((len(z), 3))
    for k in frames:  # each observation in the world, through its keyframe's pose-graph pose
        at = frame_of == k
        world[at] = backproject(uv[at, 0], uv[at, 1], z[at], K) @ pose_of[k][:3, :3].T + pose_of[k][:3, 3]
    centre = np.zeros((len(observed), 3))
    np.add.at(centre, track_of, world)
    centre /= np.bincount(track_of, minlength=len(observed))[:, None].clip(min=1)
    for t, c in enumerate(centre):
        values.insert(_landmark_key(t), gtsam.Point3(*c))
    measurements = [
        (int(k), _landmark_key(int(t)), gtsam.StereoPoint2(u, u - fb / d, v))
        for k, t, (u, v), d in zip(frame_of, track_of, uv.tolist(), z.tolist())
    ]
    fixed = gtsam.NonlinearFactorGraph()
    gauge = gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)
    fixed.add(gtsam.PriorFactorPose3(frames[0], gtsam.Pose3(pose_of[frames[0]]), gauge))
    for f in _between_factors(held, 1.0):
        fixed.add(f)
    return values, measurements, fixed


def _between_factors(edges: list[Edge], weight: float) -> list[gtsam.BetweenFactorPose3]:
    return [
        gtsam.BetweenFactorPose3(
            e.i, e.j, gtsam.Pose3(e.T_ij), gtsam.noiseModel.Gaussian.Information(e.information * weight)
        )
        for e in edges
    ]


def variance_factor(factors: list[gtsam.BetweenFactorPose3], values: gtsam.Values) -> float:
    """The kept edges' chi-square per degree of freedom at ``values`` (6 a factor; GTSAM's error
    is half the chi-square): 1 where their weighted information is as large as their fit to the
    solution says, under 1 where they are weighted too little."""
    return 2.0 * sum(f.error(values) for f in factors) / (6 * len(factors)) if factors else 1.0


def reweighted(weight: float, factors: list[gtsam.BetweenFactorPose3], values: gtsam.Values) -> float | None:
    """The kept edges' weight that ``values`` ask for (``weight`` over their ``variance_factor``,
    within WEIGHT_RANGE), or None where it is within WEIGHT_TOLERANCE of ``weight``: settled, or
    held at a bound."""
    moved = float(np.clip(weight / variance_factor(factors, values), *WEIGHT_RANGE))
    return None if abs(np.log(moved / weight)) < np.log(WEIGHT_TOLERANCE) else moved


class _Refused(Exception):
    """GTSAM refused a solve's system (``Refinement.failed`` says why)."""


def _solve(values, measurements, fixed, kept: list[Edge], K, conf: GraphConfig, stats: Refinement, on_round, dense):
    """The refinement's solves, each Levenberg-Marquardt from where the last ended, ``on_round()``
    after each: (1) Huber (convex: it converges from a pose graph some pixels off) at the configured
    noise, the ``kept`` edges at ``refine_edge_weight``, then the keypoints' noise estimated from its
    residuals (``robust_sigmas``); (2) up to ``refine_weight_rounds`` Huber solves at that noise,
    each at the weight the last solution asks for (``reweighted``), a few iterations each; (3)
    ``refine_noise_rounds`` solves with ``refine_kernel``; (4) one more where the Tukey solution
    asks for another weight: a Huber solution leans on the outliers Tukey drops (a furnished orbit:
    66 where Tukey's says 198; 1.07 cm against 0.93). Not a Tukey solve a weight round (session 16):
    25-40 iterations each, 1.5 times as slow for the same accuracy on the real sequences
    (BENCHMARKS.md, session 17). Each solve has the ``dense`` term too, where given (``_solve_at``).
    Returns the values (None: GTSAM refused, ``stats.failed`` says why)."""
    fb = K[0, 0] * VIRTUAL_BASELINE
    cal = gtsam.Cal3_S2Stereo(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2], VIRTUAL_BASELINE)
    sigmas = (conf.refine_pixel_sigma, conf.refine_depth_sigma * fb)
    weight = conf.refine_edge_weight
    between = _between_factors(kept, weight)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(conf.refine_iterations)
    params.setRelativeErrorTol(conf.refine_tolerance)

    def solve(start, between, sigmas: tuple[float, float], kernel: str, width: float):
        noise = stereo_noise(*sigmas, kernel, width)
        result, errors = _solve_at(start, measurements, fixed, between, cal, noise, params, stats, dense)
        if result is None:
            raise _Refused
        if on_round is not None:
            on_round()
        return result, errors

    try:
        result, errors = solve(values, between, sigmas, "huber", HUBER_K)
        sigmas = robust_sigmas(errors)
        for _ in range(conf.refine_weight_rounds if kept else 0):
            moved = reweighted(weight, between, result)
            if moved is None:
                break
            weight, between = moved, _between_factors(kept, moved)
            result, errors = solve(result, between, sigmas, "huber", HUBER_K)
        for round_ in range(conf.refine_noise_rounds):
            if round_ > 0:
                sigmas = robust_sigmas(errors)
            result, errors = solve(result, between, sigmas, conf.refine_kernel, conf.refine_kernel_k)
        checked = bool(kept) and conf.refine_weight_rounds > 0 and conf.refine_noise_rounds > 0
        moved = reweighted(weight, between, result) if checked else None  # what the Tukey solution asks for
        if moved is not None:
            weight, between = moved, _between_factors(kept, moved)
            result, errors = solve(result, between, sigmas, conf.refine_kernel, conf.refine_kernel_k)
    except _Refused:
        return None
    stats.pixel_sigma, stats.depth_sigma = float(sigmas[0]), float(sigmas[1] / fb)
    stats.edge_weight = weight if kept else 0.0
    return result


def _solve_at(values, measurements, fixed, between, cal, noise, params, stats: Refinement, dense=None):
    """Levenberg-Marquardt (``params``: its iterations and tolerance) over ``fixed``, ``between``, the stereo
    measurements at ``noise`` and the ``dense`` term's factors (a ``DenseTerm`` or None: paired at
    ``values``, its noise then re-estimated), from ``values``. Returns the values and the
    measurements' residuals [M x 3] (None, None: GTSAM refused the system, ``stats.failed`` says
    why)."""
    factors = gtsam.NonlinearFactorGraph(fixed)
    pairings, extra = ([], []) if dense is None else dense.factors(values)
    for f in [*between, *extra]:
        factors.add(f)
    stereo = [gtsam.GenericStereoFactor3D(m, noise, k, key, cal) for k, key, m in measurements]
    for f in stereo:
        factors.add(f)
    try:
        lm = gtsam.LevenbergMarquardtOptimizer(factors, values, params)
        result = lm.optimize()
    except RuntimeError as exc:  # an indeterminant system: keep the pose graph rather than lose the run
        stats.failed = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return None, None
    stats.iterations += lm.iterations()
    if dense is not None:
        dense.settle(pairings, result, stats)
    return result, np.array([f.unwhitenedError(result) for f in stereo]).reshape(-1, 3)


def kept_edges(edges: list[Edge], held: set[tuple[int, int]], weights: dict, conf: GraphConfig) -> list[Edge]:
    """The accepted edges not in ``held``, to stay in as between factors beside their own
    keypoints (none at ``refine_edge_weight`` 0); an edge the back end's GNC weighed under
    ``gnc_min_weight`` stays out. Why keep them: BENCHMARKS.md, session 14."""
    if conf.refine_edge_weight <= 0:
        return []
    return [e for e in edges if (e.i, e.j) not in held and weights.get((e.i, e.j), 1.0) >= conf.gnc_min_weight]


def refine(
    graph: GraphResult,
    tracks: Tracks,
    pixels: dict[int, np.ndarray],
    depths: dict[int, np.ndarray],
    K: np.ndarray,
    edges: list[Edge],
    matched: set[tuple[int, int]],
    conf: GraphConfig,
    on_round: Callable[[], None] | None = None,
    clouds: dict[int, DenseCloud] | None = None,
) -> tuple[GraphResult, Refinement]:
    """The poses of ``graph`` refined over ``tracks``. ``pixels[k]`` [N_k x 2] are keyframe k's
    keypoints (x, y), ``depths[k]`` [N_k] their depths (0: none). ``edges`` are the accepted edges;
    those not in ``matched`` (no keypoint matches: objects alone) stay between factors, and so do
    the edges of a keyframe with fewer than ``refine_min_observations`` observations, whose
    observations are left out; the others are kept beside their keypoints (``kept_edges``).
    ``on_round()`` is called after each solve (progress). ``clouds`` (each keyframe's sampled
    depth, ``dense.sampled``) put the dense term in over every accepted edge (``refine_dense_points``
    above 0). Returns the refined GraphResult (the
    first keyframe at the identity; the pose graph's weights and factor graph) and what was done;
    a system GTSAM refuses, or one with no observation at all, keeps the pose graph's poses
    (``failed`` says why GTSAM refused)."""
    frames = graph.frames
    pose_of = {k: P for k, P in zip(frames, graph.poses)}
    observed = _observed(tracks, set(frames), depths)
    available = sum(len(t) for t in observed)
    observed = within_budget(observed, frames, conf.refine_max_observations)
    weak = {k for k, c in _counts(observed, frames).items() if c < conf.refine_min_observations}
    if weak:  # held by their pose-graph edges alone: a handful of observations is no evidence
        observed = _observed(Tracks(observed), set(frames) - weak, depths)
    held = [e for e in edges if (e.i, e.j) not in matched or e.i in weak or e.j in weak]
    kept = kept_edges(edges, {(e.i, e.j) for e in held}, graph.weights, conf)
    used = sum(_counts(observed, frames).values())
    stats = Refinement(len(observed), used, tracks.refused, len(held) + len(kept), over_budget=available - used)
    if not observed:  # nothing but the pose graph's own edges (objects alone): its poses stand
        return graph, stats
    values, measurements, fixed = _problem(frames, pose_of, observed, pixels, depths, K, held)
    dense = None
    if clouds is not None and conf.refine_dense_points > 0:
        inside = [(e.i, e.j) for e in edges if e.i in clouds and e.j in clouds]
        dense = DenseTerm({k: clouds[k] for k in frames if k in clouds}, inside, conf.refine_dense_sigma, conf)
    result = _solve(values, measurements, fixed, kept, K, conf, stats, on_round, dense)
    if result is None:
        return graph, stats
    poses = np.stack([result.atPose3(k).matrix() for k in frames])
    poses = np.linalg.inv(poses[0]) @ poses
    # graph/values stay the pose graph's: pose_graph.g2o is the pose graph the refinement started from.
    return GraphResult(poses, list(frames), graph.weights, graph.iterations, graph.graph, graph.values), stats
