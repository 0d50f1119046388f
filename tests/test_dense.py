"""The refinement's dense term (graph.dense): point-to-plane pairs between keyframes' depth, their
factor's derivatives, and what the term adds to the refinement on a room whose surfaces are known."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from omslam.config import GraphConfig
from omslam.geometry import invert, make_pose
from omslam.graph.dense import DenseCloud, Pairing, pair, residuals, rows, sampled, se3_exp, summary
from omslam.graph.posegraph import Edge, GraphResult
from omslam.graph.refine import build_tracks, refine

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
# A room's floor (y = 1, the camera's y points down), back wall (z = 3) and two side walls, as
# (a point on the plane, its normal); points on them are the depth a camera at the origin sees.
PLANES = [
    (np.array([0.0, 1.0, 0.0]), np.array([0.0, 1.0, 0.0])),
    (np.array([0.0, 0.0, 3.0]), np.array([0.0, 0.0, 1.0])),
    (np.array([-1.5, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])),
    (np.array([1.5, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])),
]


def _surfaces(rng, n=600):
    """Points [N x 3] on the room's planes (within the box |x| <= 1.5, -1 <= y <= 1, 0.5 <= z <= 3)
    and each one's plane normal [N x 3]."""
    points, normals = [], []
    for origin, normal in PLANES:
        p = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(0.5, 3.0, n)])
        p -= np.outer((p - origin) @ normal, normal)  # onto the plane
        points.append(p)
        normals.append(np.tile(normal, (n, 1)))
    return np.vstack(points), np.vstack(normals)


def _cloud(world, normals, P):
    """The room seen from camera-to-world pose P, normals turned to face the camera."""
    cam = (world - P[:3, 3]) @ P[:3, :3]
    n = normals @ P[:3, :3]
    n = np.where(np.einsum("ij,ij->i", n, -cam)[:, None] < 0, -n, n)
    return DenseCloud(cam, n)


def _poses(n_frames=4):
    return np.stack(
        [
            make_pose(
                Rotation.from_euler("xy", [2 * k, 5 * k], degrees=True).as_matrix(), [0.1 * k, 0.02 * k, 0.05 * k]
            )
            for k in range(n_frames)
        ]
    )


def _pairing(rng, m=40):
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    return Pairing(0, 1, rng.normal(size=(m, 3)), rng.normal(size=(m, 3)), n, rng.uniform(0.1, 1, m), np.ones(m))


def test_the_rows_derivatives_are_those_of_their_residuals(rng):
    pairing, T = _pairing(rng), se3_exp(rng.normal(size=6))
    r0, J = rows(pairing, T)
    h = 1e-7
    numeric = np.column_stack([(rows(pairing, T @ se3_exp(np.eye(6)[d] * h))[0] - r0) / h for d in range(6)])
    assert np.abs(J - numeric).max() < 1e-5
    P_j = se3_exp(rng.normal(size=6))  # residuals at two poses are those at their relative pose
    assert np.allclose(residuals(pairing, P_j @ T, P_j), r0)


def test_an_edges_pairs_summarized_as_one_between_factor_keep_their_energy(rng):
    """Near the minimum T*, the pairs' energy sum w r^2 / sigma^2 above its minimum is the
    summary's quadratic form: the between factor at T* with information H loses nothing."""
    sigma, truth = 0.01, se3_exp(rng.normal(size=6) * 0.3)
    pairing = _pairing(rng)  # points on planes through truth's image of p, 1 cm of noise off them
    pairing.q = pairing.p @ truth[:3, :3].T + truth[:3, 3] + pairing.n * rng.normal(scale=sigma, size=(40, 1))
    pairing.q += np.cross(pairing.n, rng.normal(size=(40, 3))) * 0.05  # anywhere on the plane
    T0 = truth @ se3_exp(rng.normal(size=6) * 0.03)
    T, H = summary(pairing, T0, sigma)

    def energy(T):
        return float(np.sum(pairing.w * rows(pairing, T)[0] ** 2) / sigma**2)

    assert np.abs(rows(pairing, T)[1].T @ (pairing.w * rows(pairing, T)[0])).max() < 1e-6  # a minimum
    for _ in range(5):
        xi = rng.normal(size=6) * 1e-3
        assert energy(T @ se3_exp(xi)) - energy(T) == pytest.approx(xi @ H @ xi, rel=0.02)
    assert energy(T) < energy(T0)


