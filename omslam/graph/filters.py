"""Deciding which registered pairs become edges, and how certain each edge is.

Every decision carries the rule that made it (an Enum, for counting) and a message for people
(written to edges.csv as ``decided_by``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

from ..config import GraphConfig
from ..geometry import pose_error
from ..registration.pairwise import PairResult


class Rule(str, Enum):
    """What decided an edge; the value is how reports count it."""

    REGISTRATION_FAILED = "registration failed"
    ODOMETRY = "odometry"
    ODOMETRY_UNCERTAIN = "odometry uncertain"
    ICP_FITNESS = "ICP fitness"
    CHAIN_CONSISTENCY = "odometry consistency"
    OBJECT_FILTER = "object filter"
    TRANSLATION_FILTER = "translation filter"
    LOOP_CERTAIN = "loop closure certain"
    LOOP_ROBUST = "loop closure"
    GNC = "GNC rejected"


@dataclass(frozen=True)
class EdgeDecision:
    i: int  # keyframe positions in the run
    j: int
    kind: str  # odometry | loop | bridge
    accepted: bool
    certain: bool  # a known inlier for GNC
    rule: Rule
    message: str  # for people: the rule with its numbers


def rejected_by_gnc(d: EdgeDecision, weight: float) -> EdgeDecision:
    return replace(d, accepted=False, rule=Rule.GNC, message=f"GNC rejected (weight {weight:.2f})")


def chain_disagreement(T_ij: np.ndarray, expected: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) between a measured edge and the odometry chain's relative pose."""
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


def decide(i: int, j: int, r: PairResult, conf: GraphConfig, expected: np.ndarray | None = None,
           path_m: float = 0.0, turn_deg: float = 0.0) -> EdgeDecision:
    """``expected``: T_ij from the odometry chain; ``path_m``/``turn_deg``: the chain's travel between
    i and j, which bounds how far its drift can explain a disagreement."""
    consecutive = j == i + 1
    kind = "odometry" if consecutive else "loop"
    if not r.success:
        return EdgeDecision(i, j, kind, False, False, Rule.REGISTRATION_FAILED, f"registration failed: {r.reason}")
    t = r.translation
    if consecutive:
        if t > conf.odometry_uncertain_above:
            # Paper: long consecutive edges are not trusted blindly.
            return EdgeDecision(i, j, kind, True, False, Rule.ODOMETRY_UNCERTAIN,
                                f"odometry > {conf.odometry_uncertain_above} m: uncertain")
        return EdgeDecision(i, j, kind, True, True, Rule.ODOMETRY, "odometry")
    if conf.min_loop_fitness > 0 and r.icp_fitness < conf.min_loop_fitness:
        return EdgeDecision(i, j, kind, False, False, Rule.ICP_FITNESS,
                            f"ICP fitness: {r.icp_fitness:.2f} < {conf.min_loop_fitness}")
    if expected is not None and conf.chain_check:
        dt, dr = chain_disagreement(r.T_ij, expected)
        max_t = conf.chain_base_m + conf.chain_drift * path_m
        max_r = conf.chain_base_deg + conf.chain_drift * turn_deg
        if dt > max_t or dr > max_r:
            return EdgeDecision(i, j, kind, False, False, Rule.CHAIN_CONSISTENCY,
                                f"odometry consistency: {dt:.2f} m / {dr:.0f} deg off the chain "
                                f"(allowed {max_t:.2f} m / {max_r:.0f} deg)")
    if conf.loop_filters and r.used_objects:
        why = object_filter(r, conf)
        if why:
            return EdgeDecision(i, j, kind, False, False, Rule.OBJECT_FILTER, f"object filter: {why}")
    elif conf.loop_filters:
        near = (j - i) <= conf.loop_near_frames
        limit = conf.loop_near_max_translation if near else conf.loop_far_max_translation
        if t > limit:
            return EdgeDecision(i, j, kind, False, False, Rule.TRANSLATION_FILTER,
                                f"translation filter: {t:.2f} m > {limit} m ({'near' if near else 'far'})")
    if t < conf.loop_certain_below:
        return EdgeDecision(i, j, kind, True, True, Rule.LOOP_CERTAIN,
                            f"loop closure < {conf.loop_certain_below} m: certain")
    return EdgeDecision(i, j, kind, True, False, Rule.LOOP_ROBUST, "loop closure (robust)")
