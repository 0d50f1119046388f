"""Wide gaps between keyframes: a hand-held sweep at 1 Hz where consecutive keyframes often share
nothing but keyframes a sweep apart do. Every correct edge should be kept, no wrong one, and no
keyframe guessed."""

import dataclasses
import json
import shutil

import cv2
import numpy as np
import pytest

from omslam.config import preset
from omslam.data import open_sequence
from omslam.data.frame import groundtruth
from omslam.evaluation.report import plot_ate
from omslam.geometry import make_pose, pose_error, relative
from omslam.graph.filters import Rule
from omslam.pipeline import run as run_mod
from omslam.pipeline.outputs import evaluate_result, write_results, write_run_folder
from omslam.pipeline.run import run
from omslam.registration.verify import project
from omslam.synth.generate import SynthConfig, generate
from omslam.trajectory import read_tum


@pytest.fixture(scope="session")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "sweep"
    # The exposure of the sequence these tests were designed on (a random walk, exposure_memory 1):
    # with today's mean-reverting default keyframe 7's two edges (13 inliers each) disagree by more
    # than the join allows, and it is unregistered.
    conf = SynthConfig(
        scene_seed=3, frames=15, fps=1.0, speed=2.0, path="sweep", width=320, height=240, exposure_memory=1.0
    )
    generate(conf, out)
    return out


def sift_conf():
    conf = preset("tum")
    conf.stride, conf.mesh = 1, False
    conf.features.extractor = "sift"
    return conf


@pytest.fixture(scope="session")
def sweep_run(sweep, tmp_path_factory):
    """One run of the sweep and its folder. The tests that change only what comes after the
    registration of a pair rerun in a copy of the folder, from its cached features and pairs."""
    out = tmp_path_factory.mktemp("sweep_run") / "r"
    return run(sift_conf(), open_sequence(sweep), out), out


# The tests of the sweep on one pytest-xdist worker (--dist loadgroup), so that it and its run are
# made once.
SWEEP_WORKER = pytest.mark.xdist_group("sweep")


def rerun_in_copy(folder, tmp_path):
    shutil.copytree(folder, tmp_path / "r")
    return tmp_path / "r"


def correctness(result):
    """pair -> True/False (within 15 deg / 30 cm of the truth) for every registered pair."""
    poses = [r.pose for r in result.sequence.records]
    out = {}
    for (i, j), r in result.results.items():
        if r.success:
            dt, dr = pose_error(r.T_ij, relative(poses[i], poses[j]))
            out[(i, j)] = dt <= 30 and dr <= 15
    return out


@SWEEP_WORKER
def test_consecutive_keyframes_that_share_nothing_still_give_a_trajectory(sweep, sweep_run):
    seq = open_sequence(sweep)
    frames = [seq[k] for k in range(len(seq))]
    overlaps = [
        project(relative(a.pose, b.pose), a.depth, b.depth, a.K, 10).overlap for a, b in zip(frames, frames[1:])
    ]
    assert sum(o == 0 for o in overlaps) >= 5  # the sequence has the wide gaps this test is about

    result = sweep_run[0]
    ok = correctness(result)
    decisions = result.decisions
    wrong_accepted = [p for p, c in ok.items() if not c and decisions[p].accepted]
    correct_rejected = [p for p, c in ok.items() if c and not decisions[p].accepted]
    assert not wrong_accepted
    assert len(correct_rejected) <= 0.1 * sum(ok.values()), [decisions[p].message for p in correct_rejected]
    assert result.summary.odometry_failed >= 5
    assert result.summary.registered == len(seq) and not result.summary.unregistered
    # The camera turns where it stands, so ATE says little (a motionless estimate scores 3.3 cm, this
    # run 4.5 cm): the test is on rotation. Measured: every keyframe within 6.5 deg of the truth;
    # the constant-velocity back end that this replaced put 12 of 15 keyframes 45-103 deg off.
    assert evaluate_result(result, groundtruth(seq)).ate.stats.rmse < 0.08
    est = result.trajectory.poses()
    truth = np.stack([r.pose for r in seq.records])
    for k in range(len(est)):
        assert pose_error(relative(est[0], est[k]), relative(truth[0], truth[k]))[1] < 10.0, k


