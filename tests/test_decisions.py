"""Edge decisions on constructed registrations: the gate's fitness-vs-overlap rule and the joins
between chains (agreement, a weak single edge, two placements)."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from omslam.config import GraphConfig
from omslam.geometry import invert, make_pose, relative
from omslam.graph.consensus import doubtful, links_chain, resolve
from omslam.graph.filters import Rule, gate
from omslam.registration.pairwise import PairResult


def test_fitness_is_judged_against_the_overlap_the_pose_predicts():
    conf = GraphConfig()
    T = make_pose(np.eye(3), [0.3, 0, 0])
    low_overlap = PairResult(0, 5, T, True, icp_fitness=0.08, overlap=0.15)  # right pose, little overlap
    assert gate(0, 5, low_overlap, conf).accepted  # an absolute 0.3 fitness gate rejected this
    short = PairResult(0, 5, T, True, icp_fitness=0.2, overlap=0.9)  # the pose predicts 90 %, ICP finds 20 %
    d = gate(0, 5, short, conf)
    assert not d.accepted and d.rule is Rule.ICP_OVERLAP


def _poses(n):
    return [make_pose(Rotation.from_euler("z", 20 * k, degrees=True).as_matrix(), [0.2 * k, 0, 0]) for k in range(n)]


def _odometry(P, ks, inliers=100):
    """Right odometry (k, k + 1) for each k in ``ks``."""
    return {
        (k, k + 1): PairResult(k, k + 1, relative(P[k], P[k + 1]), True, inliers={"keypoints": inliers}) for k in ks
    }


def _case(loops, n=6, inliers=50, conf=None, free_space=None, kinds=None):
    """A chain 0..n-2 of odometry edges, keyframe n-1 reached only by ``loops``: pair -> T_ij;
    ``inliers`` for all of them, or a dict pair -> inliers; ``free_space``: pair -> the share of
    points its pose puts in the other frame's free space (0 where not given); ``kinds``: pair ->
    the kind the run gave it (relocalization), where not a loop closure."""
    P = _poses(n)
    results = _odometry(P, range(n - 2))
    results[(n - 2, n - 1)] = PairResult(n - 2, n - 1, np.eye(4), False, "no matches")
    for (i, j), T in loops.items():
        count = inliers[(i, j)] if isinstance(inliers, dict) else inliers
        fs = (free_space or {}).get((i, j), 0.0)
        results[(i, j)] = PairResult(i, j, T, True, inliers={"keypoints": count}, free_space=fs)
    conf = conf or GraphConfig(min_fitness_ratio=0)
    gated = {p: gate(p[0], p[1], r, conf, (kinds or {}).get(p)) for p, r in results.items()}
    return P, resolve(n, results, gated, conf)


FLIP = make_pose(Rotation.from_euler("y", 180, degrees=True).as_matrix(), [0.0, 0, 2.0])


def test_agreeing_edges_join_and_a_stray_one_is_rejected():
    P = _poses(6)
    right = {(k, 5): relative(P[k], P[5]) for k in (0, 1, 2)}
    P, res = _case({**right, (3, 5): relative(P[3], P[5]) @ FLIP})
    assert 5 in res.registered
    assert all(res.decisions[p].accepted and res.decisions[p].rule is Rule.JOIN for p in right)
    assert res.decisions[(3, 5)].rule is Rule.JOIN_DISAGREES and not res.decisions[(3, 5)].accepted
    np.testing.assert_allclose(relative(res.initial[0], res.initial[5]), relative(P[0], P[5]), atol=1e-9)


# A symmetric object seen from its two sides: two edges say one place, two (flipped) another.
TWO_WAYS = {(0, 5): False, (1, 5): False, (2, 5): True, (3, 5): True}


def _two_ways(conf=None):
    P = _poses(6)
    loops = {(i, j): relative(P[i], P[j]) @ (FLIP if flip else np.eye(4)) for (i, j), flip in TWO_WAYS.items()}
    return _case(loops, conf=conf)


def test_a_keyframe_placed_two_ways_is_left_unregistered():
    """Without the step check, nothing tells the two placements apart: nor with it, where no
    step joins the two chains (a keyframe of neither chain lies between them)."""
    _, res = _two_ways(GraphConfig(min_fitness_ratio=0, join_step_factor=0))
    assert 5 not in res.registered
    assert all(res.decisions[p].rule is Rule.JOIN_AMBIGUOUS and not res.decisions[p].accepted for p in TWO_WAYS)


def test_of_two_placements_the_one_the_odometry_steps_allow_joins():
    """The flipped placement puts keyframe 5 metres from keyframe 4, where a verified step is
    0.2 m: the step check refuses it, and the two edges of the other placement join alone
    (fr3_cabinet58 at stride 3 from frame 2: 17 edges agree on the flip and 9 on the right
    placement; 8 keyframes were left out before)."""
    P, res = _two_ways()
    assert 5 in res.registered
    right = [p for p, flip in TWO_WAYS.items() if not flip]
    assert all(res.decisions[p].accepted and res.decisions[p].rule is Rule.JOIN for p in right)
    assert not any(res.decisions[p].accepted for p in TWO_WAYS if p not in right)
    np.testing.assert_allclose(relative(res.initial[0], res.initial[5]), relative(P[0], P[5]), atol=1e-9)


def _across_a_weak_odometry(one_two: np.ndarray, flip: bool, mirrored: bool = False):
    """Keyframes 0 and 1 share nothing (their odometry failed); 1's odometry to the chain 2..7 is
    ``one_two``, too weak to link (16 inliers); two strong loop closures place 0 in that chain,
    ``flip``: on the cabinet seen from its other side. ``mirrored``: the same in reverse order
    (keyframe k is 7 - k: the weak odometry 5-6 leads from the chain 0..5 to 6, and 7 is the
    keyframe placed by loop closures)."""
    n = 8
    P = _poses(n)
    results = _odometry(P, range(2, n - 1))
    results[(0, 1)] = PairResult(0, 1, np.eye(4), False, "no matches")
    results[(1, 2)] = PairResult(1, 2, one_two, True, inliers={"keypoints": 16})
    for j in (5, 6):
        T = relative(P[0], P[j])
        results[(0, j)] = PairResult(0, j, FLIP @ T if flip else T, True, inliers={"keypoints": 100})
    if mirrored:
        P = P[::-1]
        results = {
            (n - 1 - j, n - 1 - i): replace(r, i=n - 1 - j, j=n - 1 - i, T_ij=invert(r.T_ij))
            for (i, j), r in results.items()
        }
    conf = GraphConfig(min_fitness_ratio=0)
    return P, resolve(n, results, {p: gate(p[0], p[1], r, conf) for p, r in results.items()}, conf)


@pytest.mark.parametrize("mirrored", [False, True])
def test_a_keyframe_between_two_chains_is_placed_by_its_weak_odometry_to_check_the_join_across_it(mirrored):
    """fr3_cabinet58 at stride 4 from frame 3: with no step from 0 to the chain (keyframe 1 lies
    between, in neither), 0 joined it 3 m off, on 2 loop closures that saw the cabinet from its
    other side, and the right but weak 1-2 was then refused for putting 1 metres from 0. Keyframe
    1 placed by its odometry 1-2 shows the flip 2 m from 0, where a step is 0.2 m: refused, and 1
    joins. The same with the keyframe between placed from the chain before it (``mirrored``). A
    right placement of 0 joins; odometry 1-2 that is itself longer than a step places nothing (8
    of the 18 weak odometry edges in the wide-gap benchmark's rows are wrong, most by metres)."""
    k = (lambda q: 7 - q) if mirrored else (lambda q: q)
    P = _poses(8)
    right = relative(P[1], P[2])
    P, res = _across_a_weak_odometry(right, flip=True, mirrored=mirrored)
    assert res.registered == sorted(k(q) for q in range(1, 8))
    weak = tuple(sorted((k(1), k(2))))
    assert res.decisions[weak].accepted and res.decisions[weak].rule is Rule.JOIN
    for p in ((0, 5), (0, 6)):
        d = res.decisions[tuple(sorted((k(p[0]), k(p[1]))))]
        assert d.rule is Rule.JOIN_STEP and not d.accepted
        x, y = sorted((k(0), k(1)))
        assert (
            f"puts keyframes {x} and {y} 2.01 m apart ({k(1)} placed by its odometry {weak[0]}-{weak[1]})" in d.message
        )
    np.testing.assert_allclose(relative(res.initial[k(1)], res.initial[k(7)]), relative(P[k(1)], P[k(7)]), atol=1e-9)
    _, res = _across_a_weak_odometry(right, flip=False, mirrored=mirrored)
    assert res.registered == list(range(8))
    _, res = _across_a_weak_odometry(make_pose(np.eye(3), [3.0, 0, 0]), flip=False, mirrored=mirrored)
    assert k(0) in res.registered and res.decisions[tuple(sorted((k(0), k(5))))].rule is Rule.JOIN


# The room seen from its other side, as a placement of one chain in another.
W = make_pose(Rotation.from_euler("y", 180, degrees=True).as_matrix(), [1.0, 0, 2.0])


def _three_chains(a_c_flipped: bool, b_c_flipped: bool, a_b: bool = True, stray: bool = False):
    """Chains A = 0..4, B = 6..7 and C = 9..10 (strong odometry within each; 4-5, 7-8 and 8-9
    failed). Keyframe 5's odometry to 6 is right but too weak to link (16 inliers). A and B share
    four loop closures that see the room from its other side (``a_b``); A and C three strong ones,
    B and C two weaker ones, each set flipped or not; ``stray``: one more between A and C, 3-10,
    strong enough to join alone and wrong another way. No step lies between A and C or B and C."""
    n = 11
    P = _poses(n)
    results = _odometry(P, (0, 1, 2, 3, 6, 9))
    for k in (4, 7, 8):
        results[(k, k + 1)] = PairResult(k, k + 1, np.eye(4), False, "no matches")
    results[(5, 6)] = PairResult(5, 6, relative(P[5], P[6]), True, inliers={"keypoints": 16})
    loops = {p: (True, 40) for p in ((0, 6), (1, 7), (2, 6), (3, 7))} if a_b else {}
    loops |= {p: (a_c_flipped, 80) for p in ((0, 9), (1, 10), (2, 9))}
    loops |= {p: (b_c_flipped, 30) for p in ((6, 9), (7, 10))}
    for (i, j), (flip, count) in loops.items():  # a flip puts j's chain at W in i's
        T = relative(P[i], W @ P[j] if flip else P[j])
        results[(i, j)] = PairResult(i, j, T, True, inliers={"keypoints": count})
    if stray:
        off = make_pose(Rotation.from_euler("y", 90, degrees=True).as_matrix(), [0.5, 0, 1.0])
        results[(3, 10)] = PairResult(3, 10, relative(P[3], off @ P[10]), True, inliers={"keypoints": 40})
    conf = GraphConfig(min_fitness_ratio=0)
    return resolve(n, results, {p: gate(p[0], p[1], r, conf) for p, r in results.items()}, conf)


A_C, B_C = ((0, 9), (1, 10), (2, 9)), ((6, 9), (7, 10))


def test_two_joins_that_carry_a_chain_to_where_the_steps_refused_it_both_go():
    """fr3_cabinet58 at stride 4 from frame 1: the steps refused 10-12 on the cabinet's other side
    of 1-8 (keyframe 9, placed by its odometry to 10, lay metres from 8); then 13-14 joined 1-8 on
    6 flipped edges (no step between them), which put 10-12, tied to 13-14 by 3 right edges, in
    that very place: 103.7 cm. Either of the two joins may be the wrong one, so neither is made,
    nor one by what is left of their edges (at stride 5 one edge left, 162 cm off, joined alone).
    Where nothing had been refused there, the join is made and the tie refused by the steps, as
    the 0.5 Hz walk needs; where all agree with the steps, the chains join."""
    for a_c_flipped in (True, False):
        res = _three_chains(a_c_flipped=a_c_flipped, b_c_flipped=not a_c_flipped, stray=True)
        assert res.registered == [0, 1, 2, 3, 4]
        for p in (*A_C, *B_C, (3, 10)):
            d = res.decisions[p]
            assert not d.accepted and d.rule is Rule.JOIN_CLASH
            assert "placed by its odometry 5-6" in d.message
        assert "join clashes with the 2 edges joining keyframes 6-7 and keyframes 9-10" in res.decisions[(0, 9)].message
        assert "join clashes with the 3 edges joining keyframes 0-4 and keyframes 9-10" in res.decisions[(6, 9)].message
    res = _three_chains(a_c_flipped=False, b_c_flipped=True, a_b=False)
    assert res.registered == [0, 1, 2, 3, 4, 9, 10]
    assert all(res.decisions[p].accepted for p in A_C)
    assert all(res.decisions[p].rule is Rule.JOIN_STEP for p in B_C)
    res = _three_chains(a_c_flipped=False, b_c_flipped=False)
    assert res.registered == [0, 1, 2, 3, 4, 5, 6, 7, 9, 10]
    assert all(res.decisions[p].accepted for p in (*A_C, *B_C))


def test_a_rival_placement_with_half_the_edges_but_little_evidence_does_not_block_a_join():
    """fr3_cabinet58 at stride 3: 4 correct edges (273 inliers) close the loop onto keyframe 0,
    2 edges (114) see the cabinet from its other side. Counting edges alone called that ambiguous."""
    P = _poses(8)
    right = {(k, 7): relative(P[k], P[7]) for k in (0, 1, 2, 3)}
    flipped = {(k, 7): relative(P[k], P[7]) @ FLIP for k in (4, 5)}
    strong = {**{p: 70 for p in right}, **{p: 25 for p in flipped}}
    P, res = _case({**right, **flipped}, n=8, inliers=strong)
    assert 7 in res.registered
    assert all(res.decisions[p].accepted and res.decisions[p].rule is Rule.JOIN for p in right)
    assert all(res.decisions[p].rule is Rule.JOIN_DISAGREES and not res.decisions[p].accepted for p in flipped)
    # The same two rivals carrying as much evidence as the four, and no step check to tell them
    # apart: still refused.
    no_steps = GraphConfig(min_fitness_ratio=0, join_step_factor=0)
    _, res = _case({**right, **flipped}, n=8, inliers={**strong, **{p: 140 for p in flipped}}, conf=no_steps)
    assert 7 not in res.registered
    assert all(res.decisions[p].rule is Rule.JOIN_AMBIGUOUS for p in {**right, **flipped})


def test_one_weak_edge_does_not_join_but_one_strong_edge_does():
    P = _poses(6)
    weak = {(2, 5): relative(P[2], P[5])}
    _, res = _case(weak, inliers=6)
    assert 5 not in res.registered and res.decisions[(2, 5)].rule is Rule.JOIN_UNVERIFIED
    assert res.decisions[(2, 5)].message.endswith("agrees with 2-5, of 6 inliers (alone: 20 needed)")
    _, res = _case(weak, inliers=60)
    assert 5 in res.registered and res.decisions[(2, 5)].rule is Rule.JOIN


def test_a_weak_relocalization_is_no_edge_and_joins_nothing_with_the_edge_it_agrees_with():
    """fr3_cabinet58 at stride 1 with SIFT: a loop closure of 6 inliers saw the cabinet from its
    other side, too weak to join alone; relocalization, trying the frame against many others, found
    another such pose of 6 inliers that agreed with it, and the two joined the sequence's halves
    that way. A relocalization needs ``relocalization_min_inliers`` (an object counting as
    ``edge_object_inliers``); 0 takes it as a loop closure, and the flip joins."""
    P = _poses(6)
    flipped = {(2, 5): relative(P[2], P[5]) @ FLIP, (1, 5): relative(P[1], P[5]) @ FLIP}
    kinds = {(1, 5): "relocalization"}
    no_step = {"min_fitness_ratio": 0, "join_step_factor": 0}  # the flip is left to this rule alone
    _, res = _case(flipped, inliers=6, kinds=kinds, conf=GraphConfig(**no_step, relocalization_min_inliers=0))
    assert 5 in res.registered and all(res.decisions[p].rule is Rule.JOIN for p in flipped)
    _, res = _case(flipped, inliers=6, kinds=kinds, conf=GraphConfig(**no_step))
    assert 5 not in res.registered
    d = res.decisions[(1, 5)]
    assert d.rule is Rule.RELOCALIZATION_WEAK and not d.accepted and d.kind == "relocalization"
    assert d.message == "a relocalization of 6 inliers: the best of many tries needs 10"
    assert res.decisions[(2, 5)].rule is Rule.JOIN_UNVERIFIED
    # a strong relocalization is an edge and joins alone; a matched object counts as 20 inliers
    right = {(1, 5): relative(P[1], P[5])}
    _, res = _case(right, inliers=25, kinds=kinds)
    assert 5 in res.registered and res.decisions[(1, 5)].rule is Rule.JOIN
    conf = GraphConfig(min_fitness_ratio=0)
    with_object = PairResult(1, 5, right[(1, 5)], True, inliers={"keypoints": 6}, objects=[object()])
    assert gate(1, 5, with_object, conf, "relocalization").accepted
    assert not gate(1, 5, replace(with_object, objects=[]), conf, "relocalization").accepted
    assert gate(1, 5, replace(with_object, objects=[]), conf).accepted  # as a loop closure


def _bridged(bridge_inliers: int, wrong: bool = True, loops: bool = True, conf: GraphConfig | None = None, check=None):
    """Chains 0..3 and 4..7 (odometry 3-4 failed), a bridge 3-5 (``wrong``: the room seen 180
    degrees off) and two loop closures 0-5 and 1-6 that are right."""
    conf = conf or GraphConfig(min_fitness_ratio=0)
    P = _poses(8)
    results = {
        (k, k + 1): PairResult(k, k + 1, relative(P[k], P[k + 1]), True, inliers={"keypoints": 100})
        for k in range(7)
        if k != 3
    }
    results[(3, 4)] = PairResult(3, 4, np.eye(4), False, "no matches")
    T = relative(P[3], P[5]) @ (FLIP if wrong else np.eye(4))
    results[(3, 5)] = PairResult(3, 5, T, True, inliers={"keypoints": bridge_inliers})
    for i, j in ((0, 5), (1, 6)) if loops else ():
        results[(i, j)] = PairResult(i, j, relative(P[i], P[j]), True, inliers={"keypoints": 50})
    gated = {p: gate(p[0], p[1], r, conf, "bridge" if p == (3, 5) else None) for p, r in results.items()}
    return P, resolve(8, results, gated, conf, check)


def test_a_weak_wrong_bridge_is_checked_not_trusted():
    """The 0.5 Hz walk's failure: a bridge with 5 inliers, 180 degrees off, used to join two chains
    unchecked; the right loop closures were then judged against it and rejected."""
    P, res = _bridged(5)
    assert res.registered == list(range(8))
    assert res.decisions[(3, 5)].rule is Rule.JOIN_DISAGREES and not res.decisions[(3, 5)].accepted
    assert all(res.decisions[p].accepted and res.decisions[p].rule is Rule.JOIN for p in ((0, 5), (1, 6)))
    np.testing.assert_allclose(relative(res.initial[0], res.initial[7]), relative(P[0], P[7]), atol=1e-9)
    # every bridge linking unchecked (bridges_link, join_single_min_inliers 0: as before) reproduces the failure
    _, old = _bridged(5, conf=GraphConfig(min_fitness_ratio=0, join_single_min_inliers=0, bridges_link=True))
    assert all(old.decisions[p].rule is Rule.CHAIN_CONSISTENCY for p in ((0, 5), (1, 6)))
    # with bridges_link a strong bridge links its chains directly, as odometry does ...
    _, strong = _bridged(40, conf=GraphConfig(min_fitness_ratio=0, bridges_link=True))
    assert strong.decisions[(3, 5)].accepted and strong.decisions[(3, 5)].rule is Rule.LOOP_ROBUST
    # ... by default it is checked like the weak one (the 0.5 Hz walk's bridge 0-3 had 30 inliers
    # and was 179 degrees off)
    _, checked = _bridged(40)
    assert checked.decisions[(3, 5)].rule is Rule.JOIN_DISAGREES and checked.registered == list(range(8))
    # alone, a right bridge joins its chains if it is strong, and leaves them apart if it is weak
    P, res = _bridged(40, wrong=False, loops=False, conf=GraphConfig(min_fitness_ratio=0, bridges_link=False))
    assert res.registered == list(range(8)) and res.decisions[(3, 5)].rule is Rule.JOIN
    _, res = _bridged(5, wrong=False, loops=False)
    assert len(res.registered) == 4 and res.decisions[(3, 5)].rule is Rule.JOIN_UNVERIFIED


def test_a_join_that_free_space_contradicts_is_refused():
    """The 0.5 Hz walk: a bridge of 30 inliers, 180 degrees off, the only edge between two chains,
    put 8 keyframes where 34 of 51 overlapping frame pairs saw empty space. The check here is a
    test double of the depth projection (registration.verify, tested on real depth in
    test_registration.py): a frame pair contradicts a placement that puts j over 0.5 m from where
    it is. What is tested is the wiring: which frame pairs are asked, and what a refusal does."""
    from omslam.registration.verify import Projection

    P = _poses(8)
    asked = []

    def check(i, j, T_ij):
        asked.append((i, j))
        off = np.linalg.norm(T_ij[:3, 3] - relative(P[i], P[j])[:3, 3])
        return Projection(0.8, 0.5 if off > 0.5 else 0.0)

    # The step check would refuse this bridge first (2 m where a step is 0.2 m): off, so that free
    # space is what decides.
    conf = GraphConfig(min_fitness_ratio=0, join_step_factor=0)
    _, res = _bridged(40, loops=False, check=check, conf=conf)
    assert res.decisions[(3, 5)].rule is Rule.JOIN_CONTRADICTED and not res.decisions[(3, 5)].accepted
    assert len(res.registered) == 4
    # every frame of one chain (4 <= join_check_frames) against the other's, not only the edge's own pair
    assert {p for p in asked} >= {(a, b) for a in range(4) for b in range(4, 8)} or {(a, b) for a, b in asked} >= {
        (b, a) for a in range(4) for b in range(4, 8)
    }
    asked.clear()
    P, res = _bridged(40, wrong=False, loops=False, check=check, conf=conf)
    assert res.decisions[(3, 5)].rule is Rule.JOIN and res.registered == list(range(8)) and asked
    # a refused placement gives way to the next: the right loop closures join the chains
    _, res = _bridged(40, check=check, conf=conf)
    assert res.registered == list(range(8)) and res.decisions[(3, 5)].rule is Rule.JOIN_DISAGREES
    # on by default
    _, res = _bridged(40, loops=False, check=check, conf=GraphConfig(min_fitness_ratio=0, join_step_factor=0))
    assert res.decisions[(3, 5)].rule is Rule.JOIN_CONTRADICTED


def test_a_weak_join_may_put_more_points_in_free_space():
    """A right placement from weak edges is imprecise, and the chain poses around it too: the
    forced-failure walk's right odometry 7-8 (5 inliers, 10 deg off) put 3 of 9 frame pairs over
    0.25. The bound widens as the agreement does (sqrt(16 / inliers), averaged over the join's
    edges): a right bridge whose placement leaves 35 % of every frame pair's points in free space
    joins at 5 inliers (bound 0.45) and is refused at 40 (0.25). Test double of the projection as above."""
    from omslam.registration.verify import Projection

    def imprecise(i, j, T_ij):
        return Projection(0.8, 0.35)

    conf = GraphConfig(min_fitness_ratio=0, join_single_min_inliers=0)
    _, res = _bridged(5, wrong=False, loops=False, check=imprecise, conf=conf)
    assert res.decisions[(3, 5)].rule is Rule.JOIN and len(res.registered) == 8
    _, res = _bridged(40, wrong=False, loops=False, check=imprecise, conf=conf)
    assert res.decisions[(3, 5)].rule is Rule.JOIN_CONTRADICTED and len(res.registered) == 4


def test_weak_odometry_is_checked_against_the_other_edges():
    """fr3_cabinet58 at stride 4: odometry 2-3 (10
    inliers, 74 cm off) linked keyframes 1-2 to the rest unchecked. Checked, it is one of 13 edges
    between {1, 2} and the rest; 6 of them agree on the cabinet seen from behind (62 % of the
    inliers), the others on other wrong places, so the two stay apart. The step check refuses
    that join now (off here); what this test keeps is the share rule's part, with the agreeing
    wrong set under half the evidence (the default share since session 18)."""
    P = _poses(6)
    results = _odometry(P, (0, 2, 3, 4))
    results[(1, 2)] = PairResult(1, 2, relative(P[1], P[2]) @ FLIP, True, inliers={"keypoints": 10})

    def placed(angle: float) -> np.ndarray:  # where a wrong edge puts chain {2..5} (world frame)
        return make_pose(Rotation.from_euler("z", angle, degrees=True).as_matrix(), [0.0, 2.0, 0])

    flipped = {(0, 3): 150, (1, 4): 100, (0, 5): 60}  # agree on one wrong placement
    other = {(0, 4): 150, (1, 5): 120, (1, 3): 60}  # each on another: the agreeing set has 48 %
    angles = {**{p: 180.0 for p in flipped}, (0, 4): 90.0, (1, 5): -90.0, (1, 3): 45.0}
    for (i, j), n in {**flipped, **other}.items():
        T = relative(P[i], placed(angles[(i, j)]) @ P[j])
        results[(i, j)] = PairResult(i, j, T, True, inliers={"keypoints": n})
    # These placements put keyframe 2 metres from keyframe 1, which the step check refuses too: off,
    # so that the share is what decides.
    conf = GraphConfig(min_fitness_ratio=0, join_step_factor=0)
    gated = {p: gate(p[0], p[1], r, conf) for p, r in results.items()}
    res = resolve(6, results, gated, conf)
    assert res.registered == [2, 3, 4, 5]
    assert all(res.decisions[p].rule is Rule.JOIN_CONTESTED for p in [*flipped, *other, (1, 2)])
    # the same wrong set with most of the evidence (other edges weak) would join: the share decides
    for p in other:
        results[p].inliers["keypoints"] = 15
    res = resolve(6, results, {p: gate(p[0], p[1], r, conf) for p, r in results.items()}, conf)
    assert res.registered == list(range(6))
    # strong odometry still links unchecked
    assert links_chain(gated[(0, 1)], results[(0, 1)], conf) and not links_chain(gated[(1, 2)], results[(1, 2)], conf)


def test_weak_edges_widen_the_agreement_they_take_part_in():
    """The oscillating 1 Hz sweep: weak right edges (8-11 inliers) that disagreed by 16 cm / 8 deg
    made two placements of equal support, and the keyframe was unregistered. Here four edges of 5
    inliers reach a keyframe, two of them 27 cm / 8 deg from the other two: without the widening
    (agreement_inliers_ref 0) two placements, widened (sqrt(16 / 5) = 1.8 times the base) one."""
    P = _poses(6)
    off = make_pose(Rotation.from_euler("z", 8, degrees=True).as_matrix(), [0.27, 0, 0])
    loops = {
        (0, 5): relative(P[0], P[5]),
        (1, 5): relative(P[1], P[5]),
        (2, 5): relative(P[2], P[5]) @ off,
        (3, 5): relative(P[3], P[5]) @ off,
    }
    _, res = _case(loops, inliers=5)
    assert 5 in res.registered and all(res.decisions[p].rule is Rule.JOIN for p in loops)
    _, res = _case(loops, inliers=5, conf=GraphConfig(min_fitness_ratio=0, agreement_inliers_ref=0))
    assert 5 not in res.registered and all(res.decisions[p].rule is Rule.JOIN_AMBIGUOUS for p in loops)
    # strong edges are not widened: the same offsets with 100 inliers each are two placements
    _, res = _case(loops, inliers=100)
    assert 5 not in res.registered and all(res.decisions[p].rule is Rule.JOIN_AMBIGUOUS for p in loops)


def test_one_edge_alone_among_others_does_not_join():
    """The 0.5 Hz walk: odometry of 7 inliers, 127 degrees off, was the only one of three edges
    between two chains that agreed with itself, and joined them on its own (the other two were
    weaker and disagreed with it and with each other)."""
    P = _poses(6)
    turned = make_pose(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0.5, 0, 0])
    loops = {(3, 5): relative(P[3], P[5]) @ FLIP, (1, 5): relative(P[1], P[5]) @ turned}
    counts = {(3, 5): 40, (1, 5): 12}  # 77 % of the inliers: the share rule alone would let it join
    _, res = _case(loops, inliers=counts)
    assert 5 not in res.registered and all(res.decisions[p].rule is Rule.JOIN_CONTESTED for p in loops)
    # (and the step check off, which refuses the flip too)
    conf = GraphConfig(min_fitness_ratio=0, join_lone_uncontested=False, join_step_factor=0)
    _, res = _case(loops, inliers=counts, conf=conf)
    assert 5 in res.registered and res.decisions[(3, 5)].rule is Rule.JOIN


