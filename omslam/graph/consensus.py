"""Which registered edges the pose graph gets, checked against what is verified, with no guessed frame.

1. Chains: keyframes joined by accepted odometry with ``odometry_link_min_inliers`` (and by
   bridges, where ``bridges_link`` is set; ``links_chain``); the other odometry and bridges are
   checked as loop closures are. Poses within a chain compose its edges along a spanning
   tree (shortest edges first), the chain's first frame at the identity.
2. A loop closure inside a chain must agree with the chain up to its drift (``check_chain``), the
   drift of the travel along the edges that placed the two frames (``Travel``).
3. Loop closures between two chains each propose where one chain lies in the other. The largest set
   of proposals that agree with each other, pairwise, joins the two (``Rule.JOIN``); the others are
   rejected (``Rule.JOIN_DISAGREES``). Joins repeat, best supported first, until no loop closure
   links two chains; loop closures that a join puts inside one chain are then checked against it.
   Two chains joined by one edge alone need that edge to have ``join_single_min_inliers``, unless
   it is odometry. Two chains that a rival set of edges places elsewhere with comparable support
   stay apart (``ambiguous``), unless the odometry's steps refuse one of the two placements and
   not the other (``_steps_decide``, ``_leap``: consecutive keyframes, one in each chain, or two
   keyframes across one of neither chain placed by its weak odometry). A join that, with another
   join sharing one of its chains, carries the third chain to where the steps refused edges
   before is refused, and so is the other (``_carried_leap``, ``Rule.JOIN_CLASH``). Two chains also stay apart
   where their agreeing edges carry under ``join_min_share`` of the inliers between them (edges that
   miss the placement by under ``join_near_factor`` times the allowance count neither way), or
   where their agreeing edge is one alone among others (``join_lone_uncontested``; both
   ``Rule.JOIN_CONTESTED``: what links them disagrees, on one placement or many). Edges agree up
   to the drift allowance, widened for weak edges (``filters.edge_spread``). An edge whose pose
   puts more than ``edge_max_free_space`` of a frame in the other's free space (``doubtful``)
   links and joins nothing and is refused (``Rule.FREE_SPACE``), but counts against a join it
   misses. Where the frames' depth is at hand (``check``) and ``join_contradicted_share`` is set,
   the placement a join agrees on must also fit the free space of the frames around it
   (``placement_contradictions``, the bound widened by the join's ``edge_spread``); a
   contradicted one rejects its edges (``Rule.JOIN_CONTRADICTED``) and the two chains' other
   edges are weighed again.
4. The registered keyframes are the largest chain. Edges outside it are ``Rule.UNREGISTERED``: a
   keyframe no verified edge reaches is reported, never placed by a motion model. After the back
   end, so is one whose edges it all turned down (``after_backend``). The other chains of two
   keyframes or more are segments (``segments``): each can be optimized on its own, in its own
   frame, over the edges its chain accepted (``Resolution.outside``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cache

import numpy as np

from ..config import GraphConfig
from ..geometry import invert, pose_error, relative, rotation_angle_deg
from ..registration.pairwise import PairResult
from ..registration.verify import Projection
from .filters import EdgeDecision, Rule, check_chain, drift_allowance, edge_evidence, edge_spread

Pair = tuple[int, int]
CHAIN_KINDS = ("odometry", "bridge")
# Frame pair (i, j) at the relative pose T_ij (j's camera in i's) -> the overlap that pose predicts
# and the share of points it puts in space the other frame saw empty (registration.verify on the
# two depth images).
FreeSpaceCheck = Callable[[int, int, np.ndarray], Projection]


def _step(T: np.ndarray) -> np.ndarray:
    """[2] the length (m) and turn (deg) of one relative pose."""
    return np.array([np.linalg.norm(T[:3, 3]), rotation_angle_deg(T[:3, :3])])


@dataclass
class Travel:
    """Path (m) and turn (deg) between two keyframes of one chain along the edges that placed
    them: in index order through a segment (frames linked by odometry and bridges), and across the
    edge each join placed a chain by. Joined chains are trees of segments. Index order through a
    joined chain is no path at all: on a walk that revisits places (0.5 Hz, 1 m between keyframes)
    it made frames that one loop closure placed side by side 20 m apart, and let drift of metres
    pass as agreement."""

    along: np.ndarray  # [N x 2] cumulative path and turn through each segment in index order
    segment: np.ndarray  # [N] each keyframe's segment
    links: dict[int, list[tuple[int, int, int, np.ndarray]]]  # segment -> (other, frame here, frame there, step)

    def __post_init__(self) -> None:
        self._from: dict[int, dict[int, tuple[int, np.ndarray]]] = {}

    def between(self, x: int, y: int) -> np.ndarray:
        """[2] path and turn from keyframe x to keyframe y (of the same chain)."""
        if self.segment[x] == self.segment[y]:
            return np.abs(self.along[y] - self.along[x])
        reached = self._from.get(x)
        if reached is None:
            reached = self._from[x] = self._walk(x)
        entry, walked = reached[int(self.segment[y])]
        return walked + np.abs(self.along[y] - self.along[entry])

    def _walk(self, x: int) -> dict[int, tuple[int, np.ndarray]]:
        """Every segment reachable from x's: the frame the path enters it by, and the travel to there."""
        out = {int(self.segment[x]): (x, np.zeros(2))}
        stack = [int(self.segment[x])]
        while stack:
            s = stack.pop()
            entry, walked = out[s]
            for other, here, there, step in self.links.get(s, []):
                if other not in out:
                    out[other] = (there, walked + np.abs(self.along[here] - self.along[entry]) + step)
                    stack.append(other)
        return out