def test_pairs_are_the_nearest_points_within_reach_that_face_the_same_way(rng):
    world, normals = _surfaces(rng)
    P = _poses(2)
    src, dst = _cloud(world, normals, P[0]), _cloud(world, normals, P[1])
    T_ji = invert(P[1]) @ P[0]
    exact = pair(0, 1, src, dst, T_ji, max_distance=0.05, max_angle_deg=30, sigma=0.01)
    assert len(exact.p) > 0.9 * len(src.points)  # the same surfaces, seen from both
    assert np.abs(residuals(exact, P[0], P[1])).max() < 1e-9  # points on the planes: no residual
    assert np.all(exact.w == 1.0)
    # 10 cm off each plane: beyond reach
    off = pair(0, 1, src, dst, make_pose(np.eye(3), [0.1, 0.1, 0.1]) @ T_ji, 0.05, 30, 0.01)
    assert len(off.p) < 0.05 * len(src.points)
    # normals facing away (the other side of a wall) pair with nothing
    away = pair(0, 1, DenseCloud(src.points, -src.normals), dst, T_ji, 0.05, 30, 0.01)
    assert len(away.p) == 0
    # a depth sensor's noise: the pair's noise grows with the square of its points' depths
    scaled = pair(0, 1, src, dst, T_ji, 0.05, 30, 0.01, noise="depth")
    assert np.allclose(scaled.scale, (scaled.p[:, 2] ** 2 + scaled.q[:, 2] ** 2) / 2)
    assert np.allclose(scaled.w, 1 / scaled.scale**2) and scaled.scale.min() < 1 < scaled.scale.max()


def test_a_sample_is_deterministic_and_keeps_normals_with_their_points(rng):
    world, normals = _surfaces(rng)
    a, b = sampled(world, normals, 500), sampled(world, normals, 500)
    assert len(a.points) == 500 and np.array_equal(a.points, b.points)
    row = np.flatnonzero((world == a.points[123]).all(axis=1))[0]
    assert np.array_equal(a.normals[123], normals[row])


def test_the_dense_term_pulls_poses_that_noisy_keypoints_leave_off(rng):
    """Keypoints with 3 px noise leave the refined poses millimetres off; the exact depth of the
    room's surfaces, as the dense term, brings them closer to the truth."""
    truth = _poses()
    world_kp = np.column_stack([rng.uniform(-1.4, 1.4, 300), rng.uniform(-0.9, 0.9, 300), rng.uniform(1.5, 2.9, 300)])
    pixels, depths = {}, {}
    for k, P in enumerate(truth):
        cam = (world_kp - P[:3, 3]) @ P[:3, :3]
        uv = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
        pixels[k], depths[k] = uv + rng.normal(scale=3.0, size=uv.shape), cam[:, 2].copy()
    n = len(truth)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    matches = {p: np.column_stack([np.arange(300), np.arange(300)]) for p in pairs}
    perturbed = truth.copy()
    for k in range(1, n):
        perturbed[k] = perturbed[k] @ make_pose(
            Rotation.from_euler("z", 0.5, degrees=True).as_matrix(), [0.01, -0.01, 0.01]
        )
    edges = [Edge(i, j, invert(perturbed[i]) @ perturbed[j], np.eye(6) * 1e-6, False, "loop") for i, j in pairs]
    world, normals = _surfaces(rng)
    clouds = {k: _cloud(world, normals, truth[k]) for k in range(n)}
    graph = GraphResult(perturbed, list(range(n)), {}, 0)
    base = dataclasses.replace(GraphConfig(), refine_edge_weight=0.0, refine_dense_points=0)

    def error_mm(conf, clouds=None):
        refined, stats = refine(graph, build_tracks(matches), pixels, depths, K, edges, set(pairs), conf, clouds=clouds)
        assert not stats.failed
        return float(np.abs(refined.poses[:, :3, 3] - truth[:, :3, 3]).max() * 1000), stats

    without, _ = error_mm(base)
    off, _ = error_mm(base, clouds)  # clouds without refine_dense_points: no dense term
    dense, stats = error_mm(dataclasses.replace(base, refine_dense_points=800), clouds)
    assert off == without and stats.dense_pairs > 0 and stats.dense_sigma < 1e-3
    assert without > 1.0 and dense < without / 3, (without, dense)


