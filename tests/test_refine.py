"""The global refinement (graph.refine): keypoint tracks and the sparse problem over poses and
landmarks, on exact synthetic observations where the truth is known."""

import dataclasses
import functools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from omslam.config import GraphConfig
from omslam.geometry import make_pose
from omslam.graph.posegraph import GraphResult
from omslam.graph.refine import build_tracks, refine

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])


def test_tracks_join_matches_across_edges_and_refuse_a_second_keypoint_of_one_frame():
    matches = {
        (0, 1): np.array([[0, 10], [1, 11]]),
        (1, 2): np.array([[10, 20], [11, 21]]),
        (0, 2): np.array([[0, 20], [1, 20]]),  # (1, 20): keypoint 20 of frame 2 is already keypoint 0's
    }
    tracks = build_tracks(matches)
    assert sorted(tracks.members) == [[(0, 0), (1, 10), (2, 20)], [(0, 1), (1, 11), (2, 21)]]
    assert tracks.refused == 1


def _scene(rng, n_frames=5, n_points=400):
    """Camera-to-world poses along a short arc, all looking at one cloud of points 1.5-3 m away,
    and each point's pixel and depth in every frame."""
    poses = [
        make_pose(Rotation.from_euler("y", 6 * k, degrees=True).as_matrix(), [0.15 * k, 0.02 * k, 0.0])
        for k in range(n_frames)
    ]
    world = np.column_stack(
        [rng.uniform(-1, 1.6, n_points), rng.uniform(-0.8, 0.8, n_points), rng.uniform(1.5, 3, n_points)]
    )
    pixels, depths = {}, {}
    for k, P in enumerate(poses):
        cam = (world - P[:3, 3]) @ P[:3, :3]
        uv = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
        pixels[k], depths[k] = uv, cam[:, 2].copy()
    return np.stack(poses), pixels, depths


def _chain_matches(n, points=400):
    return {(i, i + 1): np.column_stack([np.arange(points), np.arange(points)]) for i in range(n - 1)}


def _perturbed(truth, rng):
    """The pose graph's answer: every pose but the first off by a few centimetres and a degree."""
    perturbed = truth.copy()
    for k in range(1, len(truth)):
        perturbed[k] = (
            make_pose(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), rng.normal(0, 0.03, 3)) @ truth[k]
        )
    return perturbed


def _error_cm(poses, truth):
    return float(np.abs(poses[:, :3, 3] - truth[:, :3, 3]).max() * 100)


def test_refinement_pulls_perturbed_poses_back_to_the_truth(rng):
    truth, pixels, depths = _scene(rng)
    n = len(truth)
    matches = _chain_matches(n)
    perturbed = _perturbed(truth, rng)
    graph = GraphResult(perturbed, list(range(n)))
    out, stats = refine(graph, build_tracks(matches), pixels, depths, K, [], set(), GraphConfig())
    assert _error_cm(perturbed, truth) > 3
    assert _error_cm(out.poses, truth) < 0.05, _error_cm(out.poses, truth)
    assert out.frames == graph.frames
    assert stats.tracks == 400 and stats.observations == 400 * n and not stats.failed


def test_a_wrong_match_does_not_bend_the_poses(rng):
    """Observations are robust: 20 matches the pairwise step kept but that are 30 cm off move the
    refined poses by less than 0.01 mm once the Tukey round has run; the first (Huber) round alone
    still leans on them."""
    truth, pixels, depths = _scene(rng)
    n = len(truth)
    matches = _chain_matches(n)
    pixels[2] = pixels[2].copy()
    pixels[2][rng.choice(400, 20, replace=False)] += 80  # 80 px, about 30 cm away
    graph = GraphResult(truth.copy(), list(range(n)))
    robust, stats = refine(graph, build_tracks(matches), pixels, depths, K, [], set(), GraphConfig())
    assert _error_cm(robust.poses, truth) < 1e-3, _error_cm(robust.poses, truth)
    huber_only = dataclasses.replace(GraphConfig(), refine_noise_rounds=0)
    leaning, _ = refine(graph, build_tracks(matches), pixels, depths, K, [], set(), huber_only)
    assert _error_cm(leaning.poses, truth) > 0.02, _error_cm(leaning.poses, truth)