@dataclass
class Chains:
    label: np.ndarray  # [N] each keyframe's chain (the chain's first keyframe)
    poses: np.ndarray  # [N x 4 x 4] each keyframe's pose in its chain (camera-to-chain)
    segment: np.ndarray  # [N] the chain each keyframe was linked into before any join
    joins: list[tuple[int, int, np.ndarray]] = field(default_factory=list)  # (frame, frame, step) per join

    def __post_init__(self) -> None:
        self._along = np.zeros((len(self.label), 2))
        for c in np.unique(self.segment):
            members = np.flatnonzero(self.segment == c)
            steps = [_step(relative(self.poses[a], self.poses[b])) for a, b in zip(members[:-1], members[1:])]
            self._along[members] = np.vstack([np.zeros((1, 2)), np.cumsum(np.array(steps).reshape(-1, 2), axis=0)])

    def join(self, a: int, b: int, X: np.ndarray, i: int, j: int, T_ij: np.ndarray) -> None:
        """Chain b placed in chain a at X, by the edge i-j (i in a, j in b)."""
        moved = self.label == b
        self.poses[moved] = X @ self.poses[moved]
        self.label[moved] = a
        self.joins.append((i, j, _step(T_ij)))

    def travel(self) -> Travel:
        links: dict[int, list[tuple[int, int, int, np.ndarray]]] = {}
        for i, j, step in self.joins:
            si, sj = int(self.segment[i]), int(self.segment[j])
            links.setdefault(si, []).append((sj, i, j, step))
            links.setdefault(sj, []).append((si, j, i, step))
        return Travel(self._along, self.segment, links)


@dataclass
class Steps:
    """What the odometry says about the camera's steps between consecutive keyframes."""

    verified: np.ndarray  # [M] the length (m) of each odometry edge that links a chain
    # (k, k + 1) -> T: accepted odometry too weak to link (odometry_link_min_inliers), not decided yet
    unlinked: dict[Pair, np.ndarray] = field(default_factory=dict)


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
    return Chains(label, poses, label.copy())


def links_chain(d: EdgeDecision, r: PairResult, conf: GraphConfig) -> bool:
    """Whether an accepted odometry or bridge edge joins its frames into a chain unchecked. A
    bridge spans a pair whose odometry already failed, so its frames share even less; there a
    handful of matches can agree on a wrong pose (the room seen 180 degrees off), and a chain built
    on it would misjudge every check made against it: a bridge with fewer keypoint inliers than a
    lone join needs (and no object support), or every bridge without ``bridges_link``, is checked
    as a loop closure is. Odometry links unless it has under ``odometry_link_min_inliers``:
    fr3_cabinet58 stride 4's odometry 2-3 (10 inliers, 74 cm off) linked two keyframes placed by no
    right edge. Checked, weak and right odometry still joins where the other edges agree with it
    (the oscillating 1 Hz sweep's, 11 inliers and 15 cm off, once weak edges widen the agreement:
    ``filters.edge_spread``; BENCHMARKS.md, 2026-12-17, night)."""
    if doubtful(r, conf):
        return False
    if r.used_objects:
        return True
    inliers = r.inliers.get("keypoints", 0)
    if d.kind == "odometry":
        return inliers >= conf.odometry_link_min_inliers
    return conf.bridges_link and inliers >= conf.join_single_min_inliers


def doubtful(r: PairResult, conf: GraphConfig) -> bool:
    """Whether an edge's pose puts too much of a frame in the other's free space to be an edge
    (``edge_max_free_space``). Such an edge is refused, but it still speaks against a join whose
    placement it misses: two chains that some registrations relate one way and doubtful ones
    another are not known to lie either way. The bound widens for weak edges as the agreement
    does (``filters.edge_spread``): a right pose a few degrees off puts points in free space too."""
    return r.free_space > free_space_bound(r, conf)


def free_space_bound(r: PairResult, conf: GraphConfig) -> float:
    return conf.edge_max_free_space * edge_spread(conf, r)


@dataclass
class Resolution:
    decisions: dict[Pair, EdgeDecision]
    registered: list[int]  # keyframes of the largest chain, in order
    initial: np.ndarray  # [N x 4 x 4] poses in each keyframe's chain's frame (its first keyframe's)
    chains: Chains  # after every join
    # The accepted decisions of the edges outside the registered keyframes, as they were before
    # Rule.UNREGISTERED replaced them (a segment's edges).
    outside: dict[Pair, EdgeDecision] = field(default_factory=dict)


def _proposal(chains: Chains, i: int, j: int, T_ij: np.ndarray) -> np.ndarray:
    """Where j's chain lies in i's chain (chain-of-j -> chain-of-i) if T_ij holds."""
    return chains.poses[i] @ T_ij @ invert(chains.poses[j])