@SWEEP_WORKER
def test_an_injected_wrong_edge_is_rejected(sweep, sweep_run, tmp_path, monkeypatch):
    """A wrong loop closure that passed every pairwise check (here injected after registration) must
    not enter the graph: its chains already agree on something else."""
    seq = open_sequence(sweep)
    poses = [r.pose for r in seq.records]
    target = (2, 7)  # five keyframes apart: one sweep, a real overlap
    real = run_mod.registered

    def corrupting(frames, pairs, i, j, context, *a, **kw):
        r, cached = real(frames, pairs, i, j, context, *a, **kw)
        if (i, j) == target:
            wrong = relative(poses[i], poses[j]) @ make_pose(cv2.Rodrigues(np.array([0.0, 0.6, 0.0]))[0], [0.5, 0, 0.2])
            r.T_ij, r.success, r.reason = wrong, True, ""
        return r, cached

    monkeypatch.setattr(run_mod, "registered", corrupting)  # also on the pairs read from the cache
    result = run(sift_conf(), seq, rerun_in_copy(sweep_run[1], tmp_path))
    d = result.decisions[target]
    # JOIN_CONTESTED: keyframe 2's two right edges (7 and 5 inliers) carry only half the evidence
    # against the wrong one (12, the real pair's), so keyframe 2 stays unregistered (measured).
    refusing = (Rule.JOIN_DISAGREES, Rule.JOIN_CONTESTED, Rule.CHAIN_CONSISTENCY, Rule.GNC)
    assert not d.accepted and d.rule in refusing, d
    assert evaluate_result(result, groundtruth(seq)).ate.stats.rmse < 0.08


@SWEEP_WORKER
def test_a_keyframe_that_matches_nothing_is_reported_not_guessed(sweep, tmp_path, monkeypatch):
    import omslam.graph.pairs as pairs_mod

    built = []
    real_bow = pairs_mod.bag_of_words
    monkeypatch.setattr(pairs_mod, "bag_of_words", lambda *a, **kw: built.append(1) or real_bow(*a, **kw))
    broken = tmp_path / "sweep"
    shutil.copytree(sweep, broken)
    seq = open_sequence(broken)
    name = seq.records[7].name
    cv2.imwrite(str(broken / "rgb" / f"{name}.png"), np.full((240, 320, 3), 90, np.uint8))
    conf = sift_conf()
    conf.graph.max_all_pairs = 30  # a pair budget: the blank frame is tried again by relocalization
    result = run(conf, open_sequence(broken), tmp_path / "r")
    s = result.summary
    assert s.unregistered == [name] and s.registered == len(seq) - 1
    assert s.relocalization_pairs > 0
    assert len(built) == 1  # loop candidates and relocalization share one bag of words
    assert all(not d.accepted for (i, j), d in result.decisions.items() if 7 in (i, j))
    write_run_folder(result, tmp_path / "r")
    traj = read_tum(tmp_path / "r" / "trajectory.txt")
    assert len(traj) == len(seq) - 1 and seq.records[7].timestamp not in traj.stamps


@pytest.mark.heavy
def test_failed_odometry_in_the_middle_does_not_gate_loop_closures(tmp_path, monkeypatch):
    """The 500-keyframe failure's mechanism: a run of failed odometry pairs mid-sequence. The loop
    closures across it must still be accepted (they join the two chains), and no wrong one."""
    data = tmp_path / "walk"  # about two rounds of the room, so places are seen again after the gap
    generate(SynthConfig(scene_seed=7, frames=30, fps=1.0, speed=0.4, width=320, height=240, fx=262.5, fy=262.5), data)
    seq = open_sequence(data)
    real = run_mod.registered

    def failing(frames, pairs, i, j, context, *a, **kw):
        r, cached = real(frames, pairs, i, j, context, *a, **kw)
        if context == "odometry" and i < 16 and j > 10:  # every odometry pair and bridge from 10 to 16
            r.success, r.reason = False, "forced failure (test)"
        return r, cached

    monkeypatch.setattr(run_mod, "registered", failing)
    conf = sift_conf()
    # ICP on a 5 cm grid, not 3: this room's far walls give 11k points a frame on the 3 cm one and
    # ICP was half of the test's time. The back end sees the same (measured: keyframes 11-18
    # unregistered and 3.42 vs 3.47 cm ATE on both grids).
    conf.registration.icp_voxel = 0.05
    result = run(conf, seq, tmp_path / "r")
    assert result.summary.odometry_failed >= 4
    ok = correctness(result)
    decisions = result.decisions
    assert not [p for p, c in ok.items() if not c and decisions[p].accepted]
    across = [p for p, d in decisions.items() if d.accepted and p[0] <= 10 and p[1] >= 16]
    assert across and all(decisions[p].rule in (Rule.JOIN, Rule.LOOP_ROBUST, Rule.LOOP_CERTAIN) for p in across)
    # Both sides of the gap are in one registered chain. Frames in and next to it may stay
    # unregistered (measured: 8 of 30, frames 11-18): a keyframe with only weak edges is reported.
    registered = set(result.graph.frames)
    outside = set(range(11)) | set(range(16, len(seq)))
    assert {0, len(seq) - 1} <= registered and len(outside & registered) >= 20
    assert evaluate_result(result, groundtruth(seq)).ate.stats.rmse < 0.05


