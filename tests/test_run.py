import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import FR1
from typer.testing import CliRunner

from omslam.cli import app
from omslam.config import GraphConfig, preset
from omslam.data import open_sequence
from omslam.errors import CacheWarning
from omslam.geometry import make_pose
from omslam.graph.posegraph import Edge, optimize
from omslam.io import LOCK_FILE
from omslam.pipeline import run as run_mod
from omslam.pipeline.folder import RUN_OUTPUTS
from omslam.pipeline.outputs import write_run_folder
from omslam.pipeline.run import run
from omslam.trajectory import format_tum, read_tum

runner = CliRunner()


def run_folder(conf, seq, out):
    """What omslam run does: the stages, then the run folder."""
    return write_run_folder(run(conf, seq, out), out)


def reverse_images(folder):
    """fr1_desk9's colour images written back in reverse order: the same frame names, other images."""
    images = sorted((folder / "rgb").glob("*.png"))
    for path, content in zip(images, [p.read_bytes() for p in images][::-1]):
        path.write_bytes(content)


def assert_starts_afresh(conf, seq, out, elsewhere, warning):
    """A run of ``seq`` into ``out`` warns, takes nothing from the folder's cache and gives the
    trajectory of a run into an empty folder: the same trajectory file. (Not the same floats: with
    two threads, as under ``pytest -n 0``, threaded sums differ from run to run in the last bits;
    7e-16 measured.)"""
    with pytest.warns(CacheWarning, match=warning):
        again = run(conf, seq, out)
    assert again.summary.pairs_cached == 0
    assert format_tum(again.trajectory) == format_tum(run(conf, seq, elsewhere).trajectory)


# A run of two keyframes (one pair), for the tests of what the command does with its folder and
# its text rather than of what it computes.
SMALL_RUN = ["--stride", "4", "--max-frames", "2", "--matcher", "sift", "--no-mesh"]


def sift_conf(stride=2, refine=True):
    conf = preset("tum")
    conf.stride = stride
    conf.features.extractor = "sift"
    conf.mesh = False  # these tests read trajectories and caches (the mesh: test_end_to_end_fr1_desk9_aliked)
    conf.graph.refine = refine
    return conf


def test_end_to_end_fr1_desk9_aliked(demo_run):
    """Every output of the run folder, and an ATE well under the off-the-shelf baselines' scale.

    Bound: on these 9 frames Open3D odometry, a SIFT chain and Open3D multiway reach 0.23-0.30 cm
    (peers.md) and a motionless camera 3.6 cm; 1 cm separates working from broken with margin.
    """
    out, output = demo_run
    listed = [name for name in RUN_OUTPUTS if name != "segments"]  # every keyframe registered: none
    for name in ("config.yaml", "run.json", *listed):  # every output a complete run lists
        assert (out / name).is_file(), name
    assert json.loads((out / "run.json").read_text())["outputs"] == listed and not (out / "segments").exists()
    traj = read_tum(out / "trajectory.txt")
    assert len(traj) == 5
    seq = open_sequence(FR1)
    np.testing.assert_allclose(traj.stamps, seq.timestamps[::2], atol=1e-6)
    report = json.loads((out / "report.json").read_text())
    ate = report["evaluation"]["ate_m"]["rmse"]
    assert ate < 0.01, ate
    assert report["summary"]["pairs_tried"] == 10  # all pairs of 5 frames
    rows = list(csv.DictReader((out / "edges.csv").open()))
    assert len(rows) == 10 and all(r["decided_by"] for r in rows)
    # The README's first command prints the ATE it measured.
    assert f"{ate * 100:.2f} cm over 5 poses" in output
    import gtsam

    graph, values = gtsam.readG2o(str(out / "pose_graph.g2o"), True)
    assert values.size() == 5 and graph.size() >= 4


