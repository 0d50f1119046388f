"""Deciding which registered pairs become edges, and how certain each edge is.

Every decision carries the rule that made it (an Enum, for counting) and a message for people
(written to edges.csv as ``decided_by``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from ..config import GraphConfig
from ..geometry import pose_error
from ..registration.pairwise import PairResult
from .information import matched_evidence


class Rule(StrEnum):
    """What decided an edge; the value is how reports count it."""

    REGISTRATION_FAILED = "registration failed"
    ODOMETRY = "odometry"
    ODOMETRY_UNCERTAIN = "odometry uncertain"
    ICP_OVERLAP = "ICP fitness vs predicted overlap"
    FREE_SPACE = "points in the other frame's free space"
    CHAIN_CONSISTENCY = "chain consistency"
    JOIN = "joins two chains"
    JOIN_DISAGREES = "disagrees with the other edges joining two chains"
    JOIN_UNVERIFIED = "the only edge between two chains, too weak alone"
    JOIN_AMBIGUOUS = "two chains joined two ways"
    JOIN_CONTESTED = "the edges joining two chains mostly disagree"
    JOIN_CONTRADICTED = "free space contradicts a join"
    JOIN_STEP = "a join's step between consecutive keyframes"
    JOIN_CLASH = "two joins that carry a chain to where the steps refused it"
    RELOCALIZATION_WEAK = "a relocalization too weak for its many tries"
    OBJECT_FILTER = "object filter"
    TRANSLATION_FILTER = "translation filter"
    LOOP_CERTAIN = "loop closure certain"
    LOOP_ROBUST = "loop closure"
    UNREGISTERED = "frames not registered"
    SEGMENT = "kept in a segment apart from the trajectory"
    GNC = "GNC rejected"
    SOLUTION = "off the optimized poses"
    LINE_PROCESS = "pruned by Open3D's line process"


@dataclass(frozen=True)
class EdgeDecision:
    i: int  # keyframe positions in the run
    j: int
    kind: str  # odometry | bridge | loop | relocalization
    accepted: bool
    certain: bool  # a known inlier for GNC
    rule: Rule
    message: str  # for people: the rule with its numbers


def rejected_by_gnc(d: EdgeDecision, weight: float, backend: str = "gtsam") -> EdgeDecision:
    """The decision once the back end's robust weights turned the edge down."""
    if backend == "open3d":
        return replace(d, accepted=False, rule=Rule.LINE_PROCESS, message="pruned by Open3D's line process")
    return replace(d, accepted=False, rule=Rule.GNC, message=f"GNC rejected (weight {weight:.2f})")


def off_the_solution(d: EdgeDecision, r: PairResult, optimized: np.ndarray, conf: GraphConfig) -> EdgeDecision | None:
    """The decision rejecting an accepted uncertain edge that the optimized relative pose
    ``optimized`` misses by more than the chain base widened for the edge, or None."""
    if d.certain or not d.accepted:
        return None
    dt, dr = chain_disagreement(r.T_ij, optimized)
    max_t, max_r = drift_allowance(conf, 0.0, 0.0, edge_spread(conf, r))
    if dt <= max_t and dr <= max_r:
        return None
    message = f"{dt:.2f} m / {dr:.0f} deg off the optimized poses (allowed {max_t:.2f} m / {max_r:.0f} deg)"
    return replace(d, accepted=False, rule=Rule.SOLUTION, message=message)


def chain_disagreement(T_ij: np.ndarray, expected: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) between a measured edge and the chain's relative pose."""
    dt_cm, dr = pose_error(T_ij, expected)
    return dt_cm / 100.0, dr


def object_filter(r: PairResult, conf: GraphConfig) -> str | None:
    """The paper's object filters: a matched object nearer than ``object_max_depth`` in at least one
    frame and in front (z > 0) in at least one; no optimized extent under ``object_min_extent``."""
    for o in r.objects:
        if min(o["extent"]) < conf.object_min_extent:
            return f"{o['class']} extent {min(o['extent']):.3f} m < {conf.object_min_extent} m"
        zs = (o["z_i"], o["z_j"])
        if not (any(z < conf.object_max_depth for z in zs) and any(z > 0 for z in zs)):
            return f"{o['class']} depth {o['z_i']:.2f} / {o['z_j']:.2f} m"
    return None