def test_a_keyframe_few_observations_hold_keeps_its_pose_graph_edges(rng):
    """Keyframe 4 shares only 5 tracks, all wrong: its observations are left out and its pose-graph
    edge stays a between factor, so its pose is held (and right); with nothing holding it at all,
    it stays where the pose graph put it."""
    from omslam.geometry import relative
    from omslam.graph.posegraph import Edge

    truth, pixels, depths = _scene(rng)
    n = len(truth)
    matches = _chain_matches(n)
    matches[(3, 4)] = matches[(3, 4)][:5]
    pixels[4] = pixels[4].copy()
    pixels[4][:5] += [30, -20]  # and they are wrong (about 10 cm off): evidence too thin to weigh
    graph = GraphResult(truth.copy(), list(range(n)))
    edge = Edge(3, 4, relative(truth[3], truth[4]), np.eye(6) * 1e4, True, "odometry")
    held, stats = refine(graph, build_tracks(matches), pixels, depths, K, [edge], {(3, 4)}, GraphConfig())
    assert stats.between == 1 and not stats.failed
    assert _error_cm(held.poses, truth) < 0.1
    depths[4] = np.where(np.arange(400) < 5, 0.0, depths[4])  # now nothing at all holds frame 4
    kept, stats = refine(graph, build_tracks(matches), pixels, depths, K, [], set(), GraphConfig())
    assert not stats.failed and np.allclose(kept.poses[4], graph.poses[4])  # left where the pose graph put it


def test_the_accepted_edges_pull_as_much_as_their_weight_says(rng):
    """refine_edge_weight: every keypoint of frame 4 is 3 px off (a bias its tracks cannot see),
    the edges carry the true relative poses. Without the edges' factors the refinement follows the
    keypoints; the larger the weight, the nearer frame 4 stays to the truth (wiring: these edges'
    information, 1e6, is set so that the weight shows; a real edge's is 400-2000 times its
    weight); an edge GNC weighed out is not kept."""
    from omslam.geometry import relative
    from omslam.graph.posegraph import Edge

    truth, pixels, depths = _scene(rng)
    n = len(truth)
    matches = _chain_matches(n)
    pixels = {k: uv + rng.normal(0, 0.5, uv.shape) for k, uv in pixels.items()}  # a detector's noise
    pixels[4] = pixels[4] + [3.0, 0.0]
    edges = [Edge(i, i + 1, relative(truth[i], truth[i + 1]), np.eye(6) * 1e6, False, "odometry") for i in range(n - 1)]
    graph = GraphResult(truth.copy(), list(range(n)))
    errors = []
    for weight in (0.0, 10.0, 1000.0):
        fixed = GraphConfig(refine_edge_weight=weight, refine_weight_rounds=0)  # the weight as set
        out, stats = refine(graph, build_tracks(matches), pixels, depths, K, edges, set(matches), fixed)
        assert stats.between == (n - 1 if weight else 0) and not stats.failed
        errors.append(_error_cm(out.poses, truth))
    # measured: 0.79, 0.58, 0.02 cm
    assert errors[0] > 0.5 and errors[0] > errors[1] + 0.1 and errors[1] > 10 * errors[2], errors
    weighed_out = GraphResult(truth.copy(), list(range(n)), weights={(3, 4): 0.0})
    _, stats = refine(weighed_out, build_tracks(matches), pixels, depths, K, edges, set(matches), GraphConfig())
    assert stats.between == n - 2