@pytest.mark.heavy
def test_rerun_resumes_and_is_deterministic(tmp_path, monkeypatch):
    conf = sift_conf(stride=4)  # 3 keyframes: 2 odometry pairs and a loop closure (4 runs of them)
    full = open_sequence(FR1)
    calls = {"n": 0}
    real = run_mod.registered

    def dying(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # the run is killed while registering pairs
        return real(*a, **kw)

    monkeypatch.setattr(run_mod, "registered", dying)
    with pytest.raises(KeyboardInterrupt):
        run_folder(conf, full, tmp_path / "r")
    assert not (tmp_path / "r" / "trajectory.txt").exists()
    monkeypatch.setattr(run_mod, "registered", real)
    s = run_folder(conf, full, tmp_path / "r")
    assert s.pairs_cached == 1 and s.pairs_tried == 3
    first = (tmp_path / "r" / "trajectory.txt").read_text()
    s2 = run_folder(conf, full, tmp_path / "r")
    assert s2.pairs_cached == s2.pairs_tried
    assert (tmp_path / "r" / "trajectory.txt").read_text() == first
    fresh = run_folder(conf, full, tmp_path / "fresh")
    assert (tmp_path / "fresh" / "trajectory.txt").read_text() == first
    assert fresh.pairs_cached == 0


@pytest.mark.heavy
def test_unregistrable_frame_is_reported_not_guessed(tmp_path):
    import cv2

    d = tmp_path / "fr1_broken"
    shutil.copytree(FR1, d)
    rgb = sorted((d / "rgb").glob("*.png"))
    cv2.imwrite(str(rgb[4]), np.full((480, 640, 3), 90, np.uint8))  # keyframe 2: no texture at all
    s = run_folder(sift_conf(), open_sequence(d), tmp_path / "r")
    traj = read_tum(tmp_path / "r" / "trajectory.txt")
    seq = open_sequence(d).subsample(2)
    assert len(traj) == 4 and np.all(np.isfinite(traj.positions))
    assert seq.timestamps[2] not in traj.stamps  # the frame nothing registers to has no pose at all
    assert s.odometry_failed == 2 and s.registered == 4 and s.unregistered == [seq.records[2].name]
    assert s.relocalization_pairs == 0  # every pair with it was already tried (all pairs of 5 frames)
    rows = {(r["i"], r["j"]): r for r in csv.DictReader((tmp_path / "r" / "edges.csv").open())}
    assert rows[("1", "2")]["success"] == "0" and "keypoint" in rows[("1", "2")]["reason"]
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["summary"]["unregistered"] == [seq.records[2].name]
    assert "the 4 registered of 5 keyframes" in (tmp_path / "r" / "report.md").read_text()
    assert s.ate_rmse_m is not None and s.ate_rmse_m < 0.02 and s.ate_count == 4


def test_gnc_rejects_an_injected_false_loop_closure():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    n = 12
    step = make_pose(Rotation.from_rotvec([0, 0.15, 0]).as_matrix(), [0.1, 0, 0.02])
    gt = [np.eye(4)]
    for _ in range(n - 1):
        gt.append(gt[-1] @ step)
    gt = np.stack(gt)
    info = np.diag([1 / 0.005**2] * 3 + [1 / 0.01**2] * 3)

    def noisy(T):
        return T @ make_pose(
            Rotation.from_rotvec(rng.normal(scale=0.003, size=3)).as_matrix(), rng.normal(scale=0.005, size=3)
        )

    edges = [Edge(k, k + 1, noisy(np.linalg.inv(gt[k]) @ gt[k + 1]), info, True, "odometry") for k in range(n - 1)]
    edges += [
        Edge(0, 11, np.linalg.inv(gt[0]) @ gt[11], info, False, "loop"),
        Edge(2, 9, np.linalg.inv(gt[2]) @ gt[9], info, False, "loop"),
    ]
    false = make_pose(Rotation.from_rotvec([0.4, 0, 0]).as_matrix(), [0.8, -0.5, 0.3])
    edges.append(Edge(3, 8, false, info, False, "loop"))
    g = optimize(list(range(n)), edges, GraphConfig(robust="gnc"))
    assert g.weights[(3, 8)] < 0.5
    assert g.weights[(0, 11)] > 0.5 and g.weights[(2, 9)] > 0.5
    err = np.linalg.norm(g.poses[:, :3, 3] - gt[:, :3, 3], axis=1).max()
    plain = optimize(list(range(n)), edges, GraphConfig(robust="none"))
    err_plain = np.linalg.norm(plain.poses[:, :3, 3] - gt[:, :3, 3], axis=1).max()
    assert err < 0.05 < err_plain
    # The paper's back end on the same edges: its line process prunes the false one, keeps the others.
    o3d = optimize(list(range(n)), edges, GraphConfig(backend="open3d"))
    assert o3d.weights == {(0, 11): 1.0, (2, 9): 1.0, (3, 8): 0.0}
    np.testing.assert_allclose(o3d.poses[0], np.eye(4), atol=1e-9)
    assert np.linalg.norm(o3d.poses[:, :3, 3] - gt[:, :3, 3], axis=1).max() < 0.05


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--stride", "20"], "leaves 1 of 9 frames"),
        (["--stride", "0"], "--stride: must be at least 1"),
        (["--matcher", "orb"], "--matcher: expected one of aliked, disk, sift, got 'orb'"),
        (["--objects", "magic"], "--objects: expected one of none, gt, network"),
        (["--objects", "network", "--stride", "2"], "needs both networks"),
        (["--objects", "gt", "--stride", "2"], "no object ground truth"),
    ],
)
def test_run_bad_options(tmp_path, args, msg):
    res = runner.invoke(app, ["run", str(FR1), "--out", str(tmp_path / "r"), *args])
    assert res.exit_code == 2, res.output
    assert msg in res.output and "Traceback" not in res.output