def _fits(
    chains: Chains,
    X: np.ndarray,
    anchor: Pair,
    p: Pair,
    T_ij: np.ndarray,
    travel: Travel,
    spread: float,
    conf: GraphConfig,
    factor: float = 1.0,
    carried: float = 0.0,
) -> bool:
    """Whether the edge p = (i, j) at T_ij (i in chain a, j in chain b) says what X, a placement of
    chain b in chain a proposed at ``anchor`` (frame in a, frame in b), predicts: up to ``factor``
    times the drift allowance (``spread``) of the travel from the anchor's frames to i and j, and
    ``carried`` metres more (a placement composed through a third chain)."""
    (i, j), (ia, jb) = p, anchor
    dt, dr = pose_error(T_ij, relative(chains.poses[i], X @ chains.poses[j]))
    path, turn = travel.between(ia, i) + travel.between(jb, j)
    max_t, max_r = drift_allowance(conf, float(path) + carried, float(turn), spread)
    return dt / 100.0 <= factor * max_t and dr <= factor * max_r


def _oriented(p: Pair, r: PairResult, chains: Chains, a: int) -> tuple[Pair, np.ndarray]:
    """Edge p and its pose seen from chain ``a``: (frame in a, other frame), T that way round."""
    q = p if chains.label[p[0]] == a else (p[1], p[0])
    return q, (r.T_ij if q == p else invert(r.T_ij))


@dataclass
class Consensus:
    """What the edges between two chains say about where one lies in the other."""

    agree: list[Pair]  # the largest set that agree with each other, pairwise
    placement: np.ndarray  # [4 x 4] where they put the second chain in the first
    rival: list[Pair]  # the largest set among the others that agrees on another placement
    near: list[Pair]  # others that miss the placement by under join_near_factor x the allowance
    anchor: Pair  # the edge whose proposal the placement is


@dataclass
class Join:
    """Two chains that the edges between them would join."""

    a: int  # the chains (each its first keyframe's index)
    b: int
    group: list[Pair]  # every edge between them, as stored
    agree: list[Pair]  # those that agree on the placement
    placement: np.ndarray  # [4 x 4] where chain b lies in chain a
    anchor: tuple[int, int, np.ndarray]  # the edge it came from: frame in a, frame in b, its pose

    def frame_in(self, chain: int) -> int:
        """The anchor's frame in ``chain`` (a or b)."""
        return self.anchor[0] if chain == self.a else self.anchor[1]

    def placing(self, chain: int) -> np.ndarray:
        """Where the other chain lies in ``chain`` (a or b)."""
        return self.placement if chain == self.a else invert(self.placement)


def _consensus(
    group: list[Pair], chains: Chains, results: dict[Pair, PairResult], travel: Travel, conf: GraphConfig
) -> Consensus:
    """The consensus of edges between two chains, all oriented frame of chain a, frame of chain b
    (a symmetric object seen from its two sides gives an agreeing and a rival set)."""
    proposals = [_proposal(chains, i, j, results[(i, j)].T_ij) for i, j in group]

    @cache  # the search for the largest agreeing set asks about each pair many times
    def agrees(k: int, m: int, factor: float = 1.0) -> bool:
        """Whether edge m says what edge k's placement predicts, up to (``factor`` times) the drift
        of the chain paths between their frames."""
        spread = edge_spread(conf, results[group[k]], results[group[m]])
        return _fits(chains, proposals[k], group[k], group[m], results[group[m]].T_ij, travel, spread, conf, factor)

    def inliers(m: int) -> int:
        return results[group[m]].inliers.get("keypoints", 0)

    everything = list(range(len(group)))
    voting = [m for m in everything if not doubtful(results[group[m]], conf)]
    agree, k = _largest_agreeing(voting, agrees, inliers)
    if k < 0:  # only doubtful edges: no placement
        return Consensus([], np.eye(4), [], [], group[0])
    rival, _ = _largest_agreeing([m for m in voting if m not in agree], agrees, inliers)
    near = []
    if conf.join_near_factor > 1:  # the pruned members of the star are near misses too
        near = [m for m in everything if m not in agree and agrees(k, m, conf.join_near_factor)]
    return Consensus(_pick(group, agree), proposals[k], _pick(group, rival), _pick(group, near), group[k])


def _mutual(k: int, star: list[int], agrees: Callable[[int, int], bool], inliers: Callable[[int], int]) -> list[int]:
    """Of the edges that agree with k's placement (``star``), those that agree with each other too
    (strongest first): a placement proposed from far along a chain allows that chain's drift, and a
    wrong edge from near by passed it while the right edge beside it disagreed with it."""
    kept: list[int] = []
    for m in sorted(star, key=lambda m: (m != k, -inliers(m), m)):
        if all(agrees(q, m) and agrees(m, q) for q in kept):
            kept.append(m)
    return kept


def _largest_agreeing(
    among: list[int], agrees: Callable[[int, int], bool], inliers: Callable[[int], int]
) -> tuple[list[int], int]:
    """The largest set of edges that agree with each other (then the most inliers), and the edge
    whose placement it is; ([], -1) for no edges. Ranked by the set that is kept, not by all that
    agree with k: a weak edge's wide allowance agrees with edges that then disagree with each
    other. On a held-out 0.5 Hz sweep the placement of one odometry edge of 5 inliers agreed with
    at least as many edges as any other, but only one of them agreed with it and with the rest: it
    won over 4 precise edges that all agree, which were then a rival and refused the join
    (BENCHMARKS.md, 2026-12-23, session 27). Between edges whose kept sets tie, the placement is
    that of the edge most others agree with: with the first of them instead, the forced-failure
    walk of tests/test_wide_gaps.py placed a keyframe by its odometry where a loop closure that
    more edges agree with had placed it, and lost 4 keyframes."""
    best: tuple | None = None
    for k in among:
        star = [m for m in among if agrees(k, m)]
        kept = _mutual(k, star, agrees, inliers)
        score = (len(kept), sum(inliers(m) for m in kept), len(star), -k)
        if best is None or score > best[0]:
            best = (score, kept, k)
    if best is None:
        return [], -1
    return best[1], best[2]