@SWEEP_WORKER
def test_a_keyframe_the_back_end_cuts_off_is_not_in_the_trajectory(sweep, sweep_run, tmp_path, monkeypatch):
    """Wiring of graph.consensus.after_backend: the back end's weights are replaced (a test double:
    on this clean sweep real GNC turns nothing down) so that every edge of the last keyframe is
    rejected; the keyframe must then be reported unregistered, not kept where it drifted."""
    from omslam.graph.posegraph import optimize

    seq = open_sequence(sweep)
    last = len(seq) - 1

    def rejecting(frames, edges, conf, initial=None):
        graph = optimize(frames, edges, conf, initial)
        graph.weights.update({(e.i, e.j): 0.0 for e in edges if last in (e.i, e.j)})
        return graph

    monkeypatch.setattr(run_mod, "optimize", rejecting)
    result = run(sift_conf(), seq, rerun_in_copy(sweep_run[1], tmp_path))
    assert last not in result.graph.frames and len(result.trajectory) == len(seq) - 1
    assert result.summary.unregistered == [seq.records[last].name]
    theirs = [d for (i, j), d in result.decisions.items() if last in (i, j)]
    assert any(d.rule is Rule.GNC for d in theirs) and not any(d.accepted for d in theirs)


def _two_rooms(root):
    """A capture paused in one synthetic room and resumed in another (its stamps 100 s later, its
    ground truth in that room's frame): keyframes 0-5 and 6-9 share nothing."""
    both = root / "two_rooms"
    (both / "rgb").mkdir(parents=True)
    (both / "depth").mkdir()
    lists: dict[str, list[str]] = {"rgb.txt": [], "depth.txt": [], "groundtruth.txt": []}
    for seed, frames, shift in ((2, 6, 0.0), (5, 4, 100.0)):
        room = root / f"room{seed}"
        generate(SynthConfig(scene_seed=seed, frames=frames, fps=3.0, width=320, height=240, fx=262.5, fy=262.5), room)
        shutil.copy(room / "intrinsics.txt", both)
        for name, lines in lists.items():
            for line in (room / name).read_text().splitlines():
                if line.startswith("#"):
                    continue
                stamp, *rest = line.split()
                stamp = f"{float(stamp) + shift:.6f}"
                if name != "groundtruth.txt":
                    rest = [f"{rest[0].split('/')[0]}/{stamp}.png"]
                    shutil.copy(room / line.split()[1], both / rest[0])
                lines.append(" ".join([stamp, *rest]))
    for name, lines in lists.items():
        (both / name).write_text("\n".join(lines) + "\n")
    return both


@pytest.mark.heavy
def test_a_chain_apart_from_the_trajectory_is_a_segment_of_its_own(tmp_path):
    """The second room's keyframes are registered to each other, not to the first room's: they
    are not in trajectory.txt (unregistered there, never guessed) but optimized on their own into
    segments/segment-1.txt, in their own frame, and evaluated on their own."""
    data = _two_rooms(tmp_path)
    seq = open_sequence(data)
    conf = sift_conf()
    result = run(conf, seq, tmp_path / "r")
    s = write_run_folder(result, tmp_path / "r")
    second = [r.name for r in seq.records[6:]]
    assert s.unregistered == second and s.registered == 6
    assert len(s.segments) == 1 and s.segments[0]["keyframes"] == second
    assert s.segments[0]["edges"] >= 3 and s.segments[0]["ate_rmse_m"] < 0.02 and s.ate_rmse_m < 0.02
    refinement = s.segments[0]["refinement"]  # refined as the trajectory is (graph.refine, the default)
    assert refinement["tracks"] > 50 and refinement["between"] >= 3 and not refinement["failed"], refinement
    across = [d for (i, j), d in result.decisions.items() if i < 6 <= j]
    assert across and not any(d.accepted or d.rule == Rule.SEGMENT for d in across)
    assert read_tum(tmp_path / "r" / "trajectory.txt").stamps.tolist() == seq.timestamps[:6].tolist()
    segment = read_tum(tmp_path / "r" / "segments" / "segment-1.txt")
    assert segment.stamps.tolist() == seq.timestamps[6:].tolist()
    assert np.allclose(segment.poses()[0], np.eye(4), atol=1e-6)  # its first keyframe's frame
    assert "segments apart | 1 in segments/, not linked" in (tmp_path / "r" / "report.md").read_text()
    assert "segments" in json.loads((tmp_path / "r" / "run.json").read_text())["outputs"]
    evaluation = evaluate_result(result, groundtruth(seq))  # the plot draws the segment beside the trajectory
    plot_ate(tmp_path / "t.svg", evaluation.ate, segments=evaluation.segments)
    assert len(evaluation.segments) == 1 and "segment 1 (aligned alone" in (tmp_path / "t.svg").read_text()
    # Off: the same decisions otherwise, the second room only unregistered; the earlier run's
    # segments/ goes with the rest of its outputs.
    conf.graph.segments = False
    first, result = result, run(conf, seq, tmp_path / "r")
    s = write_run_folder(result, tmp_path / "r")
    assert s.segments == [] and s.unregistered == second and not (tmp_path / "r" / "segments").exists()
    assert not any(d.rule == Rule.SEGMENT for d in result.decisions.values())
    write_results(first, tmp_path / "r")  # results written again into one folder: no stale segment
    write_results(dataclasses.replace(first, segments=[]), tmp_path / "r")
    assert not (tmp_path / "r" / "segments").exists()