def test_a_join_needs_a_majority_of_the_evidence_between_its_chains():
    """fr3_cabinet58 at stride 3: keyframe 0's four right edges carried 62 % of the inliers, the
    rest saw the cabinet from its other side. Under the share of 0.67 it stayed unregistered; the
    step check now refuses the flipped joins the 0.67 was for, and a majority joins."""
    P = _poses(6)
    loops = {(2, 5): relative(P[2], P[5]), (3, 5): relative(P[3], P[5]), (1, 5): relative(P[1], P[5]) @ FLIP}
    counts = {(2, 5): 30, (3, 5): 30, (1, 5): 40}  # the two that agree: 60 %
    _, res = _case(loops, inliers=counts)
    assert 5 in res.registered and res.decisions[(2, 5)].rule is Rule.JOIN
    assert res.decisions[(1, 5)].rule is Rule.JOIN_DISAGREES
    _, res = _case(loops, inliers=counts, conf=GraphConfig(min_fitness_ratio=0, join_min_share=0.67))
    assert 5 not in res.registered and res.decisions[(2, 5)].rule is Rule.JOIN_CONTESTED


def test_near_misses_count_neither_for_nor_against_a_join():
    """A held-out sweep: a keyframe reached by four right SIFT edges, two of them 12-22 cm off;
    the two that agreed carried half the inliers, and the share rule refused a right join (here
    they carry 46 %, under the share of 0.5). An
    edge that misses the placement by under join_near_factor times the allowance is imprecise, not
    evidence of another placement; one far off (the room seen 180 degrees off) still counts."""
    P = _poses(6)
    # 25.5 cm off, each its own way: over the 18-24 cm allowed against frames 2 and 3, under 1.5 x
    loops = {
        (2, 5): relative(P[2], P[5]),
        (3, 5): relative(P[3], P[5]),
        (1, 5): relative(P[1], P[5]) @ make_pose(np.eye(3), [0.255, 0, 0]),
        (0, 5): relative(P[0], P[5]) @ make_pose(np.eye(3), [0, 0.255, 0]),
    }
    counts = {(2, 5): 30, (3, 5): 30, (1, 5): 35, (0, 5): 35}  # the two that agree: 46 %
    _, res = _case(loops, inliers=counts)
    assert 5 in res.registered and res.decisions[(2, 5)].rule is Rule.JOIN
    assert res.decisions[(1, 5)].rule is Rule.JOIN_DISAGREES  # still not an edge of the graph
    _, res = _case(loops, inliers=counts, conf=GraphConfig(min_fitness_ratio=0, join_near_factor=1.0))
    assert 5 not in res.registered and res.decisions[(2, 5)].rule is Rule.JOIN_CONTESTED
    turned = make_pose(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0, 1, 0])
    far = {**loops, (1, 5): relative(P[1], P[5]) @ FLIP, (0, 5): relative(P[0], P[5]) @ turned}
    _, res = _case(far, inliers=counts)
    assert 5 not in res.registered and res.decisions[(2, 5)].rule is Rule.JOIN_CONTESTED


