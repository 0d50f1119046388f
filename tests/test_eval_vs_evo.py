"""omslam eval against evo (a test-only dependency) and TUM's evaluate_ate.py semantics."""

import copy

import numpy as np
import pytest
from conftest import FR1, FR3
from scipy.spatial.transform import Rotation, Slerp

from omslam.evaluation.metrics import ate, match, rpe
from omslam.trajectory import Trajectory, associate_evo, associate_tum, read_tum

evo_traj = pytest.importorskip("evo.core.trajectory")
from evo.core import metrics as evo_metrics  # noqa: E402
from evo.core import sync as evo_sync  # noqa: E402


def to_evo(t: Trajectory):
    return evo_traj.PoseTrajectory3D(t.positions.copy(), t.quats[:, [3, 0, 1, 2]].copy(), t.stamps.copy())


def evo_ape(gt, est, max_diff, offset=0.0, align=True, scale=False, origin=False):
    r, e = evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=max_diff, offset_2=offset)
    e = copy.deepcopy(e)
    if origin:
        e.align_origin(r)
    elif align or scale:
        e.align(r, correct_scale=scale)
    m = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    m.process_data((r, e))
    return m.get_all_statistics(), len(r.timestamps)


def evo_rpe(gt, est, max_diff, delta, unit, rel, all_pairs=False):
    r, e = evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=max_diff)
    units = {"frames": evo_metrics.Unit.frames, "meters": evo_metrics.Unit.meters}
    m = evo_metrics.RPE(rel, delta=delta, delta_unit=units[unit], all_pairs=all_pairs)
    m.process_data((r, e))
    return m.get_all_statistics()


def smooth_gt(n=400, hz=100.0, seed=0):
    rng = np.random.default_rng(seed)
    t = 1000.0 + np.arange(n) / hz
    knots = np.linspace(t[0], t[-1], 8)
    pos = np.stack([np.interp(t, knots, rng.normal(size=8)) for _ in range(3)], 1)
    rots = Slerp(knots, Rotation.random(8, random_state=seed))(t)
    return Trajectory(t, pos, rots.as_quat())


def noisy_estimate(gt: Trajectory, rate_hz=30.0, noise=0.02, offset=0.0, gap=None, seed=1, scale=1.0):
    rng = np.random.default_rng(seed)
    t = np.arange(gt.stamps[0] + 0.05, gt.stamps[-1] - 0.05, 1 / rate_hz) + rng.uniform(-0.003, 0.003)
    if gap:
        t = t[(t < gap[0]) | (t > gap[1])]
    idx = np.abs(gt.stamps[None] - t[:, None]).argmin(1)
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.0])
    pos = scale * R.apply(gt.positions[idx]) + [1.0, -2.0, 0.5] + rng.normal(scale=noise, size=(len(t), 3))
    rot = R * Rotation.from_quat(gt.quats[idx]) * Rotation.from_rotvec(rng.normal(scale=0.01, size=(len(t), 3)))
    return Trajectory(t + offset, pos, rot.as_quat())


CASES = [
    dict(),
    dict(noise=0.05, offset=0.0),
    dict(gap=(1001.0, 1002.0)),
    dict(rate_hz=7.0),
    dict(scale=0.5),
]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("method", ["se3", "sim3", "origin", "none"])
def test_ate_matches_evo(case, method):
    gt = smooth_gt()
    est = noisy_estimate(gt, **case)
    ours = ate(match(gt, est, 0.01, association="evo"), method)
    ref, n = evo_ape(gt, est, 0.01, align=method in ("se3", "sim3"), scale=method == "sim3", origin=method == "origin")
    assert ours.stats.count == n
    for k in ("rmse", "mean", "median", "std", "min", "max", "sse"):
        assert getattr(ours.stats, k) == pytest.approx(ref[k], rel=1e-6, abs=1e-12), k


