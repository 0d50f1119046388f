"""The loop-closure budget: candidates screened by mutual nearest neighbours, and a keyframe that
has enough loop closures stops trying more."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from conftest import FR1

from omslam.config import preset
from omslam.data import open_sequence
from omslam.graph.pairs import mutual_neighbours, screened_order
from omslam.pipeline.run import run


def test_mutual_neighbours_count_shared_descriptors(rng):
    a = rng.normal(size=(200, 64))
    assert mutual_neighbours(a, a) == 200
    shared = np.concatenate([a[:50] + 0.01 * rng.normal(size=(50, 64)), rng.normal(size=(150, 64))])
    assert mutual_neighbours(a, shared) == 50  # the shared ones; chance neighbours are not similar
    assert mutual_neighbours(a, rng.normal(size=(200, 64))) == 0
    assert mutual_neighbours(a, np.zeros((0, 64))) == 0


def test_nearest_words_in_chunks_are_those_of_all_descriptors_at_once(rng):
    from omslam.graph.pairs import nearest_word

    centroids = rng.normal(size=(64, 128))
    for n in (0, 1, 31, 32, 33, 1024):  # chunks of 32: none, a part of one, exactly some, a remainder
        d = rng.normal(size=(n, 128)).astype(np.float32)
        whole = np.argmin(((d[:, None, :] - centroids[None]) ** 2).sum(-1), axis=1)
        assert np.array_equal(nearest_word(d, centroids), whole) and len(whole) == n


def test_screened_order_puts_the_most_similar_partner_first(rng):
    base = rng.normal(size=(100, 32))
    descriptors = [
        rng.normal(size=(100, 32)),
        base + 0.01 * rng.normal(size=(100, 32)),
        rng.normal(size=(100, 32)),
        base,
    ]
    order = screened_order([(0, 3), (1, 3), (2, 3)], descriptors)
    assert order[3][0] == (1, 3) and sorted(order[3]) == [(0, 3), (1, 3), (2, 3)]


@pytest.mark.heavy
def test_a_keyframe_with_enough_loop_closures_tries_no_more(tmp_path):
    conf = preset("tum")
    conf.stride, conf.mesh = 1, False
    conf.features.extractor = "sift"
    conf.graph.max_all_pairs = 0  # 9 frames: candidates per frame, as on a long sequence
    conf.graph.candidates_per_frame = 4
    # One solve of the refinement (Huber), not five or six: the refinement is not what this test is
    # about, and it was half of the test's time; it still runs, as the stage after the loop closures.
    conf.graph.refine_weight_rounds = conf.graph.refine_noise_rounds = 0
    seq = open_sequence(FR1)
    full = run(conf, seq, tmp_path / "all")
    conf.graph.loop_enough = 1

    class Recorder:
        descriptions: list[str] = []

        def add_task(self, description, *a, **kw):
            self.descriptions.append(description)

        def advance(self, task, advance=1):
            pass

        def update(self, task, *, description):
            self.descriptions.append(description)

    progress = Recorder()
    # The same folder again (a copy): the registrations come from its cache, the budget does not
    # change them; which pairs are tried, skipped and decided is what the test is about.
    shutil.copytree(tmp_path / "all", tmp_path / "budget")
    budget = run(conf, seq, tmp_path / "budget", progress=progress)
    s_full, s_budget = full.summary, budget.summary
    assert s_budget.loop_candidates == s_full.loop_candidates and s_budget.loops_skipped > 0
    assert s_budget.pairs_tried == s_full.pairs_tried - s_budget.loops_skipped
    loops = [p for p in budget.results if p[1] - p[0] > 1]
    per_frame = {j: sum(budget.decisions[p].accepted for p in loops if p[1] == j) for j in range(len(budget.sequence))}
    assert all(v <= 1 for v in per_frame.values())  # none tried past its first that passed
    assert budget.summary.registered == len(budget.sequence)
    np.testing.assert_allclose(budget.trajectory.positions, full.trajectory.positions, atol=0.01)
    loop_stage = [d for d in progress.descriptions if d.startswith("loop closures:")]
    assert loop_stage[-1].endswith(f"{s_budget.loops_skipped} skipped")
    assert progress.descriptions[-1] == "global refinement"  # the stage after them shows too


def test_the_budget_counts_only_loop_closures_that_can_be_edges():
    """A loop closure that passes its own checks but puts too much in free space (graph.
    edge_max_free_space) is refused by the graph, so it does not use up a keyframe's budget."""
    from omslam.config import GraphConfig
    from omslam.pipeline.run import passes
    from omslam.registration.pairwise import PairResult

    conf = GraphConfig(min_fitness_ratio=0)
    T = np.eye(4)
    T[0, 3] = 0.5
    assert passes(0, 5, PairResult(0, 5, T, True, inliers={"keypoints": 80}, free_space=0.02), conf)
    assert not passes(0, 5, PairResult(0, 5, T, True, inliers={"keypoints": 80}, free_space=0.12), conf)
    assert not passes(0, 5, PairResult(0, 5, T, False, "no matches"), conf)