def test_the_edges_that_join_agree_with_each_other_not_only_with_the_best():
    """The forced-failure walk's 4-6: an edge proposed from far along a chain allows that chain's
    drift, so a wrong edge near by (here 30 cm off) agreed with it while disagreeing with the right
    edge beside it. The agreeing set is pruned to edges that agree pairwise, strongest first."""
    P = _poses(11)
    loops = {
        (0, 10): relative(P[0], P[10]),  # 1.4 m of chain from the others: 0.36 m allowed against them
        (8, 10): relative(P[8], P[10]),
        (7, 10): relative(P[7], P[10]) @ make_pose(np.eye(3), [0.3, 0, 0]),  # 0.2 m from 8: 0.18 m allowed
    }
    _, res = _case(loops, n=11, inliers={(0, 10): 200, (8, 10): 150, (7, 10): 100})
    assert res.decisions[(7, 10)].rule is Rule.JOIN_DISAGREES and not res.decisions[(7, 10)].accepted
    assert all(res.decisions[p].rule is Rule.JOIN for p in ((0, 10), (8, 10)))


def test_the_placement_is_chosen_by_the_edges_that_agree_with_each_other():
    """A held-out 0.5 Hz sweep: one weak edge (5 inliers), its allowance being wide, agreed with
    at least as many of a keyframe's edges as any other edge did, but only one of them agreed with
    it and with the rest; it was chosen over four precise edges that all agree, which became a
    rival, and the keyframe was refused as joined two ways. The placement is now the largest set
    that is kept. (Here the weak edge agrees with all five, a precise one with four.)"""
    P = _poses(7)
    precise = {(k, 6): relative(P[k], P[6]) for k in (3, 4, 5)}
    loops = {
        **precise,
        (2, 6): relative(P[2], P[6]) @ make_pose(np.eye(3), [0.30, 0, 0]),  # off the precise ones
        (1, 6): relative(P[1], P[6]) @ make_pose(np.eye(3), [0.15, 0, 0]),  # weak: agrees with all
    }
    counts = {**{p: 15 for p in precise}, (2, 6): 16, (1, 6): 5}
    _, res = _case(loops, n=7, inliers=counts)
    assert 6 in res.registered
    assert all(res.decisions[p].rule is Rule.JOIN for p in (*precise, (1, 6))), res.decisions
    assert res.decisions[(2, 6)].rule is Rule.JOIN_DISAGREES