def _pick(group: list[Pair], members: list[int]) -> list[Pair]:
    return [group[m] for m in members]


@dataclass
class _Round:
    """What one round of joins decides by: the chains as they are, every pair's registration, the
    travel along the chains, the odometry's steps, the edges the steps refused in earlier rounds
    (``stepped``) and the free-space check of a placement (None: none)."""

    chains: Chains
    results: dict[Pair, PairResult]
    travel: Travel
    steps: Steps
    stepped: set[Pair]
    check: FreeSpaceCheck | None
    conf: GraphConfig


def resolve(
    n: int,
    results: dict[Pair, PairResult],
    gated: dict[Pair, EdgeDecision],
    conf: GraphConfig,
    check: FreeSpaceCheck | None = None,
) -> Resolution:
    """Chains, chain checks and joins over the gated decisions; see the module docstring. Without
    ``check`` no placement is checked against free space."""
    decisions = dict(gated)
    accepted = {p: d for p, d in decisions.items() if d.accepted}
    links = {p for p, d in accepted.items() if d.kind in CHAIN_KINDS and links_chain(d, results[p], conf)}
    chains = build_chains(n, {p: results[p].T_ij for p in links})
    verified = np.array([np.linalg.norm(results[p].T_ij[:3, 3]) for p in links if p[1] == p[0] + 1])
    pending = sorted((p for p in accepted if p not in links), key=lambda p: (p[1], p[0]))
    stepped: set[Pair] = set()  # the edges the odometry's steps refused (Rule.JOIN_STEP)
    while True:
        travel = chains.travel()
        steps = Steps(verified, _weak_odometry(pending, decisions, results, conf))
        between: list[Pair] = []
        groups: dict[tuple[int, int], list[Pair]] = {}
        for i, j in pending:
            a, b = int(chains.label[i]), int(chains.label[j])
            if a == b and doubtful(results[(i, j)], conf):
                decisions[(i, j)] = _refused(decisions[(i, j)], Rule.FREE_SPACE, _doubtful_why(results[(i, j)], conf))
            elif a == b:
                path, turn = travel.between(i, j)
                expected = relative(chains.poses[i], chains.poses[j])
                decisions[(i, j)] = check_chain(decisions[(i, j)], results[(i, j)], expected, path, turn, conf)
            else:
                between.append((i, j))
                groups.setdefault((min(a, b), max(a, b)), []).append((i, j))
        if not groups:
            break
        rnd = _Round(chains, results, travel, steps, stepped, check, conf)
        candidates, unjoined = _candidate_joins(groups, decisions, rnd)
        if not candidates:
            for p, (rule, why) in unjoined.items():
                decisions[p] = _refused(decisions[p], rule, why)
            break
        best, others = candidates[0], candidates[1:]
        refused = _refusals(rnd, best, others)
        if refused:
            decisions.update({p: _refused(decisions[p], *why) for p, why in refused.items()})
            stepped |= {p for p, (rule, _) in refused.items() if rule is Rule.JOIN_STEP}
            pending = [p for p in pending if p not in refused]
            continue
        decisions.update(_join_decisions(best.group, best.agree, decisions, results, conf))
        i, j, T_ij = best.anchor
        chains.join(best.a, best.b, best.placement, i, j, T_ij)
        joined = set(best.group)
        pending = [p for p in between if p not in joined]
    registered = _largest(chains.label, range(n))
    decisions, outside = _outside_unregistered(decisions, registered)
    return Resolution(decisions, registered, chains.poses.copy(), chains, outside)


def _weak_odometry(
    pending: list[Pair], decisions: dict[Pair, EdgeDecision], results: dict[Pair, PairResult], conf: GraphConfig
) -> dict[Pair, np.ndarray]:
    """The odometry among the undecided edges ``pending`` that is still accepted and not doubtful:
    (k, k + 1) -> its pose (``Steps.unlinked``)."""
    return {
        p: results[p].T_ij
        for p in pending
        if p[1] == p[0] + 1 and decisions[p].accepted and not doubtful(results[p], conf)
    }


def _join_decisions(
    group: list[Pair],
    agree: list[Pair],
    decisions: dict[Pair, EdgeDecision],
    results: dict[Pair, PairResult],
    conf: GraphConfig,
) -> dict[Pair, EdgeDecision]:
    """The decisions on the edges between two chains once ``agree`` joined them."""
    out = {}
    for p in group:
        if p in agree:
            message = f"joins two chains ({len(agree)} of {len(group)} edges agree)"
            out[p] = replace(decisions[p], certain=False, rule=Rule.JOIN, message=message)
        elif doubtful(results[p], conf):
            out[p] = _refused(decisions[p], Rule.FREE_SPACE, _doubtful_why(results[p], conf))
        else:
            message = f"disagrees with the {len(agree)} edges joining its two chains"
            out[p] = _refused(decisions[p], Rule.JOIN_DISAGREES, message)
    return out