def gate(i: int, j: int, r: PairResult, conf: GraphConfig, kind: str | None = None) -> EdgeDecision:
    """What one registration says on its own: failed, or an edge (certain or robust) unless it is
    a relocalization under ``relocalization_min_inliers``, ICP's fitness falls short of the overlap
    the pose predicts, or a paper filter rejects it."""
    consecutive = j == i + 1
    kind = kind or ("odometry" if consecutive else "loop")
    if not r.success:
        return EdgeDecision(i, j, kind, False, False, Rule.REGISTRATION_FAILED, f"registration failed: {r.reason}")
    if kind == "relocalization" and (found := edge_evidence(r, conf)) < conf.relocalization_min_inliers:
        needed = conf.relocalization_min_inliers
        message = f"a relocalization of {found} inliers: the best of many tries needs {needed}"
        return EdgeDecision(i, j, kind, False, False, Rule.RELOCALIZATION_WEAK, message)
    t = r.translation
    if consecutive:
        if t > conf.odometry_uncertain_above:
            # Paper: long consecutive edges are not trusted blindly.
            message = f"odometry > {conf.odometry_uncertain_above} m: uncertain"
            return EdgeDecision(i, j, kind, True, False, Rule.ODOMETRY_UNCERTAIN, message)
        return EdgeDecision(i, j, kind, True, True, Rule.ODOMETRY, "odometry")
    # At low overlap a right pose has a low fitness too: only a fitness well under what the pose
    # itself predicts shows a wrong one.
    if conf.min_fitness_ratio > 0 and r.icp_fitness < conf.min_fitness_ratio * r.overlap:
        ratio, overlap = conf.min_fitness_ratio, r.overlap
        message = f"ICP fitness {r.icp_fitness:.2f} < {ratio} x the {overlap:.2f} overlap the pose predicts"
        return EdgeDecision(i, j, kind, False, False, Rule.ICP_OVERLAP, message)
    if conf.loop_filters and r.used_objects:
        why = object_filter(r, conf)
        if why:
            return EdgeDecision(i, j, kind, False, False, Rule.OBJECT_FILTER, f"object filter: {why}")
    elif conf.loop_filters:
        near = (j - i) <= conf.loop_near_frames
        limit = conf.loop_near_max_translation if near else conf.loop_far_max_translation
        if t > limit:
            message = f"translation filter: {t:.2f} m > {limit} m ({'near' if near else 'far'})"
            return EdgeDecision(i, j, kind, False, False, Rule.TRANSLATION_FILTER, message)
    if t < conf.loop_certain_below:
        message = f"loop closure < {conf.loop_certain_below} m: certain"
        return EdgeDecision(i, j, kind, True, True, Rule.LOOP_CERTAIN, message)
    return EdgeDecision(i, j, kind, True, False, Rule.LOOP_ROBUST, "loop closure (robust)")


def drift_allowance(conf: GraphConfig, path_m: float, turn_deg: float, spread: float = 1.0) -> tuple[float, float]:
    """How far (m, deg) a chain of registered edges may have drifted over this travel, the base
    widened by ``spread`` for edges whose own error may exceed it (``edge_spread``)."""
    base_m, base_deg = spread * conf.chain_base_m, spread * conf.chain_base_deg
    return base_m + conf.chain_drift * path_m, base_deg + conf.chain_drift * turn_deg


def edge_spread(conf: GraphConfig, *edges: PairResult) -> float:
    """How much wider than the chain base the error of a comparison between these edges may be:
    an edge's error grows as 1 / sqrt(inliers) (``edge_sigma_t`` at ``edge_inliers_ref``), so
    under ``agreement_inliers_ref`` inliers its share of the base grows as sqrt(ref / inliers),
    averaged in squares over the edges compared (1: no edge under the reference, or widening off).
    Two right SIFT edges of 8-11 inliers on the oscillating 1 Hz sweep differ by 16 cm / 8 deg;
    widened too far, two wrong edges of 5 and 7 inliers agree with each other."""
    ref = conf.agreement_inliers_ref
    if ref <= 0 or not edges:
        return 1.0
    shares = [max(1.0, ref / max(1, edge_evidence(r, conf))) for r in edges]
    return float(np.sqrt(np.mean(shares)))


def edge_evidence(r: PairResult, conf: GraphConfig) -> int:
    """The evidence behind an edge, as the graph weighs it (``information.matched_evidence``)."""
    return matched_evidence(r.inliers.get("keypoints", 0), len(r.objects), conf)


def check_chain(
    d: EdgeDecision, r: PairResult, expected: np.ndarray, path_m: float, turn_deg: float, conf: GraphConfig
) -> EdgeDecision:
    """A loop closure inside a verified chain must agree with the chain's relative pose ``expected``
    up to the drift of its travel ``path_m``/``turn_deg`` between the two frames."""
    if not d.accepted or not conf.chain_check:
        return d
    dt, dr = chain_disagreement(r.T_ij, expected)
    max_t, max_r = drift_allowance(conf, path_m, turn_deg, edge_spread(conf, r))
    if dt <= max_t and dr <= max_r:
        return d
    message = f"chain consistency: {dt:.2f} m / {dr:.0f} deg off the chain (allowed {max_t:.2f} m / {max_r:.0f} deg)"
    return replace(d, accepted=False, certain=False, rule=Rule.CHAIN_CONSISTENCY, message=message)