def test_the_kept_edges_weight_follows_how_well_they_fit_the_solution(rng):
    """refine_weight_rounds: edges with the true relative poses beside keypoints with 1 px of noise
    get a weight far above the starting 30, and the poses come nearer the truth; edges 2 cm and
    0.6 degrees off beside keypoints with 0.5 px get a smaller one, and the poses follow the
    keypoints."""
    from omslam.geometry import relative
    from omslam.graph.posegraph import Edge

    truth, pixels, depths = _scene(rng)
    n = len(truth)
    matches = _chain_matches(n)
    graph = GraphResult(truth.copy(), list(range(n)))

    def solved(edges, noise):  # (error, weight, solves) with the weight fixed, then estimated; one noise
        noisy = {k: uv + rng.normal(0, noise, uv.shape) for k, uv in pixels.items()}
        out = []
        for rounds in (0, 4):
            conf = GraphConfig(refine_weight_rounds=rounds)
            solves: list[int] = []
            tracks, count = build_tracks(matches), functools.partial(solves.append, 1)
            poses, stats = refine(graph, tracks, noisy, depths, K, edges, set(matches), conf, count)
            out.append((_error_cm(poses.poses, truth), stats.edge_weight, len(solves)))
            # Huber, a Huber solve for each weight the estimate moved to, one Tukey solve and one more
            # where the Tukey solution shows another weight: never past the progress bar's total
            weight_solves = len(solves) - 1 - conf.refine_noise_rounds
            assert (weight_solves == 0) if rounds == 0 else (1 <= weight_solves <= rounds + 1), (len(solves), stats)
        return out

    exact = [Edge(i, i + 1, relative(truth[i], truth[i + 1]), np.eye(6) * 1e3, False, "odometry") for i in range(n - 1)]
    # measured: 0.20 cm at weight 30, 0.06 cm at the cap (3000), reached in 2 of the 4 weight rounds:
    # the rounds stop there (4 solves), not solve again at the same weight (6)
    (fixed, w0, _), (estimated, w, solves) = solved(exact, 1.0)
    assert w0 == 30 and w == 3000 and estimated < fixed / 2, (fixed, estimated, w)
    assert solves < 1 + 4 + 1, solves
    off = []
    for e in exact:
        wrong = make_pose(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), rng.normal(0, 0.02, 3))
        off.append(Edge(e.i, e.j, wrong @ e.T_ij, np.eye(6) * 1e4, False, "odometry"))
    # measured: 0.57 cm at weight 30, 0.14 cm at weight 1
    (fixed, _, _), (estimated, w, _) = solved(off, 0.5)
    assert w < 5 and estimated < fixed / 2, (fixed, estimated, w)