def test_travel_between_frames_follows_the_edges_that_placed_them():
    """A walk that revisits a place: 0-1-2 and 3-4-5 are chains, a loop closure puts 5 beside 0.
    Through the join, 0 and 5 are 0.05 m apart; index order through 0..5 said 1.05 m."""
    from omslam.graph.consensus import build_chains

    step = make_pose(np.eye(3), [0.2, 0, 0])
    chains = build_chains(6, {(0, 1): step, (1, 2): step, (3, 4): step, (4, 5): step})
    beside = make_pose(np.eye(3), [0.05, 0, 0])
    X = beside @ np.linalg.inv(chains.poses[5])  # chain 3 in chain 0, so that 5 lies 5 cm from 0
    chains.join(0, 3, X, 0, 5, beside)
    travel = chains.travel()
    np.testing.assert_allclose(travel.between(0, 5), [0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(travel.between(2, 3), [0.4 + 0.05 + 0.4, 0.0], atol=1e-12)
    np.testing.assert_allclose(travel.between(1, 2), [0.2, 0.0], atol=1e-12)


def test_a_keyframe_whose_edges_the_back_end_all_turned_down_is_unregistered():
    """The 500-keyframe walk's last error: keyframe 472 joined by four weak edges that agreed, GNC
    then weighed all four 0, and the optimizer left the keyframe 3.5 m off in the trajectory."""
    from dataclasses import replace

    from omslam.graph.consensus import after_backend

    P = _poses(6)
    _, res = _case({(k, 5): relative(P[k], P[5]) for k in (1, 2, 3)})
    assert 5 in res.registered
    cut = {p: replace(res.decisions[p], accepted=False, rule=Rule.GNC) for p in ((1, 5), (2, 5), (3, 5))}
    after = after_backend(res, cut)
    assert after.registered == [0, 1, 2, 3, 4]
    assert all(after.decisions[p].rule is Rule.GNC for p in cut)
    # one edge left is enough to keep it
    kept = after_backend(res, {p: cut[p] for p in ((1, 5), (2, 5))})
    assert kept.registered == [0, 1, 2, 3, 4, 5]


def _two_routes(conf: GraphConfig, strong: int, weak: int):
    """Frame 2 reached two ways that disagree by 10 cm: directly (``weak`` inliers) and through
    frame 1 (two edges of ``strong`` inliers). Returns frame 2's optimized translation."""
    from omslam.graph.filters import EdgeDecision
    from omslam.graph.posegraph import optimize
    from omslam.pipeline.run import edge_of

    def result(i, j, x, n):
        r = PairResult(i, j, make_pose(np.eye(3), [x, 0, 0]), True, inliers={"keypoints": n})
        r.information = np.diag([100.0] * 3 + [float(n)] * 3)
        return r

    pairs = {(0, 1): result(0, 1, 0.5, strong), (1, 2): result(1, 2, 0.5, strong), (0, 2): result(0, 2, 1.1, weak)}
    edges = [
        edge_of(EdgeDecision(i, j, "odometry", True, True, Rule.ODOMETRY, ""), r, conf) for (i, j), r in pairs.items()
    ]
    return optimize([0, 1, 2], edges, conf).poses[2][0, 3]


def test_an_edge_weighs_as_many_inliers_as_carry_it():
    conf = GraphConfig(robust="none")
    # Inverse-variance weights: the route through frame 1 has two edges of 400 inliers (variance
    # 2/400), the direct edge 25 (1/25), so frame 2 lands at (1.0 * 200 + 1.1 * 25) / 225 = 1.011 m ...
    assert abs(_two_routes(conf, 400, 25) - 1.0111) < 1e-3
    assert abs(_two_routes(conf, 25, 400) - 1.0970) < 1e-3  # (1.0 * 12.5 + 1.1 * 400) / 412.5
    # ... where a fixed tolerance per edge gave 1.067 m (weights 1/2 and 1) whatever the counts.
    fixed = GraphConfig(robust="none", edge_weighting="fixed")
    assert abs(_two_routes(fixed, 400, 25) - 1.0667) < 1e-3
    # The scale cancels: only the ratio of the counts matters.
    assert (
        abs(_two_routes(GraphConfig(robust="none", edge_inliers_ref=10), 400, 25) - _two_routes(conf, 400, 25)) < 1e-6
    )


def test_an_edge_that_puts_much_in_free_space_neither_links_nor_joins():
    """A synthetic walk with ALIKED past a repeating wall: odometry 50-51 (82 inliers, 41 cm off,
    12 % of its points in space the other frame saw empty) linked keyframe 51 unchecked, a loop
    closure onto 51 that agreed with it (14 %) joined, and 51, 24 and 78 all ended 42 cm off. Here
    keyframe 4 is reached only by such edges: odometry 3-4 and a loop closure 1-4 that agree on a
    pose 40 cm off. They are refused (Rule.FREE_SPACE) and 4 is unregistered; with the rule off
    (edge_max_free_space 1) the odometry links 4 where it is not."""
    P = _poses(5)
    off = make_pose(np.eye(3), [0.4, 0, 0])
    results = _odometry(P, range(3))
    results[(3, 4)] = PairResult(3, 4, relative(P[3], P[4]) @ off, True, inliers={"keypoints": 82}, free_space=0.12)
    results[(1, 4)] = PairResult(1, 4, relative(P[1], P[4]) @ off, True, inliers={"keypoints": 36}, free_space=0.14)
    conf = GraphConfig(min_fitness_ratio=0)
    res = resolve(5, results, {p: gate(p[0], p[1], r, conf) for p, r in results.items()}, conf)
    assert res.registered == [0, 1, 2, 3]
    assert all(res.decisions[p].rule is Rule.FREE_SPACE and not res.decisions[p].accepted for p in ((3, 4), (1, 4)))
    assert res.decisions[(3, 4)].message.startswith("puts 12% of the points in space the other frame saw empty")
    # a weak right pose a few degrees off puts points in free space too: the bound widens as the
    # agreement does (sqrt(16 / 5) = 1.8 times 10 % at 5 inliers)
    weak = PairResult(3, 4, relative(P[3], P[4]), True, inliers={"keypoints": 5}, free_space=0.12)
    assert doubtful(results[(3, 4)], conf) and not doubtful(weak, conf)
    conf = GraphConfig(min_fitness_ratio=0, edge_max_free_space=1.0)
    res = resolve(5, results, {p: gate(p[0], p[1], r, conf) for p, r in results.items()}, conf)
    assert res.registered == list(range(5)) and res.decisions[(3, 4)].accepted


def test_a_doubtful_edge_still_counts_against_a_join_it_misses():
    """fr3_cabinet58 at stride 3: refusing the doubtful edges outright let a wrong join through
    (46 cm ATE), because they had been the evidence against it. Keyframe 5 is reached by two edges
    that agree on the room seen 180 degrees off (30 inliers each): alone they join it there. With
    two doubtful edges beside them (40 each, each on another placement) the two carry 43 % of the
    evidence, and 5 stays apart; the doubtful edges are refused for their free space, and so is a
    doubtful loop closure inside the chain, although it agrees with the chain."""
    P = _poses(6)
    turned = make_pose(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0, 1, 0])
    flipped = {(2, 5): relative(P[2], P[5]) @ FLIP, (3, 5): relative(P[3], P[5]) @ FLIP}
    _, res = _case(flipped, inliers=30, conf=GraphConfig(min_fitness_ratio=0, join_step_factor=0))  # (no step check)
    assert 5 in res.registered and res.decisions[(2, 5)].rule is Rule.JOIN
    doubtful = {(1, 5): relative(P[1], P[5]) @ turned, (0, 5): relative(P[0], P[5]), (0, 3): relative(P[0], P[3])}
    results = _odometry(P, range(4))
    results[(4, 5)] = PairResult(4, 5, np.eye(4), False, "no matches")
    results.update({p: PairResult(*p, T, True, inliers={"keypoints": 30}) for p, T in flipped.items()})
    results.update(
        {p: PairResult(*p, T, True, inliers={"keypoints": 40}, free_space=0.12) for p, T in doubtful.items()}
    )
    conf = GraphConfig(min_fitness_ratio=0)
    res = resolve(6, results, {p: gate(p[0], p[1], r, conf) for p, r in results.items()}, conf)
    assert 5 not in res.registered
    assert all(res.decisions[p].rule is Rule.JOIN_CONTESTED for p in flipped)
    assert all(res.decisions[p].rule is Rule.FREE_SPACE and not res.decisions[p].accepted for p in doubtful)


def test_a_doubtful_edge_that_agrees_with_a_join_is_still_no_edge():
    """Two right loop closures join keyframe 5; a third, right too but doubtful (12 % in free
    space), agrees with them: the join stands, and the doubtful one is refused for its free space,
    not as disagreeing and not as a member of the join."""
    P = _poses(6)
    loops = {(2, 5): relative(P[2], P[5]), (3, 5): relative(P[3], P[5]), (0, 5): relative(P[0], P[5])}
    counts = {(2, 5): 100, (3, 5): 100, (0, 5): 40}
    _, res = _case(loops, inliers=counts, free_space={(0, 5): 0.12})
    assert 5 in res.registered and all(res.decisions[p].rule is Rule.JOIN for p in ((2, 5), (3, 5)))
    assert res.decisions[(0, 5)].rule is Rule.FREE_SPACE and not res.decisions[(0, 5)].accepted
    _, res = _case(loops, inliers=counts)
    assert res.decisions[(0, 5)].rule is Rule.JOIN and "3 of 3" in res.decisions[(0, 5)].message


def test_chains_apart_from_the_registered_ones_are_segments_split_where_one_weak_edge_holds_them():
    """Keyframes 0-4 are the registered chain; 5-6 and 7-8 are chains of their own that weak
    odometry (6, 7) joins. Beside the trajectory a join is weighed against it; a segment has
    nothing to weigh it against, so the weak edge alone does not make 5-8 one segment."""
    from omslam.graph.consensus import segments

    P = _poses(9)
    conf = GraphConfig(min_fitness_ratio=0)
    for weak, expected in ((7, [[5, 6], [7, 8]]), (100, [[5, 6, 7, 8]])):
        results = _odometry(P, [0, 1, 2, 3, 5, 7])
        results[(4, 5)] = PairResult(4, 5, np.eye(4), False, "no matches")
        results[(6, 7)] = PairResult(6, 7, relative(P[6], P[7]), True, inliers={"keypoints": weak})
        gated = {p: gate(p[0], p[1], r, conf) for p, r in results.items()}
        res = resolve(9, results, gated, conf)
        assert res.registered == [0, 1, 2, 3, 4]
        assert res.outside[(6, 7)].accepted  # it joined 5-6 and 7-8 (odometry may, alone)
        assert segments(res, results, conf) == expected


def test_a_weak_edge_far_off_the_optimized_poses_is_rejected_with_the_solution_check():
    """GNC weighs an edge's residual by its information, and five inliers give little: a loop
    closure 0.6 m off keeps a full weight. ``graph.solution_check`` measures it against the
    optimized poses in metres and degrees instead, rejects it and optimizes again without it."""
    from omslam.graph.consensus import Resolution, build_chains
    from omslam.pipeline.run import optimize_registered

    P = _poses(6)
    results = _odometry(P, range(5))
    off = make_pose(np.eye(3), [0.6, 0, 0])
    results[(1, 4)] = PairResult(1, 4, relative(P[1], P[4]) @ off, True, inliers={"keypoints": 5})
    results[(0, 3)] = PairResult(0, 3, relative(P[0], P[3]), True, inliers={"keypoints": 80})
    for check in (False, True):
        conf = GraphConfig(min_fitness_ratio=0, solution_check=check)
        decisions = {p: gate(p[0], p[1], r, conf) for p, r in results.items()}
        assert decisions[(1, 4)].accepted and not decisions[(1, 4)].certain
        chains = build_chains(6, {p: r.T_ij for p, r in results.items() if p[1] == p[0] + 1})
        graph, decided = optimize_registered(Resolution(decisions, list(range(6)), chains.poses, chains), results, conf)
        assert decided[(1, 4)].accepted != check and decided[(0, 3)].accepted
        assert (decided[(1, 4)].rule is Rule.SOLUTION) == check
        assert check or graph.weights[(1, 4)] >= conf.gnc_min_weight  # GNC alone keeps it


def test_a_join_that_puts_consecutive_keyframes_metres_apart_is_refused_with_the_step_check():
    """Three loop closures agree on placing keyframe 5 three metres past where the verified
    odometry (0.2 m a step) could have taken the camera from keyframe 4, as a symmetric object's
    flip does. The step check (``graph.join_step_factor``, on by default) refuses that join; off,
    it joins."""
    P = _poses(6)
    flipped = P[5] @ make_pose(np.eye(3), [3.0, 0, 0])
    loops = {(k, 5): relative(P[k], flipped) for k in (0, 1, 2)}
    _, res = _case(loops, conf=GraphConfig(min_fitness_ratio=0, join_step_factor=0))
    assert 5 in res.registered and all(res.decisions[p].rule is Rule.JOIN for p in loops)
    _, res = _case(loops)
    assert 5 not in res.registered
    assert all(res.decisions[p].rule is Rule.JOIN_STEP and not res.decisions[p].accepted for p in loops)
    message = res.decisions[(0, 5)].message
    assert "puts keyframes 4 and 5 2.97 m apart (verified odometry: up to 0.20 m; allowed" in message


def test_the_step_check_allows_for_the_drift_between_the_joins_edge_and_the_step():
    """A join is exact at the edge that placed it; further along the chains their poses drift.
    Keyframes 5-9 are a chain whose odometry is 30 % short (as a scale drift gives); two right
    loop closures to keyframe 9 place it, so keyframe 5, four steps back, lands about 0.2 m off and
    the missed step 4-5 reads longer than 1.5 times the longest verified step. The travel from the
    edges (0.8 m in one chain, 0.56 m in the other) allows that: the join stands. The 100-keyframe
    walk's right join (BENCHMARKS.md, 2026-12-18, session 18) was refused without this."""
    P = _poses(10)
    results = _odometry(P, range(4))
    for k in range(5, 9):
        T = relative(P[k], P[k + 1])
        T[:3, 3] *= 0.7
        results[(k, k + 1)] = PairResult(k, k + 1, T, True, inliers={"keypoints": 100})
    results[(4, 5)] = PairResult(4, 5, np.eye(4), False, "no matches")
    for i in (0, 1):
        results[(i, 9)] = PairResult(i, 9, relative(P[i], P[9]), True, inliers={"keypoints": 80})
    conf = GraphConfig(min_fitness_ratio=0)
    res = resolve(10, results, {p: gate(p[0], p[1], r, conf) for p, r in results.items()}, conf)
    assert res.registered == list(range(10)), [d.message for d in res.decisions.values() if not d.accepted]
    step = float(np.linalg.norm(relative(res.initial[4], res.initial[5])[:3, 3]))
    assert step > conf.join_step_factor * 0.2  # what the step alone would have refused