def test_run_bad_inputs(tmp_path):
    empty = tmp_path / "fr1_empty"
    empty.mkdir()
    (empty / "rgb.txt").write_text("# nothing\n")
    (empty / "depth.txt").write_text("# nothing\n")
    res = runner.invoke(app, ["run", str(empty)])
    assert res.exit_code == 2 and "lists no images" in res.output
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = runner.invoke(app, ["run", str(FR1), "--stride", "2", "--matcher", "sift", "--out", str(blocker / "r")])
    assert res.exit_code == 2 and "not writable" in res.output
    res = runner.invoke(app, ["run", str(FR1), "--stride", "2", "--matcher", "sift", "--out", str(blocker)])
    assert res.exit_code == 2 and "is a file, not a folder" in res.output and blocker.read_text() == "x"
    res = runner.invoke(app, ["run", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "does not exist" in res.output


@pytest.mark.heavy
def test_pairs_command(tmp_path):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("# i j overlap\n0 2 0.9\n0 8 0.6\n3 7\n")
    cache = ["--cache", str(tmp_path / "cache")]
    res = runner.invoke(
        app, ["pairs", str(FR1), "--pairs", str(pairs), "--matcher", "sift", "--json", str(tmp_path / "p.json"), *cache]
    )
    assert res.exit_code == 0, res.output
    d = json.loads((tmp_path / "p.json").read_text())
    assert len(d["pairs"]) == 3
    assert all(p["success"] and p["trans_err_cm"] < 3 and p["rot_err_deg"] < 2 for p in d["pairs"])
    assert d["recall"]["all"]["15deg_30cm"] == 1.0
    assert d["recall"][">=30%"]["pairs"] == 2
    # Other data with the same frame names (fr1_desk9's images in reverse order) through the same
    # cache: registered, not read back as fr1_desk9's pairs (as it was).
    other = tmp_path / "fr1_other"
    shutil.copytree(FR1, other)
    reverse_images(other)
    for name, extra in (("shared.json", cache), ("own.json", [])):
        args = ["pairs", str(other), "--pairs", str(pairs), "--matcher", "sift", "--json", str(tmp_path / name)]
        assert runner.invoke(app, [*args, *extra]).exit_code == 0
    shared, own = (json.loads((tmp_path / n).read_text())["pairs"] for n in ("shared.json", "own.json"))
    assert [{**p, "timings": None} for p in shared] == [{**p, "timings": None} for p in own]
    assert [p["trans_err_cm"] for p in shared] != [p["trans_err_cm"] for p in d["pairs"]]
    bad = tmp_path / "bad.txt"
    bad.write_text("0 99\n")
    res = runner.invoke(app, ["pairs", str(FR1), "--pairs", str(bad), "--matcher", "sift"])
    assert res.exit_code == 2 and "outside 0..8" in res.output
    bad.write_text("0 2\n3 3\n")  # counted as a correct registration, it raised the recall
    res = runner.invoke(app, ["pairs", str(FR1), "--pairs", str(bad), "--matcher", "sift"])
    assert res.exit_code == 2 and "bad.txt: line 2: frame 3 is paired with itself" in res.output, res.output


def test_loop_closure_must_agree_with_the_chain():
    from omslam.config import GraphConfig
    from omslam.graph.consensus import build_chains
    from omslam.graph.filters import Rule, check_chain, gate
    from omslam.registration.pairwise import PairResult

    step = make_pose(np.eye(3), [0.1, 0, 0])
    chains = build_chains(6, {(k, k + 1): step for k in range(5)})
    travel = chains.travel()
    np.testing.assert_allclose(travel.between(1, 5), [0.4, 0.0], atol=1e-12)
    conf = GraphConfig(min_fitness_ratio=0)
    expected = np.linalg.inv(chains.poses[1]) @ chains.poses[5]
    strong = {"keypoints": 100}
    agree = PairResult(1, 5, expected @ make_pose(np.eye(3), [0.05, 0, 0]), True, inliers=strong)
    far = PairResult(1, 5, make_pose(np.eye(3), [-0.6, 0.3, 0]), True, inliers=strong)
    path, turn = travel.between(1, 5)
    assert check_chain(gate(1, 5, agree, conf), agree, expected, path, turn, conf).accepted
    d = check_chain(gate(1, 5, far, conf), far, expected, path, turn, conf)
    assert not d.accepted and d.rule is Rule.CHAIN_CONSISTENCY and d.message.startswith("chain consistency")
    # 25 cm off, 21 cm allowed over this travel: refused when strong, accepted when carried by 5
    # inliers (their own error is that large: the base grows by sqrt(16 / 5)), unless that is off
    off = expected @ make_pose(np.eye(3), [0.25, 0, 0])
    strong_off = PairResult(1, 5, off, True, inliers=strong)
    weak_off = PairResult(1, 5, off, True, inliers={"keypoints": 5})
    assert not check_chain(gate(1, 5, strong_off, conf), strong_off, expected, path, turn, conf).accepted
    assert check_chain(gate(1, 5, weak_off, conf), weak_off, expected, path, turn, conf).accepted
    narrow = GraphConfig(min_fitness_ratio=0, agreement_inliers_ref=0)
    assert not check_chain(gate(1, 5, weak_off, narrow), weak_off, expected, path, turn, narrow).accepted


def test_a_failing_mesh_step_warns_and_the_run_completes(tmp_path):
    """All-zero depth: nothing can be fused (nor registered). The optional mesh is a warning; the
    run still writes its report instead of failing after its trajectory."""
    import cv2

    d = tmp_path / "fr1_nodepth"
    shutil.copytree(FR1, d)
    for f in (d / "depth").glob("*.png"):
        cv2.imwrite(str(f), np.zeros((480, 640), np.uint16))
    res = runner.invoke(app, ["run", str(d), "--stride", "2", "--matcher", "sift", "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    assert "warning: no mesh" in res.output and "Traceback" not in res.output
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["summary"]["registered"] == 1 and len(report["summary"]["unregistered"]) == 4
    assert not (tmp_path / "r" / "mesh.ply").exists()


def test_a_folder_omslam_did_not_make_is_refused(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "trajectory.txt").write_text("my own trajectory\n")
    args = ["run", str(FR1), *SMALL_RUN, "--out", str(mine)]
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "not an omslam run folder" in res.output and "--force" in res.output
    assert (mine / "trajectory.txt").read_text() == "my own trajectory\n" and sorted(os.listdir(mine)) == [
        "trajectory.txt"
    ]
    assert runner.invoke(app, [*args, "--force"]).exit_code == 0
    assert json.loads((mine / "run.json").read_text())["status"] == "complete"


def test_a_failed_rerun_leaves_no_stale_results(tmp_path):
    out = tmp_path / "r"
    args = ["run", str(FR1), "--stride", "4", "--matcher", "sift", "--no-mesh", "--out", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "complete" and "report.json" in record["outputs"] and record["keyframes"] == 3
    res = runner.invoke(app, [*args, "--objects", "gt"])  # fails after the run started: no object truth here
    assert res.exit_code == 2
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "failed" and "object ground truth" in record["error"] and record["outputs"] == []
    for name in ("trajectory.txt", "report.json", "report.md", "edges.csv", "pose_graph.g2o"):
        assert not (out / name).exists(), name  # the old results are not left to be taken for this run's


def test_user_text_is_printed_literally(tmp_path):
    """Brackets in a path are not terminal markup: they are printed, not swallowed or parsed."""
    out = tmp_path / "[bold]run[/]"
    res = runner.invoke(app, ["run", str(FR1), *SMALL_RUN, "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "[bold]run[/]" in "".join(res.output.split())  # the table title wraps the long path
    res = runner.invoke(app, ["run", str(tmp_path / "missing[/]x"), "--out", str(out)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "missing[/]x:doesnotexist" in "".join(res.output.split())


@pytest.mark.heavy
def test_a_broken_cache_entry_is_recomputed_with_a_warning(tmp_path, monkeypatch):
    import omslam.io

    full = open_sequence(FR1)
    flushed = []
    real_fsync = omslam.io._fsync
    monkeypatch.setattr(
        omslam.io, "_fsync", lambda path, *a, **kw: flushed.append(Path(path)) or real_fsync(path, *a, **kw)
    )
    conf = sift_conf(stride=4)  # 3 keyframes: 3 feature and 3 pair entries, 2 of each broken below
    first = run_folder(conf, full, tmp_path / "r")
    # Cache entries are not flushed to disk (their readers check them), the run's outputs are
    # (each file as its temporary name, before the rename).
    cache = tmp_path / "r" / "cache"
    assert any(p.parent == tmp_path / "r" and p.name.startswith(".trajectory.txt.") for p in flushed)
    assert not [p for p in flushed for store in ("features", "pairs", "refined") if cache / store in p.parents]
    trajectory = (tmp_path / "r" / "trajectory.txt").read_text()
    features = sorted((cache / "features").rglob("*.npz"))
    pairs = sorted((cache / "pairs").rglob("*.json"))
    feature, pair = features[0], pairs[0]
    feature.write_bytes(feature.read_bytes()[:100])  # a kill in the middle of someone else's copy
    pair.write_text(pair.read_text()[:50])
    # what a machine's crash can leave of an entry that was not flushed: nothing, or zeros
    features[1].write_bytes(b"")
    pairs[1].write_bytes(bytes(len(pairs[1].read_bytes())))
    with pytest.warns(CacheWarning) as caught:
        again = run_folder(conf, full, tmp_path / "r")
    named = " ".join(str(w.message) for w in caught)
    assert all(str(p) in named for p in (feature, pair, features[1], pairs[1]))
    assert again.pairs_cached == first.pairs_tried - 2
    assert (tmp_path / "r" / "trajectory.txt").read_text() == trajectory
    assert run_folder(conf, full, tmp_path / "r").pairs_cached == first.pairs_tried  # healed


@pytest.mark.heavy
def test_a_run_of_other_data_in_the_same_folder_does_not_use_its_cache(tmp_path):
    """Frames of other data can have the same names (here: fr1_desk9's colour images in another
    order); a run of them into the folder of an earlier run must not be given the earlier
    features and pairs by name (it was: every pair from the cache, the earlier data's poses)."""

    other = tmp_path / "fr1_other"  # a freiburg1 camera, by its name
    shutil.copytree(FR1, other)
    reverse_images(other)
    conf = sift_conf(stride=4, refine=False)  # the features' and pairs' caches are the subject
    run(conf, open_sequence(FR1), tmp_path / "r")
    warning = "its cache was made from data .*fr1_desk9; this run starts without it"
    assert_starts_afresh(conf, open_sequence(other), tmp_path / "r", tmp_path / "fresh", warning)


@pytest.mark.heavy
def test_open3d_backend_from_the_command_line(tmp_path):
    # Without the refinement, which would start from the back end's poses and hide how good they were.
    args = ["run", str(FR1), "--stride", "2", "--matcher", "sift", "--no-mesh", "--no-refine"]
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "o3d"), "--backend", "open3d"])
    assert res.exit_code == 0, res.output
    assert "backend: open3d" in (tmp_path / "o3d" / "config.yaml").read_text()
    report = json.loads((tmp_path / "o3d" / "report.json").read_text())
    assert report["evaluation"]["ate_m"]["rmse"] < 0.01 and report["summary"]["registered"] == 5
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "x"), "--backend", "ceres"])
    assert res.exit_code == 2 and "--backend: expected one of gtsam, open3d, got 'ceres'" in res.output


def test_the_joins_free_space_check_reads_the_keyframes_depth():
    """pipeline.run.free_space_check on fr1_desk9's real depth: the ground-truth pose between two
    keyframes puts almost nothing in empty space; the same pair turned 180 degrees about the
    vertical, with the other frame 1.5 m in front, puts most of what overlaps there."""
    from scipy.spatial.transform import Rotation

    from omslam.geometry import relative
    from omslam.pipeline.cache import FeatureStore, FrameProvider
    from omslam.pipeline.run import PairRegistrar, free_space_check

    conf = preset("tum")
    conf.features.extractor = "sift"  # the check reads depth alone; the frames' preparation extracts features too
    seq = open_sequence(FR1)
    frames = FrameProvider(seq, FeatureStore(None, conf.features), conf.registration)
    check = free_space_check(PairRegistrar(frames, None, conf.features, conf.registration))
    a, b = seq.records[0].pose, seq.records[4].pose
    right = check(0, 4, relative(a, b))
    assert right.overlap > 0.5 and right.violating < 0.05
    turned = make_pose(Rotation.from_euler("y", 180, degrees=True).as_matrix(), [0.0, 0.0, 1.5])
    wrong = check(0, 4, turned)
    assert wrong.violating > 0.3, wrong


def test_a_run_too_short_for_an_ate_says_why_not_that_there_is_no_ground_truth(tmp_path):
    out = tmp_path / "r"
    args = ["run", str(FR1), *SMALL_RUN, "--out", str(out)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "report.json").read_text())["summary"]
    assert summary["ate_rmse_m"] is None and summary["registered"] == 2
    why = "only 2 poses match ground truth within 0.02 s (offset 0.0 s); at least 3 are needed"
    assert summary["ate_missing"] == why and f"| ATE rmse | n/a ({why}) |" in (out / "report.md").read_text()


def test_a_rerun_that_cannot_start_leaves_the_earlier_run_as_it_was(tmp_path):
    """A rerun refused before it began (a stride that leaves one frame) marked the earlier complete
    run failed with no outputs, its results still there; a run into a folder another process is
    writing into mixed the two runs' results under one record."""
    out = tmp_path / "r"
    args = ["run", str(FR1), "--matcher", "sift", "--no-mesh", "--out", str(out)]
    assert runner.invoke(app, [*args, "--stride", "4"]).exit_code == 0
    before = {name: (out / name).read_bytes() for name in ("run.json", "trajectory.txt", "report.json")}
    res = runner.invoke(app, [*args, "--stride", "100"])
    assert res.exit_code == 2 and "leaves 1 of 9 frames" in res.output, res.output
    # fr1_desk9's frames are TUM's, 30 Hz apart (0.032 s here): the hint gives the stride for 1 Hz
    assert "0.032 s apart: stride 31 keeps one every 0.992 s" in " ".join(res.output.split()), res.output
    assert {name: (out / name).read_bytes() for name in before} == before
    holder = subprocess.Popen(  # another process writing into the folder: it holds the lock
        [sys.executable, "-c", HOLD_LOCK, str(out / LOCK_FILE)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        res = runner.invoke(app, [*args, "--stride", "2"])
        assert res.exit_code == 2 and "another omslam process is writing into this folder" in res.output, res.output
        assert {name: (out / name).read_bytes() for name in before} == before
    finally:
        holder.kill()
        holder.wait()
    assert runner.invoke(app, [*args, "--stride", "4", "--max-frames", "2"]).exit_code == 0  # the lock went with it
    assert json.loads((out / "run.json").read_text())["keyframes"] == 2


HOLD_LOCK = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
print("locked", flush=True)
time.sleep(60)
"""


@pytest.mark.heavy
def test_data_rewritten_in_place_is_not_read_from_the_cache(tmp_path):
    """A capture exported again into its folder keeps its frame names: a rerun into the same run
    folder took the earlier images' features and pairs from the cache (every pair cached, the old
    poses). A rerun with other frames of unchanged data keeps the cache."""

    data = tmp_path / "fr1_desk9"
    shutil.copytree(FR1, data)
    # Without the refinement, a third of the test's time: the features' and pairs' caches are the
    # subject (the refinement's cache: test_refine.py).
    conf = sift_conf(stride=4, refine=False)
    run(conf, open_sequence(data), tmp_path / "r")
    again = run(sift_conf(stride=2, refine=False), open_sequence(data), tmp_path / "r")  # other keyframes, same files
    assert again.summary.pairs_cached > 0
    reverse_images(data)
    warning = "changed on disk since it was cached; emptied"
    assert_starts_afresh(conf, open_sequence(data), tmp_path / "r", tmp_path / "fresh", warning)


def test_pairs_cache_of_data_rewritten_in_place_is_emptied(tmp_path):
    data = tmp_path / "fr1_desk9"
    shutil.copytree(FR1, data)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("0 2\n3 7\n")
    args = ["pairs", str(data), "--pairs", str(pairs), "--matcher", "sift", "--cache", str(tmp_path / "cache")]
    assert runner.invoke(app, [*args, "--json", str(tmp_path / "a.json")]).exit_code == 0
    reverse_images(data)
    with pytest.warns(CacheWarning, match="changed on disk since it was cached; emptied"):
        res = runner.invoke(app, [*args, "--json", str(tmp_path / "b.json")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        app, ["pairs", str(data), "--pairs", str(pairs), "--matcher", "sift", "--json", str(tmp_path / "c.json")]
    )
    rewritten, fresh = (json.loads((tmp_path / n).read_text())["pairs"] for n in ("b.json", "c.json"))
    assert [{**p, "timings": None} for p in rewritten] == [{**p, "timings": None} for p in fresh]