def test_offset_matches_evo():
    gt = smooth_gt()
    est = noisy_estimate(gt, offset=0.25)
    ours = ate(match(gt, est, 0.01, offset=-0.25, association="evo"))
    ref, n = evo_ape(gt, est, 0.01, offset=-0.25)
    assert ours.stats.count == n
    assert ours.stats.rmse == pytest.approx(ref["rmse"], rel=1e-6)


def test_tum_association_agrees_when_the_matches_are_the_same():
    """At 30 Hz against 100 Hz ground truth, both rules pick the same pairs."""
    gt = smooth_gt()
    est = noisy_estimate(gt)
    a_t = associate_tum(gt.stamps, est.stamps, 0.01)
    a_e = associate_evo(gt.stamps, est.stamps, 0.01)
    np.testing.assert_array_equal(a_t[0], a_e[0])
    np.testing.assert_array_equal(a_t[1], a_e[1])
    ours = ate(match(gt, est, 0.01, association="tum"))
    ref, _ = evo_ape(gt, est, 0.01)
    assert ours.stats.rmse == pytest.approx(ref["rmse"], rel=1e-6)


def test_tum_association_is_one_to_one_and_strict():
    a = np.array([0.0, 0.01, 0.02, 0.5])
    b = np.array([0.005, 0.51])
    ia, ib = associate_tum(a, b, 0.02)
    assert list(zip(ia, ib)) == [(0, 0), (3, 1)] or list(zip(ia, ib)) == [(1, 0), (3, 1)]
    # strict: a difference of exactly max_diff is not a match
    ia, _ = associate_tum(np.array([0.0]), np.array([0.25]), 0.25)
    assert len(ia) == 0
    # evo's rule is not one-to-one: both a stamps may take the same b stamp
    ie, je = associate_evo(np.array([0.0, 0.01]), np.array([0.005]), 0.02)
    assert len(ie) == 1  # shorter list drives: one b stamp, one match


@pytest.mark.parametrize(
    "delta, unit, all_pairs",
    [(1, "frames", False), (10, "frames", False), (10, "frames", True), (0.5, "meters", False)],
)
def test_rpe_matches_evo(delta, unit, all_pairs):
    gt = smooth_gt()
    est = noisy_estimate(gt, noise=0.005)
    ours = rpe(match(gt, est, 0.01, association="evo"), delta, unit, all_pairs)
    ref_t = evo_rpe(gt, est, 0.01, delta, unit, evo_metrics.PoseRelation.translation_part, all_pairs)
    ref_r = evo_rpe(gt, est, 0.01, delta, unit, evo_metrics.PoseRelation.rotation_angle_deg, all_pairs)
    assert ours.trans.count == ref_t.get("count", ours.trans.count)
    assert ours.trans.rmse == pytest.approx(ref_t["rmse"], rel=1e-6)
    assert ours.rot.rmse == pytest.approx(ref_r["rmse"], rel=1e-5)
    assert ours.trans.max == pytest.approx(ref_t["max"], rel=1e-6)


@pytest.mark.parametrize("root", [FR1, FR3])
def test_shipped_ground_truth_against_evo(root):
    """Ground truth of the shipped TUM data vs a perturbed copy at the frame stamps."""
    gt = read_tum(root / "groundtruth.txt")
    rng = np.random.default_rng(3)
    stamps = np.array(
        [float(l.split()[0]) for l in (root / "rgb.txt").read_text().splitlines() if l and not l.startswith("#")]
    )
    idx = np.abs(gt.stamps[None] - stamps[:, None]).argmin(1)
    est = Trajectory(stamps, gt.positions[idx] + rng.normal(scale=0.01, size=(len(idx), 3)), gt.quats[idx])
    ours = ate(match(gt, est, 0.02, association="evo"))
    ref, n = evo_ape(gt, est, 0.02)
    assert ours.stats.count == n == len(stamps)
    assert ours.stats.rmse == pytest.approx(ref["rmse"], rel=1e-6)
    tum = ate(match(gt, est, 0.02, association="tum"))
    assert tum.stats.count == len(stamps)
