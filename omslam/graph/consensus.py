"""Which registered edges the pose graph gets, checked against what is verified, with no guessed frame.

1. Chains: keyframes joined by accepted odometry edges and by bridges strong enough to need no
   check (``links_chain``; weaker bridges are checked as loop closures are). Poses within a chain compose
   its edges along a spanning tree (shortest edges first), the chain's first frame at the identity.
2. A loop closure inside a chain must agree with the chain up to its drift (``check_chain``).
3. Loop closures between two chains each propose where one chain lies in the other. The largest set
   of proposals that agree with each other joins the two (``Rule.JOIN``); the others are rejected
   (``Rule.JOIN_DISAGREES``). Joins repeat, best supported first, until no loop closure links two
   chains; loop closures that a join puts inside one chain are then checked against it.
   Two chains joined by one edge alone need that edge to be strong (``join_single_min_inliers``,
   the same bar as a bridge's that links a chain: both are edges nothing else checks). Two chains
   that a rival set of edges places elsewhere with comparable support stay apart (``ambiguous``).
4. The registered keyframes are the largest chain. Edges outside it are ``Rule.UNREGISTERED``: a
   keyframe no verified edge reaches is reported, never placed by a motion model. After the back
   end, so is one whose edges it all turned down (``after_backend``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..config import GraphConfig
from ..geometry import invert, pose_error, relative, rotation_angle_deg
from ..registration.pairwise import PairResult
from .filters import EdgeDecision, Rule, check_chain, drift_allowance

Pair = tuple[int, int]
CHAIN_KINDS = ("odometry", "bridge")


@dataclass
class Chains:
    label: np.ndarray  # [N] each keyframe's chain (the chain's first keyframe)
    poses: np.ndarray  # [N x 4 x 4] each keyframe's pose in its chain (camera-to-chain)

    def travel(self) -> np.ndarray:
        """[N x 2] cumulative path (m) and turn (deg) through each chain's frames in index order,
        so the travel between two frames of one chain is one subtraction."""
        out = np.zeros((len(self.label), 2))
        for c in np.unique(self.label):
            members = np.flatnonzero(self.label == c)
            steps = [relative(self.poses[a], self.poses[b]) for a, b in zip(members[:-1], members[1:])]
            per = np.array([[np.linalg.norm(T[:3, 3]), rotation_angle_deg(T[:3, :3])] for T in steps]).reshape(-1, 2)
            out[members] = np.vstack([np.zeros((1, 2)), np.cumsum(per, axis=0)])
        return out


def build_chains(n: int, edges: dict[Pair, np.ndarray]) -> Chains:
    """Spanning forest of ``edges`` (pair -> T_ij), shortest index gaps first; each tree's poses
    composed from its smallest keyframe."""
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    tree: dict[int, list[tuple[int, np.ndarray]]] = {k: [] for k in range(n)}
    for i, j in sorted(edges, key=lambda p: (p[1] - p[0], p[0])):
        ri, rj = find(i), find(j)
        if ri == rj:
            continue
        parent[max(ri, rj)] = min(ri, rj)
        T = edges[(i, j)]
        tree[i].append((j, T))
        tree[j].append((i, invert(T)))
    label = np.array([find(k) for k in range(n)])
    poses = np.tile(np.eye(4), (n, 1, 1))
    for root in np.unique(label):
        stack = [int(root)]
        seen = {int(root)}
        while stack:
            a = stack.pop()
            for b, T in tree[a]:
                if b not in seen:
                    seen.add(b)
                    poses[b] = poses[a] @ T
                    stack.append(b)
    return Chains(label, poses)


def links_chain(d: EdgeDecision, r: PairResult, conf: GraphConfig) -> bool:
    """Whether an accepted odometry or bridge edge joins its frames into a chain unchecked.
    Odometry does. A bridge spans a pair whose odometry already failed, so its frames share even
    less; there a handful of matches can agree on a wrong pose (the room seen 180 degrees off), and
    a chain built on it would misjudge every check made against it: a bridge with fewer keypoint
    inliers than a lone join needs (and no object support) is checked as a loop closure is."""
    if d.kind == "odometry" or r.used_objects:
        return True
    return r.inliers.get("keypoints", 0) >= conf.join_single_min_inliers


@dataclass
class Resolution:
    decisions: dict[Pair, EdgeDecision]
    registered: list[int]  # keyframes of the largest chain, in order
    initial: np.ndarray  # [N x 4 x 4] poses in that chain's frame (meaningful for registered frames)
    chains: Chains  # after every join


def _proposal(chains: Chains, i: int, j: int, T_ij: np.ndarray) -> np.ndarray:
    """Where j's chain lies in i's chain (chain-of-j -> chain-of-i) if T_ij holds."""
    return chains.poses[i] @ T_ij @ invert(chains.poses[j])


def _consensus(
    group: list[Pair], chains: Chains, results: dict[Pair, PairResult], travel: np.ndarray, conf: GraphConfig
) -> tuple[list[Pair], np.ndarray, list[Pair]]:
    """The largest set of edges between two chains that agree on where one lies in the other
    (edges oriented: frame of chain a, frame of chain b), the placement they agree on, and the
    largest set among the other edges that agrees on a different one (a symmetric object seen from
    its two sides gives two such sets)."""
    proposals = [_proposal(chains, i, j, results[(i, j)].T_ij) for i, j in group]

    def agreeing(k: int, among: list[int]) -> list[int]:
        ik, jk = group[k]
        out = []
        for m in among:
            i, j = group[m]
            predicted = relative(chains.poses[i], proposals[k] @ chains.poses[j])
            dt, dr = pose_error(results[(i, j)].T_ij, predicted)
            path, turn = np.abs(travel[i] - travel[ik]) + np.abs(travel[j] - travel[jk])
            max_t, max_r = drift_allowance(conf, float(path), float(turn))
            if dt / 100.0 <= max_t and dr <= max_r:
                out.append(m)
        return out

    def largest(among: list[int]) -> tuple[list[int], int]:
        best: tuple | None = None
        for k in among:
            agree = agreeing(k, among)
            score = (len(agree), sum(results[group[m]].inliers.get("keypoints", 0) for m in agree), -k)
            if best is None or score > best[0]:
                best = (score, agree, k)
        return (best[1], best[2]) if best is not None else ([], -1)

    everything = list(range(len(group)))
    agree, k = largest(everything)
    rival, _ = largest([m for m in everything if m not in agree])
    return [group[m] for m in agree], proposals[k], [group[m] for m in rival]


def _orient(p: Pair, chains: Chains, a: int) -> Pair:
    return p if chains.label[p[0]] == a else (p[1], p[0])


def resolve(n: int, results: dict[Pair, PairResult], gated: dict[Pair, EdgeDecision], conf: GraphConfig) -> Resolution:
    """Chains, chain checks and joins over the gated decisions; see the module docstring."""
    decisions = dict(gated)
    accepted = {p: d for p, d in decisions.items() if d.accepted}
    links = {p for p, d in accepted.items() if d.kind in CHAIN_KINDS and links_chain(d, results[p], conf)}
    chains = build_chains(n, {p: results[p].T_ij for p in links})
    pending = sorted((p for p in accepted if p not in links), key=lambda p: (p[1], p[0]))
    while True:
        travel = chains.travel()
        between: list[Pair] = []
        groups: dict[tuple[int, int], list[Pair]] = {}
        for i, j in pending:
            a, b = int(chains.label[i]), int(chains.label[j])
            if a == b:
                path, turn = np.abs(travel[j] - travel[i])
                expected = relative(chains.poses[i], chains.poses[j])
                decisions[(i, j)] = check_chain(decisions[(i, j)], results[(i, j)], expected, path, turn, conf)
            else:
                between.append((i, j))
                groups.setdefault((min(a, b), max(a, b)), []).append((i, j))
        if not groups:
            break
        best, unjoined = _best_join(groups, chains, results, travel, conf)
        if best is None:
            for p, (rule, why) in unjoined.items():
                decisions[p] = replace(decisions[p], accepted=False, certain=False, rule=rule, message=why)
            break
        a, b, group, agree, X = best
        for p in group:
            d = decisions[p]
            if p in agree:
                message = f"joins two chains ({len(agree)} of {len(group)} edges agree)"
                decisions[p] = replace(d, certain=False, rule=Rule.JOIN, message=message)
            else:
                message = f"disagrees with the {len(agree)} edges joining its two chains"
                decisions[p] = replace(d, accepted=False, certain=False, rule=Rule.JOIN_DISAGREES, message=message)
        moved = chains.label == b
        chains.poses[moved] = X @ chains.poses[moved]
        chains.label[moved] = a
        joined = set(group)
        pending = [p for p in between if p not in joined]
    registered = _largest(chains.label, range(n))
    return Resolution(_outside_unregistered(decisions, registered), registered, chains.poses.copy(), chains)


def _largest(label: np.ndarray, among) -> list[int]:
    """The keyframes of the chain with most members among ``among`` (ties: the earliest frame's)."""
    among = np.array(sorted(among), dtype=int)
    labels, counts = np.unique(label[among], return_counts=True)
    main = int(labels[np.argmax(counts)])
    return [int(k) for k in among[label[among] == main]]


def _outside_unregistered(decisions: dict[Pair, EdgeDecision], registered: list[int]) -> dict[Pair, EdgeDecision]:
    inside = set(registered)
    out = dict(decisions)
    for p, d in decisions.items():
        if d.accepted and not (p[0] in inside and p[1] in inside):
            message = "outside the registered keyframes"
            out[p] = replace(d, accepted=False, certain=False, rule=Rule.UNREGISTERED, message=message)
    return out


def after_backend(resolution: Resolution, overturned: dict[Pair, EdgeDecision]) -> Resolution:
    """The resolution once the back end turned ``overturned`` down. A keyframe whose remaining
    edges no longer reach the largest chain is unregistered, like one no edge reached: left in, the
    optimizer would report it wherever its zero-weight edges let it drift."""
    decisions = {**resolution.decisions, **overturned}
    n = len(resolution.chains.label)
    kept = {p: np.eye(4) for p, d in decisions.items() if d.accepted}  # only which frames connect matters
    registered = _largest(build_chains(n, kept).label, resolution.registered)
    return replace(resolution, decisions=_outside_unregistered(decisions, registered), registered=registered)


def _best_join(
    groups: dict[tuple[int, int], list[Pair]],
    chains: Chains,
    results: dict[Pair, PairResult],
    travel: np.ndarray,
    conf: GraphConfig,
) -> tuple[tuple | None, dict[Pair, tuple[Rule, str]]]:
    """The join with the most agreeing edges, as (chain a, chain b, edges, agreeing edges, placement
    of b in a), or None; and why each refused group's edges were refused (one weak edge alone, or
    two placements each with several edges: a symmetric object seen from its two sides)."""
    scored = []
    unjoined: dict[Pair, tuple[Rule, str]] = {}
    for (a, b), group in groups.items():
        agree, X, rival = _consensus_oriented(group, a, chains, results, travel, conf)
        if len(agree) == 1 and results[agree[0]].inliers.get("keypoints", 0) < conf.join_single_min_inliers:
            weak = conf.join_single_min_inliers
            why = f"no other edge between its two chains agrees, and it has under {weak} inliers"
            unjoined.update({p: (Rule.JOIN_UNVERIFIED, why) for p in group})
        elif ambiguous(agree, rival, results):
            why = f"its two chains are joined two ways ({len(agree)} and {len(rival)} edges agree)"
            unjoined.update({p: (Rule.JOIN_AMBIGUOUS, why) for p in group})
        else:
            scored.append(((len(agree), -a, -b), (a, b, group, agree, X)))
    if not scored:
        return None, unjoined
    return max(scored, key=lambda s: s[0])[1], unjoined


def ambiguous(agree: list[Pair], rival: list[Pair], results: dict[Pair, PairResult]) -> bool:
    """Whether a rival placement (several edges agreeing on another one) has support comparable
    to the chosen one: at least half its edges and at least half its keypoint inliers. Counting
    edges alone refused fr3_cabinet58's 4 correct edges (273 inliers) closing the loop onto its
    first keyframe against 2 edges (114) that saw the cabinet from its other side."""

    def inliers(edges: list[Pair]) -> int:
        return sum(results[p].inliers.get("keypoints", 0) for p in edges)

    return len(rival) >= 2 and 2 * len(rival) >= len(agree) and 2 * inliers(rival) >= inliers(agree)


def _consensus_oriented(
    group: list[Pair], a: int, chains: Chains, results: dict[Pair, PairResult], travel: np.ndarray, conf: GraphConfig
) -> tuple[list[Pair], np.ndarray, list[Pair]]:
    """``_consensus`` with every edge seen from chain ``a``: an edge stored as (j, i) with i in a is
    used as its inverse, so all proposals say where the other chain lies in chain a."""
    oriented_results = {}
    oriented_group = []
    back: dict[Pair, Pair] = {}
    for p in group:
        q = _orient(p, chains, a)
        r = results[p]
        oriented_results[q] = r if q == p else replace(r, T_ij=invert(r.T_ij))
        oriented_group.append(q)
        back[q] = p
    agree, X, rival = _consensus(oriented_group, chains, oriented_results, travel, conf)
    return [back[q] for q in agree], X, [back[q] for q in rival]