def _doubtful_why(r: PairResult, conf: GraphConfig) -> str:
    bound = free_space_bound(r, conf)
    return f"puts {r.free_space:.0%} of the points in space the other frame saw empty (over {bound:.0%})"


def _refused(d: EdgeDecision, rule: Rule, message: str) -> EdgeDecision:
    return replace(d, accepted=False, certain=False, rule=rule, message=message)


def _refusal(
    rnd: _Round, a: int, b: int, X: np.ndarray, anchor: Pair, n_edges: int, spread: float
) -> tuple[Rule, str] | None:
    """What refuses chain b at X in chain a (proposed by the edge ``anchor``, frame in a and frame
    in b), and why: the odometry's steps (``_leap``), then free space (without ``rnd.check``, or with
    ``join_contradicted_share`` 0, it refuses nothing)."""
    if (leap := _leap(rnd, a, b, X, anchor)) is not None:
        return Rule.JOIN_STEP, leap
    conf = rnd.conf
    if rnd.check is None or conf.join_contradicted_share <= 0:
        return None
    bound = conf.join_max_violation * spread
    bad, overlapping = placement_contradictions(rnd.chains, a, b, X, rnd.check, conf, bound)
    if bad >= 2 and bad >= conf.join_contradicted_share * overlapping:
        pairs = f"{bad} of {overlapping} overlapping frame pairs"
        return Rule.JOIN_CONTRADICTED, f"free space contradicts where its {n_edges} edges put the two chains ({pairs})"
    return None


def _refusals(rnd: _Round, join: Join, others: list[Join]) -> dict[Pair, tuple[Rule, str]]:
    """The edges refused instead of making ``join`` (none: it is made), and why: its agreeing
    edges, where its placement is refused (``_refusal``); all its edges and another join's, where
    the two carry a third chain to a place the steps refused before (``_carried_leap``)."""
    results, conf = rnd.results, rnd.conf
    spread = edge_spread(conf, *(results[p] for p in join.agree))
    own = _refusal(rnd, join.a, join.b, join.placement, join.anchor[:2], len(join.agree), spread)
    if own is not None:
        return dict.fromkeys(join.agree, own)
    carried = _carried_leap(rnd, join, others)
    if carried is None:
        return {}
    tie, why = carried

    def span(chain: int) -> str:
        members = np.flatnonzero(rnd.chains.label == chain)
        return f"keyframes {members.min()}-{members.max()}" if len(members) > 1 else f"keyframe {members[0]}"

    def refusals(one: Join, other: Join) -> dict[Pair, tuple[Rule, str]]:
        """Every edge between one's two chains: they are not joined now, and what is left of them
        would be weighed without the edges that agreed (fr3_cabinet58 at stride 5: one edge of
        31 inliers, 162 cm off, then joined keyframe 0 alone)."""
        ends = " and ".join(span(c) for c in (other.a, other.b))
        clash = Rule.JOIN_CLASH, f"its chains' join clashes with the {len(other.agree)} edges joining {ends}: {why}"
        return {
            p: (Rule.FREE_SPACE, _doubtful_why(results[p], conf)) if doubtful(results[p], conf) else clash
            for p in one.group
        }

    return {**refusals(tie, join), **refusals(join, tie)}


def _carried_leap(rnd: _Round, join: Join, others: list[Join]) -> tuple[Join, str] | None:
    """Another join (``others``) that shares one chain with ``join`` and, with it, puts its third
    chain next to ``join``'s other chain where the steps refuse it (``_leap``), at the place where
    edges between those two put it that the steps refused before (``rnd.stepped``); and why. It is the
    same wrong placement again, carried by one of the two joins, and nothing here tells which:
    both go. fr3_cabinet58 at stride 4 from frame 1 joined keyframes 13-14 to 1-8 on 6 edges that
    saw the cabinet from its other side, with no step between them to check; 3 right edges tie
    10-12 to 13-14, and 10-12's own flipped edges to 1-8 had been refused (keyframe 9, placed by
    its odometry to 10, lay 2.46 m from 8). A clash with no refused edges behind it stays a
    clash: on the 0.5 Hz walk a right join of keyframe 0 (2 edges) clashed with 0-3, one edge
    180 deg off that the steps refuse once 0 has joined, and refusing both cost the walk 34 cm."""
    label = rnd.chains.label
    for tie in others:
        shared = {join.a, join.b} & {tie.a, tie.b}
        if len(shared) != 1:
            continue
        (s,) = shared
        o = join.b if s == join.a else join.a
        c = tie.b if s == tie.a else tie.a
        before = [p for p in rnd.stepped if {int(label[p[0]]), int(label[p[1]])} == {o, c}]
        if not before:
            continue
        carried = float(rnd.travel.between(join.frame_in(s), tie.frame_in(s))[0])  # through chain s
        X = invert(join.placing(s)) @ tie.placing(s)  # chain c in chain o
        anchor = (join.frame_in(o), tie.frame_in(c))
        if not any(_refused_here(rnd, X, anchor, p, o, carried) for p in before):
            continue
        if _leap(rnd, tie.a, tie.b, tie.placement, tie.anchor[:2]):
            continue  # the tie is refused on its own when its turn comes
        if why := _leap(rnd, o, c, X, anchor, carried):
            return tie, why
    return None