def test_a_keyframes_cloud_rebuilt_for_the_refinement_is_the_one_registration_used():
    """pipeline.cache.FrameProvider.cloud_of: once the frame cache has dropped a keyframe, the
    refinement's cloud is built again, from the depth it was handed or decoded anew; it is the
    cloud the frame's registration had (fr1_desk9's real depth)."""
    from conftest import FR1

    from omslam.config import preset
    from omslam.data import open_sequence
    from omslam.pipeline.cache import FeatureStore, FrameProvider

    conf = preset("tum")
    conf.features.extractor = "sift"  # the keyframes' clouds are the subject (ALIKED: 1.4 s of the test's 1.6)
    seq = open_sequence(FR1)
    cached = FrameProvider(seq, FeatureStore(None, conf.features), conf.registration)
    fresh = FrameProvider(seq, FeatureStore(None, conf.features), conf.registration)
    registered = np.asarray(cached[3].cloud.points), np.asarray(cached[3].cloud.normals)
    for cloud in (fresh.cloud_of(3), fresh.cloud_of(3, seq[3].depth), cached.cloud_of(3)):
        assert np.array_equal(np.asarray(cloud.points), registered[0]) and len(registered[0]) > 1000
        assert np.array_equal(np.asarray(cloud.normals), registered[1])


def test_a_prepared_keyframes_dense_sample_outlives_the_frame_cache(monkeypatch):
    """FrameProvider(dense_points=...): the sample a frame's preparation kept is the one the
    refinement gets after the frame cache dropped the frame, with no cloud built again; a frame
    never prepared gets the same sample from its cloud built anew."""
    from conftest import FR1

    from omslam.config import preset
    from omslam.data import open_sequence
    from omslam.pipeline.cache import FeatureStore, FrameProvider

    conf = preset("tum")
    conf.features.extractor = "sift"  # the samples are the subject (ALIKED: 1.7 s of the test's 1.9)
    seq = open_sequence(FR1)
    kept = FrameProvider(seq, FeatureStore(None, conf.features), conf.registration, capacity=1, dense_points=300)
    kept[3], kept[4]  # keyframe 3 prepared, then dropped from the cache of 1
    fresh = FrameProvider(seq, FeatureStore(None, conf.features), conf.registration, dense_points=300)
    rebuilt = fresh.dense_sample(3, 300)

    def no_rebuild(*args):
        raise AssertionError("the cloud was built again")

    monkeypatch.setattr(kept, "cloud_of", no_rebuild)
    sample = kept.dense_sample(3, 300)
    assert len(sample.points) == 300 and np.array_equal(sample.points, rebuilt.points)
    assert np.array_equal(sample.normals, rebuilt.normals)
    monkeypatch.undo()
    assert len(kept.dense_sample(3, 200).points) == 200  # another count than was kept: built again


def test_a_run_refines_over_the_samples_its_registration_kept(tmp_path, monkeypatch):
    """pipeline.run wires the kept samples in: a fresh run of fr1_desk9 (every keyframe prepared
    for its pairs) has its dense term without building any keyframe's ICP cloud a second time."""
    from conftest import FR1

    from omslam.config import preset
    from omslam.data import open_sequence
    from omslam.pipeline.cache import FrameProvider
    from omslam.pipeline.run import run

    def no_rebuild(*args, **kwargs):
        raise AssertionError("the cloud was built again")

    monkeypatch.setattr(FrameProvider, "cloud_of", no_rebuild)
    conf = preset("tum")
    conf.stride, conf.mesh, conf.features.extractor = 4, False, "sift"
    result = run(conf, open_sequence(FR1), tmp_path / "r")
    assert result.summary.refinement["dense_pairs"] > 0
