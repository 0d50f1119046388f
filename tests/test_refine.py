"""The global refinement (graph.refine): keypoint tracks and the sparse problem over poses and
landmarks, on exact synthetic observations where the truth is known."""

import dataclasses

import numpy as np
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


def _error_cm(poses, truth):
    return float(np.abs(poses[:, :3, 3] - truth[:, :3, 3]).max() * 100)


def test_refinement_pulls_perturbed_poses_back_to_the_truth(rng):
    truth, pixels, depths = _scene(rng)
    n = len(truth)
    matches = _chain_matches(n)
    perturbed = truth.copy()
    for k in range(1, n):  # the pose graph's answer, off by a few centimetres and a degree
        perturbed[k] = (
            make_pose(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), rng.normal(0, 0.03, 3)) @ truth[k]
        )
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


def test_refine_flag_reruns_a_finished_run_from_its_cache(demo_run, tmp_path):
    """``omslam run --refine`` on a copy of the demo run folder: every pair comes from the cache,
    the refinement reports its tracks, the trajectory moves (the stage ran) and stays right."""
    import json
    import shutil

    from conftest import FR1
    from typer.testing import CliRunner

    from omslam.cli import app
    from omslam.data import open_sequence
    from omslam.data.frame import groundtruth
    from omslam.evaluation.pipeline import evaluate
    from omslam.trajectory import read_tum

    src, _ = demo_run
    out = tmp_path / "refined"
    shutil.copytree(src, out)
    res = CliRunner().invoke(app, ["run", str(FR1), "--stride", "2", "--no-mesh", "--refine", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "global refinement" in res.output
    summary = json.loads((out / "report.json").read_text())["summary"]
    assert summary["pairs_cached"] == summary["pairs_tried"] == 10
    refinement = summary["refinement"]
    assert refinement["tracks"] > 100 and not refinement["failed"], refinement
    assert "refine" in summary["timings"]
    before, after = read_tum(src / "trajectory.txt"), read_tum(out / "trajectory.txt")
    assert np.abs(before.positions - after.positions).max() > 1e-5
    ate = evaluate(after, groundtruth(open_sequence(FR1)))[1].stats.rmse
    assert ate < 0.01, ate
    assert "refine: true" in (out / "config.yaml").read_text()
    for entry in sorted((out / "cache" / "pairs").glob("*/*.json")):  # the matches behind each pose
        pair = json.loads(entry.read_text())
        if pair["success"]:
            assert len(pair["keypoint_pairs"]) == pair["inliers"]["keypoints"] > 0, entry.name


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