def _refused_here(rnd: _Round, X: np.ndarray, anchor: Pair, p: Pair, a: int, carried: float) -> bool:
    """Whether the refused edge p between chain a and another one says what X (that chain in a,
    composed through a third chain) predicts, as an edge agrees with a join (``_fits``)."""
    r = rnd.results[p]
    q, T = _oriented(p, r, rnd.chains, a)
    return _fits(rnd.chains, X, anchor, q, T, rnd.travel, edge_spread(rnd.conf, r), rnd.conf, carried=carried)


@dataclass
class _Placed:
    """Chain b placed at X in another chain by the edge ``anchor`` (frame in that chain, frame in
    b), with ``carried`` metres of travel through a third chain where X was composed through it."""

    chains: Chains
    b: int
    X: np.ndarray
    anchor: Pair
    travel: Travel
    chain_drift: float
    carried: float = 0.0

    def pose(self, q: int) -> np.ndarray:
        """Keyframe q's pose in the other chain's frame."""
        return self.X @ self.chains.poses[q] if self.chains.label[q] == self.b else self.chains.poses[q]

    def drift(self, q: int) -> float:
        """The drift allowance over the travel from the join's edge to keyframe q (and, for chain
        b's keyframes, the travel ``carried``)."""
        in_b = self.chains.label[q] == self.b
        path = float(self.travel.between(self.anchor[1] if in_b else self.anchor[0], q)[0])
        return self.chain_drift * (path + (self.carried if in_b else 0.0))


def _leap(rnd: _Round, a: int, b: int, X: np.ndarray, anchor: Pair, carried: float = 0.0) -> str | None:
    """Why the odometry's steps refuse chain b at X in chain a: consecutive keyframes, one in
    each, put further apart than a step could be. A step may be ``join_step_factor`` times the
    longest verified one (``steps.verified``, at least ``chain_base_m``), plus what the two chains
    may have drifted (``chain_drift``) over the travel from the join's edge ``anchor`` (frame in a,
    frame in b) to those two keyframes: the placement is exact only at that edge. None without
    enough verified steps (or with the factor 0). Only the length: a fast turn is what odometry
    misses most (a 1 Hz sweep: verified steps up to 31 deg, unverified ones of 73 deg).

    A keyframe of neither chain between the two (k in one, k + 2 in the other) is placed by its
    unlinked odometry to one of them (``steps.unlinked``, itself no longer than a step), and its
    step to the other is checked the same way: otherwise a join across a keyframe whose own
    odometry is weak has no step to check. fr3_cabinet58 at stride 4 from frame 3 joined keyframe
    0 across keyframe 1 on two loop closures that saw the cabinet from its other side (57.0 cm;
    placed by its odometry 1-2, keyframe 1 shows 0 1.96 m away, and the row is at 2.0 cm)."""
    steps, conf = rnd.steps, rnd.conf
    if conf.join_step_factor <= 0 or len(steps.verified) < max(1, conf.join_step_min_links):
        return None
    longest = float(steps.verified.max())
    step = conf.join_step_factor * max(longest, conf.chain_base_m)
    label = rnd.chains.label
    at = _Placed(rnd.chains, b, X, anchor, rnd.travel, conf.chain_drift, carried)

    def apart(x: int, y: int, first: np.ndarray, second: np.ndarray, bound: float, how: str = "") -> str | None:
        length = float(np.linalg.norm(relative(first, second)[:3, 3]))
        if length <= bound:
            return None
        x, y = sorted((x, y))
        return (
            f"puts keyframes {x} and {y} {length:.2f} m apart{how} (verified odometry: up to {longest:.2f} m; "
            f"allowed {bound:.2f} m)"
        )

    ends = ((label[:-1] == a) & (label[1:] == b)) | ((label[:-1] == b) & (label[1:] == a))
    for k in map(int, np.flatnonzero(ends)):  # each k with k in one chain and k + 1 in the other
        if why := apart(k, k + 1, at.pose(k), at.pose(k + 1), step + at.drift(k) + at.drift(k + 1)):
            return why
    for (k, m), T in steps.unlinked.items():  # odometry k -> m = k + 1
        own = float(np.linalg.norm(T[:3, 3]))
        if own > step:
            continue
        for known, free, far, pose in ((k, m, m + 1, T), (m, k, k - 1, invert(T))):
            if not (0 <= far < len(label)) or {int(label[known]), int(label[far])} != {a, b}:
                continue
            if int(label[free]) in (a, b):
                continue
            bound = step + at.drift(known) + at.drift(far) + conf.chain_drift * own
            how = f" ({free} placed by its odometry {k}-{m})"
            if why := apart(free, far, at.pose(known) @ pose, at.pose(far), bound, how):
                return why
    return None


def _largest(label: np.ndarray, among) -> list[int]:
    """The keyframes of the chain with most members among ``among`` (ties: the earliest frame's)."""
    among = np.array(sorted(among), dtype=int)
    labels, counts = np.unique(label[among], return_counts=True)
    main = int(labels[np.argmax(counts)])
    return [int(k) for k in among[label[among] == main]]


def _outside_unregistered(
    decisions: dict[Pair, EdgeDecision], registered: list[int]
) -> tuple[dict[Pair, EdgeDecision], dict[Pair, EdgeDecision]]:
    """The decisions with the accepted edges outside ``registered`` refused, and those edges'
    accepted decisions."""
    inside = set(registered)
    out = dict(decisions)
    outside = {}
    for p, d in decisions.items():
        if d.accepted and not (p[0] in inside and p[1] in inside):
            out[p] = _refused(d, Rule.UNREGISTERED, "outside the registered keyframes")
            outside[p] = d
    return out, outside