def test_the_demo_is_refined_and_no_refine_reruns_it_from_its_cache(demo_run, tmp_path):
    """The refinement is on by default: the demo run reports its tracks and the matches behind
    each pose. ``omslam run --no-refine`` on a copy of the folder: every pair comes from the cache,
    there is no refinement, and the trajectory is another (so the default's stage ran), both
    right."""
    import json
    import shutil

    from conftest import FR1
    from typer.testing import CliRunner

    from omslam.cli import app
    from omslam.data import open_sequence
    from omslam.data.frame import groundtruth
    from omslam.evaluation.pipeline import evaluate
    from omslam.trajectory import read_tum

    src, output = demo_run
    assert "global refinement" in output
    refined = json.loads((src / "report.json").read_text())["summary"]
    assert refined["refinement"]["tracks"] > 100 and not refined["refinement"]["failed"], refined["refinement"]
    assert refined["refinement"]["between"] > 0 and "refine" in refined["timings"]
    weight = refined["refinement"]["edge_weight"]  # estimated, not the starting 30 (measured: 224)
    assert weight > 35 and f"(weight {weight:.0f})" in (src / "report.md").read_text()
    dense = refined["refinement"]["dense_pairs"]  # the dense term, on by default
    assert dense > 1000 and f"{dense} dense point pairs" in (src / "report.md").read_text()
    assert "refine: true" in (src / "config.yaml").read_text()
    out = tmp_path / "graph-only"
    shutil.copytree(src, out)
    res = CliRunner().invoke(app, ["run", str(FR1), "--stride", "2", "--no-mesh", "--no-refine", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "global refinement" not in res.output
    summary = json.loads((out / "report.json").read_text())["summary"]
    assert summary["pairs_cached"] == summary["pairs_tried"] == 10
    assert summary["refinement"] is None and "refine" not in summary["timings"]
    before, after = read_tum(src / "trajectory.txt"), read_tum(out / "trajectory.txt")
    assert np.abs(before.positions - after.positions).max() > 1e-5
    gt = groundtruth(open_sequence(FR1))
    for trajectory in (before, after):
        assert evaluate(trajectory, gt)[1].stats.rmse < 0.01
    for entry in sorted((out / "cache" / "pairs").glob("*/*.json")):  # the matches behind each pose
        pair = json.loads(entry.read_text())
        if pair["success"]:
            assert len(pair["keypoint_pairs"]) == pair["inliers"]["keypoints"] > 0, entry.name


@pytest.mark.heavy
def test_a_rerun_reads_its_refinement_from_the_cache_and_refines_again_when_anything_it_read_changed(
    demo_run, tmp_path, monkeypatch
):
    """A rerun of the demo's folder reads every pair from the cache, and so its refinement too: it
    must not solve (the solver here fails the test if called), and the trajectory is the demo's to
    the byte. A damaged entry is named and solved again, to the same trajectory; a changed
    refinement setting solves again, to another."""
    import json
    import shutil

    from conftest import FR1
    from typer.testing import CliRunner

    import omslam.pipeline.run as run_mod
    from omslam.cli import app
    from omslam.errors import CacheWarning

    src, _ = demo_run
    out = tmp_path / "again"
    shutil.copytree(src, out)
    args = ["run", str(FR1), "--stride", "2", "--no-mesh", "--out", str(out)]
    real = run_mod.refine

    def not_solving(*a, **kw):
        raise AssertionError("refined again")

    monkeypatch.setattr(run_mod, "refine", not_solving)
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "(from cache)" in res.output
    first = json.loads((src / "report.json").read_text())["summary"]["refinement"]
    again = json.loads((out / "report.json").read_text())["summary"]["refinement"]
    assert again == {**first, "from_cache": True} and first["from_cache"] is False
    assert (out / "trajectory.txt").read_bytes() == (src / "trajectory.txt").read_bytes()

    monkeypatch.setattr(run_mod, "refine", real)
    (entry,) = (out / "cache" / "refined").glob("*.npz")
    entry.write_bytes(entry.read_bytes()[:200])  # a kill in the middle of someone else's copy
    with pytest.warns(CacheWarning, match="does not load; refined again") as caught:
        assert CliRunner().invoke(app, args).exit_code == 0
    assert str(entry) in str(caught[0].message)
    assert json.loads((out / "report.json").read_text())["summary"]["refinement"]["from_cache"] is False
    assert (out / "trajectory.txt").read_bytes() == (src / "trajectory.txt").read_bytes()

    changed = tmp_path / "c.yaml"
    changed.write_text("graph:\n  refine_pixel_sigma: 2.0\n")
    assert CliRunner().invoke(app, [*args, "--config", str(changed)]).exit_code == 0
    summary = json.loads((out / "report.json").read_text())["summary"]
    assert summary["pairs_cached"] == summary["pairs_tried"] and summary["refinement"]["from_cache"] is False
    assert (out / "trajectory.txt").read_bytes() != (src / "trajectory.txt").read_bytes()
    assert len(list((out / "cache" / "refined").glob("*.npz"))) == 2


def test_noise_estimate_recovers_pixel_and_disparity_noise_despite_outliers(rng):
    """robust_sigmas: 1.4826 x the median absolute residual, per group; 10 % gross outliers move it
    by about 13 % (a standard deviation would be many times too large)."""
    from omslam.graph.refine import robust_sigmas

    n = 20000
    u_left, v = rng.normal(0, 0.8, n), rng.normal(0, 0.8, n)
    disparity = rng.normal(0, 0.3, n)
    errors = np.column_stack([u_left, u_left - disparity, v])
    errors[: n // 10] += rng.uniform(-50, 50, (n // 10, 3))
    pixel, disp = robust_sigmas(errors)
    assert abs(pixel / 0.8 - 1) < 0.15 and abs(disp / 0.3 - 1) < 0.15, (pixel, disp)
    assert np.std(errors[:, 0]) > 5 * pixel
    from omslam.graph.refine import NOISE_FLOOR

    assert robust_sigmas(np.zeros((10, 3))) == (NOISE_FLOOR, NOISE_FLOOR)  # exact data: the floor, not 0


def test_nothing_observed_keeps_the_pose_graph_without_a_noise_estimate_of_nothing(rng, recwarn):
    """Edges held by objects alone (no keypoint matches): no track, the pose graph's poses stand,
    and no noise is estimated from no residuals (it was NaN, with a numpy warning)."""
    from omslam.geometry import relative
    from omslam.graph.posegraph import Edge

    truth, pixels, depths = _scene(rng)
    graph = GraphResult(truth.copy(), list(range(len(truth))))
    edges = [Edge(i, i + 1, relative(truth[i], truth[i + 1]), np.eye(6), False, "odometry") for i in range(4)]
    out, stats = refine(graph, build_tracks({}), pixels, depths, K, edges, set(), GraphConfig())
    assert out is graph and stats.tracks == 0 and stats.between == 4 and stats.pixel_sigma == 0.0
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_a_budget_of_observations_spreads_over_the_keyframes_and_still_refines(rng):
    """refine_max_observations: 1900 observations (400 tracks in 5 keyframes) under a budget of
    1000 keep the longest tracks, 200 a keyframe, and the perturbed poses still come back; a
    budget they fit leaves every observation in."""
    from omslam.graph.refine import within_budget

    truth, pixels, depths = _scene(rng)
    n = len(truth)
    perturbed = truth.copy()
    for k in range(1, n):
        perturbed[k] = (
            make_pose(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), rng.normal(0, 0.03, 3)) @ truth[k]
        )
    matches = _chain_matches(n)
    matches[(0, 1)] = matches[(0, 1)][:300]  # 100 tracks start at keyframe 1: four observations, not five
    graph = GraphResult(perturbed, list(range(n)))
    out, stats = refine(
        graph, build_tracks(matches), pixels, depths, K, [], set(), GraphConfig(refine_max_observations=1000)
    )
    assert stats.observations <= 1000 and stats.over_budget == 1900 - stats.observations, stats
    assert _error_cm(out.poses, truth) < 0.05, _error_cm(out.poses, truth)
    kept = within_budget(build_tracks(matches).members, list(range(n)), 1000)
    per_frame = np.bincount([k for t in kept for k, _ in t], minlength=n)
    assert per_frame.max() <= 200 and per_frame.min() >= 150, per_frame
    assert sorted(len(t) for t in kept)[-1] == 5 and len(kept[0]) == 5  # the longest tracks first
    everything = build_tracks(matches).members
    assert within_budget(everything, list(range(n)), 1900) is everything


def test_the_weight_is_checked_once_more_on_the_tukey_solution(rng):
    """graph.refine._solve, step 5: with 30 % of the keypoints 20 px off, the Huber solves lean on
    them and the edges' weight they give is another than the Tukey solution's; the weight is then
    re-estimated there and Tukey solved once more (one solve more than the Huber rounds and one
    Tukey solve)."""
    from omslam.geometry import relative
    from omslam.graph.posegraph import Edge

    truth, pixels, depths = _scene(rng)
    n = len(truth)
    matches = _chain_matches(n)
    noisy = {}
    for k, uv in pixels.items():
        noisy[k] = uv + rng.normal(0, 1.0, uv.shape)
        bad = rng.choice(len(uv), len(uv) * 3 // 10, replace=False)
        noisy[k][bad] += rng.normal(0, 20, (len(bad), 2))
    edges = []
    for i in range(n - 1):
        wrong = make_pose(Rotation.from_rotvec(rng.normal(0, 0.001, 3)).as_matrix(), rng.normal(0, 0.002, 3))
        edges.append(Edge(i, i + 1, wrong @ relative(truth[i], truth[i + 1]), np.eye(6) * 1e4, False, "odometry"))
    graph = GraphResult(truth.copy(), list(range(n)))
    out = {}
    for name, conf in (("huber", GraphConfig(refine_noise_rounds=0)), ("default", GraphConfig())):
        solves: list[int] = []
        _, stats = refine(
            graph,
            build_tracks(matches),
            noisy,
            depths,
            K,
            edges,
            set(matches),
            conf,
            functools.partial(solves.append, 1),
        )
        out[name] = (stats.edge_weight, len(solves))
    (huber_weight, huber_solves), (weight, default_solves) = out["huber"], out["default"]
    # measured: 49 against 30 (the Huber solution found 30 right to 5 %: no weight round ran)
    assert abs(np.log(weight / huber_weight)) > np.log(1.05), out
    assert default_solves == huber_solves + 2, out


def test_a_solve_stops_where_an_iteration_gains_less_than_the_tolerance(rng):
    """graph.refine_tolerance: a looser tolerance stops each solve sooner (fewer iterations in
    all); the default's poses are those of a far stricter one to a small part of the error that
    1 px of noise leaves (measured: 47, 16 and 5 iterations; 0.004 cm apart, 0.21 cm off the truth)."""
    truth, pixels, depths = _scene(rng)
    n = len(truth)
    matches = _chain_matches(n)
    noisy = {k: uv + rng.normal(0, 1.0, uv.shape) for k, uv in pixels.items()}
    graph = GraphResult(_perturbed(truth, rng), list(range(n)))
    default = GraphConfig().refine_tolerance
    runs = {
        tol: refine(graph, build_tracks(matches), noisy, depths, K, [], set(), GraphConfig(refine_tolerance=tol))
        for tol in (1e-7, default, 1e-1)
    }
    iterations = {tol: stats.iterations for tol, (_, stats) in runs.items()}
    assert iterations[1e-7] > iterations[default] > iterations[1e-1], iterations
    strict = runs[1e-7][0].poses
    assert _error_cm(runs[default][0].poses, strict) < 0.25 * _error_cm(strict, truth)
