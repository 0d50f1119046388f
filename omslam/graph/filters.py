"""Deciding which registered pairs become edges, and how certain each edge is.

Every decision carries the name of the rule that made it (written to edges.csv).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..config import GraphConfig
from ..registration.pairwise import PairResult


@dataclass
class EdgeDecision:
    i: int  # keyframe positions in the run
    j: int
    kind: str  # odometry | loop | bridge
    accepted: bool
    certain: bool  # a known inlier for GNC
    decided_by: str


def decide(i: int, j: int, r: PairResult, conf: GraphConfig) -> EdgeDecision:
    consecutive = j == i + 1
    kind = "odometry" if consecutive else "loop"
    if not r.success:
        return EdgeDecision(i, j, kind, False, False, f"registration failed: {r.reason}")
    t = r.translation
    if consecutive:
        if t > conf.odometry_uncertain_above:
            # Paper: long consecutive edges are not trusted blindly.
            return EdgeDecision(i, j, kind, True, False, f"odometry > {conf.odometry_uncertain_above} m: uncertain")
        return EdgeDecision(i, j, kind, True, True, "odometry")
    if conf.min_loop_fitness > 0 and r.icp_fitness < conf.min_loop_fitness:
        return EdgeDecision(i, j, kind, False, False, f"ICP fitness {r.icp_fitness:.2f} < {conf.min_loop_fitness}")
    if conf.loop_filters:
        near = (j - i) <= conf.loop_near_frames
        limit = conf.loop_near_max_translation if near else conf.loop_far_max_translation
        if t > limit:
            return EdgeDecision(i, j, kind, False, False,
                                f"translation filter: {t:.2f} m > {limit} m ({'near' if near else 'far'})")
    if t < conf.loop_certain_below:
        return EdgeDecision(i, j, kind, True, True, f"loop closure < {conf.loop_certain_below} m: certain")
    return EdgeDecision(i, j, kind, True, False, "loop closure (robust)")