def segments(resolution: Resolution, results: dict[Pair, PairResult], conf: GraphConfig) -> list[list[int]]:
    """The chains other than the registered keyframes' with two keyframes or more, largest first
    (ties: the earliest first keyframe first), each in order. A chain that one edge under
    ``join_single_min_inliers`` alone holds together is split there: within the registered
    keyframes such an edge (odometry) is weighed against the rest of the trajectory, a segment has
    nothing else to weigh it against (the 0.5 Hz walk: odometry of 7 inliers, 4 m and 127 deg off,
    joined two halves of a chain apart from the trajectory)."""
    label = resolution.chains.label
    # Keyframes the back end cut off the registered ones stay in their chain: not a segment.
    main = {int(label[k]) for k in resolution.registered}
    edges = [p for p in resolution.outside if int(label[p[0]]) not in main and label[p[0]] == label[p[1]]]
    weak = [p for p in edges if edge_evidence(results[p], conf) < conf.join_single_min_inliers]
    held = [p for p in edges if p not in _cut_edges(edges, weak)]
    n = len(label)
    parts = build_chains(n, {p: np.eye(4) for p in held}).label  # only which keyframes connect matters
    others: dict[tuple[int, int], list[int]] = {}
    for k in range(n):
        if int(label[k]) not in main:
            others.setdefault((int(label[k]), int(parts[k])), []).append(k)
    found = [frames for frames in others.values() if len(frames) >= 2]
    return sorted(found, key=lambda frames: (-len(frames), frames[0]))


def _cut_edges(edges: list[Pair], candidates: list[Pair]) -> set[Pair]:
    """The ``candidates`` without which their two keyframes no longer connect over ``edges``."""
    cut = set()
    for c in candidates:
        adjacent: dict[int, set[int]] = {}
        for i, j in edges:
            if (i, j) != c:
                adjacent.setdefault(i, set()).add(j)
                adjacent.setdefault(j, set()).add(i)
        seen, todo = {c[0]}, [c[0]]
        while todo:
            for m in adjacent.get(todo.pop(), ()):
                if m not in seen:
                    seen.add(m)
                    todo.append(m)
        if c[1] not in seen:
            cut.add(c)
    return cut


def after_backend(resolution: Resolution, overturned: dict[Pair, EdgeDecision]) -> Resolution:
    """The resolution once the back end turned ``overturned`` down. A keyframe whose remaining
    edges no longer reach the largest chain is unregistered, like one no edge reached: left in, the
    optimizer would report it wherever its zero-weight edges let it drift."""
    decisions = {**resolution.decisions, **overturned}
    n = len(resolution.chains.label)
    kept = {p: np.eye(4) for p, d in decisions.items() if d.accepted}  # only which frames connect matters
    registered = _largest(build_chains(n, kept).label, resolution.registered)
    decisions, outside = _outside_unregistered(decisions, registered)
    return replace(resolution, decisions=decisions, registered=registered, outside={**resolution.outside, **outside})


def _candidate_joins(
    groups: dict[tuple[int, int], list[Pair]], decisions: dict[Pair, EdgeDecision], rnd: _Round
) -> tuple[list[Join], dict[Pair, tuple[Rule, str]]]:
    """The joins that the groups of edges between two chains propose, best first (the most
    agreeing edges, then the most inliers among them), and why each refused group's edges were
    refused (one weak edge alone that is not odometry, two placements each with several edges, as
    a symmetric object seen from its two sides gives, or agreeing edges that carry too little of
    the evidence)."""
    results, conf = rnd.results, rnd.conf
    scored = []
    unjoined: dict[Pair, tuple[Rule, str]] = {}
    for (a, b), group in groups.items():
        found, anchor = _consensus_oriented(group, a, rnd.chains, results, rnd.travel, conf)
        agree, rival, X = found.agree, found.rival, found.placement
        doubts = {p: (Rule.FREE_SPACE, _doubtful_why(results[p], conf)) for p in group if doubtful(results[p], conf)}
        if not agree:
            unjoined.update(doubts)
            continue
        support = evidence(agree, results, conf)
        total = evidence([p for p in group if p not in found.near], results, conf)
        lone = agree[0] if len(agree) == 1 else None
        if lone and decisions[lone].kind != "odometry" and support < conf.join_single_min_inliers:
            # Every edge of the group gets this message, a strong one that disagrees with the lone
            # edge too: it names the edge whose inliers fall short.
            (i, j), weak = lone, conf.join_single_min_inliers
            why = (
                f"no other edge between its two chains agrees with {i}-{j}, of {support} inliers (alone: {weak} needed)"
            )
            unjoined.update({p: (Rule.JOIN_UNVERIFIED, why) for p in group})
        elif ambiguous(agree, rival, results, conf) and not _steps_decide(rnd, a, b, X, anchor[:2], rival):
            why = f"its two chains are joined two ways ({len(agree)} and {len(rival)} edges agree)"
            unjoined.update({p: (Rule.JOIN_AMBIGUOUS, why) for p in group})
        elif lone and len(group) > 1 and conf.join_lone_uncontested:
            why = f"the only one of {len(group)} edges between its two chains that agrees with itself"
            unjoined.update({p: (Rule.JOIN_CONTESTED, why) for p in group})
        elif support < conf.join_min_share * total:
            why = (
                f"the {len(agree)} of {len(group)} edges that agree carry {100 * support / total:.0f} % "
                "of the inliers between the chains"
            )
            unjoined.update({p: (Rule.JOIN_CONTESTED, why) for p in group})
        else:
            scored.append(((len(agree), support, -a, -b), Join(a, b, group, agree, X, anchor)))
        unjoined.update(doubts)
    scored.sort(key=lambda s: s[0], reverse=True)
    return [join for _, join in scored], unjoined


def _steps_decide(rnd: _Round, a: int, b: int, X: np.ndarray, anchor: Pair, rival: list[Pair]) -> bool:
    """Whether the odometry's steps (``_leap``) refuse exactly one of two placements of chain b in
    chain a: X, the chosen edges' (placed by the edge ``anchor``), and the one the rival edges
    agree on. Then the join is not ambiguous: the refused placement goes (if it is the chosen one,
    ``_refusal`` refuses its edges and the rival's are weighed again without them). A symmetric
    cabinet seen from its two sides gives two such placements, and the wrong one puts a keyframe
    metres from the next."""
    other, (i, j, _) = _consensus_oriented(rival, a, rnd.chains, rnd.results, rnd.travel, rnd.conf)
    chosen_leaps = _leap(rnd, a, b, X, anchor) is not None
    rival_leaps = _leap(rnd, a, b, other.placement, (i, j)) is not None
    return chosen_leaps != rival_leaps


def placement_contradictions(
    chains: Chains, a: int, b: int, X: np.ndarray, check: FreeSpaceCheck, conf: GraphConfig, max_violation: float
) -> tuple[int, int]:
    """(frame pairs that put over ``max_violation`` of their points in free space, frame pairs
    predicted to overlap) if chain b lies at X in chain a: up to ``join_check_frames`` frames of
    the smaller chain, spread over it, each against as many frames of the other, nearest where X
    puts them. The edges that proposed X passed their own free-space check; a wrong placement shows
    in the frames around them. On the 0.5 Hz walk a bridge of 30 inliers, 180 degrees off, put 8
    keyframes where 34 of 51 overlapping frame pairs contradict it. A symmetric cabinet seen from
    behind is not caught (fr3_cabinet58 at stride 4: 0 of 16); the step check is what refuses
    that one (``_leap``)."""
    small, large = np.flatnonzero(chains.label == b), np.flatnonzero(chains.label == a)
    if len(small) > len(large):
        small, large, X = large, small, invert(X)
    k = conf.join_check_frames
    sampled = small[np.linspace(0, len(small) - 1, min(k, len(small))).round().astype(int)]
    centres = chains.poses[large][:, :3, 3]
    bad = overlapping = 0
    for q in sampled:
        placed = X @ chains.poses[q]
        nearest = large[np.argsort(np.linalg.norm(centres - placed[:3, 3], axis=1), kind="stable")[:k]]
        for p in nearest:
            seen = check(int(p), int(q), relative(chains.poses[p], placed))
            if seen.overlap >= conf.join_min_overlap:
                overlapping += 1
                bad += seen.violating > max_violation
    return bad, overlapping


def evidence(edges: list[Pair], results: dict[Pair, PairResult], conf: GraphConfig) -> int:
    """The evidence behind some edges (``filters.edge_evidence`` summed)."""
    return sum(edge_evidence(results[p], conf) for p in edges)


def ambiguous(agree: list[Pair], rival: list[Pair], results: dict[Pair, PairResult], conf: GraphConfig) -> bool:
    """Whether a rival placement (several edges agreeing on another one) has support comparable
    to the chosen one: at least half its edges and at least half its evidence. Counting edges
    alone refused fr3_cabinet58's 4 correct edges (273 inliers) closing the loop onto its first
    keyframe against 2 edges (114) that saw the cabinet from its other side."""
    strong = 2 * evidence(rival, results, conf) >= evidence(agree, results, conf)
    return len(rival) >= 2 and 2 * len(rival) >= len(agree) and strong


def _consensus_oriented(
    group: list[Pair], a: int, chains: Chains, results: dict[Pair, PairResult], travel: Travel, conf: GraphConfig
) -> tuple[Consensus, tuple[int, int, np.ndarray]]:
    """``_consensus`` with every edge seen from chain ``a``: an edge stored as (j, i) with i in a is
    used as its inverse, so all proposals say where the other chain lies in chain a. Its edges are
    returned as stored, with the edge the placement came from as (frame in a, frame in b, its pose
    that way round)."""
    oriented_results = {}
    oriented_group = []
    back: dict[Pair, Pair] = {}
    for p in group:
        q, T = _oriented(p, results[p], chains, a)
        oriented_results[q] = results[p] if q == p else replace(results[p], T_ij=T)
        oriented_group.append(q)
        back[q] = p
    found = _consensus(oriented_group, chains, oriented_results, travel, conf)
    i, j = found.anchor
    stored = [[back[q] for q in edges] for edges in (found.agree, found.rival, found.near)]
    return Consensus(stored[0], found.placement, stored[1], stored[2], back[(i, j)]), (
        i,
        j,
        oriented_results[(i, j)].T_ij,
    )
