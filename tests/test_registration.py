import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import FR1, FR3
from scipy.spatial.transform import Rotation

from omslam.config import FeatureConfig, RegistrationConfig
from omslam.data import open_sequence
from omslam.data.frame import Frame
from omslam.features import extract
from omslam.geometry import make_pose, pose_error, relative
from omslam.geometry.kabsch import kabsch, kabsch_filter
from omslam.registration.energy import KeypointBlock, ObjectBlock, ObjectVariable, PoseVariable, Problem
from omslam.registration.pairwise import prepare_frame, register_pair


def random_pose(seed=0, angle=30.0, shift=0.5):
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(
        np.radians(angle)
        * Rotation.random(random_state=seed).as_rotvec()
        / np.linalg.norm(Rotation.random(random_state=seed).as_rotvec())
    ).as_matrix()
    return make_pose(R, rng.uniform(-shift, shift, 3))


def scene_points(n=200, seed=1):
    rng = np.random.default_rng(seed)
    return rng.uniform([-1, -1, 1], [1, 1, 3], (n, 3))


def test_kabsch_exact():
    T = random_pose()
    src = scene_points()
    dst = src @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(kabsch(src, dst), T, atol=1e-10)


def test_kabsch_filter_rejects_outliers():
    rng = np.random.default_rng(2)
    T = random_pose(3)
    src = scene_points(300)
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.005, size=src.shape)
    bad = rng.choice(300, 90, replace=False)  # 30 % outliers
    dst[bad] += rng.uniform(0.3, 1.0, (90, 3)) * rng.choice([-1, 1], (90, 3))
    res = kabsch_filter(src, dst, 0.05)
    assert res.success
    assert not res.inliers[bad].any()
    assert res.inliers.sum() >= 200
    dt, dr = pose_error(res.T, T)
    assert dt < 0.3 and dr < 0.2


def test_worst_first_removal_survives_half_outliers_that_all_at_once_does_not():
    """registration.kabsch_removal: with half the matches shifted one common way, the first fit is
    pulled so far that removing every violator at once (the release) drops the good matches too."""
    from omslam.registration.pairwise import KABSCH_DROP_FRACTION

    rng = np.random.default_rng(0)
    T = random_pose(3)
    src = scene_points(200)
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.005, size=src.shape)
    bad = rng.choice(200, 100, replace=False)
    dst[bad] += rng.uniform(0.3, 1.0, (100, 3)) * rng.choice([-1, 1], 3)
    worst = kabsch_filter(src, dst, 0.15, drop_fraction=KABSCH_DROP_FRACTION["worst_first"])
    at_once = kabsch_filter(src, dst, 0.15, drop_fraction=KABSCH_DROP_FRACTION["all_at_once"])
    assert worst.success and worst.n_inliers == 100 and not worst.inliers[bad].any()
    assert pose_error(worst.T, T)[0] < 1.0
    assert not at_once.success and "agree" in at_once.reason


def test_kabsch_filter_degenerate_and_too_few():
    src = np.stack([np.linspace(0, 1, 20), np.zeros(20), np.ones(20) * 2], 1)
    res = kabsch_filter(src, src.copy(), 0.2)
    assert not res.success and "collinear" in res.reason
    res = kabsch_filter(src[:4], src[:4], 0.2)
    assert not res.success and "needed" in res.reason


@pytest.mark.parametrize("rotation", ["euler", "lie"])
def test_gauss_newton_converges_from_perturbed_start(rotation):
    rng = np.random.default_rng(4)
    T = random_pose(5, angle=20, shift=0.3)
    p_j = scene_points(150)
    p_i = p_j @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.002, size=p_j.shape)
    p_i[:15] += 0.5  # outliers the robust schedule must drop
    start = T @ make_pose(Rotation.from_rotvec([0.1, -0.08, 0.05]).as_matrix(), [0.1, -0.05, 0.08])
    prob = Problem()
    prob.add_variable("camera", PoseVariable(start, rotation))
    block = KeypointBlock(p_i, p_j)
    prob.add_block(block)
    prob.solve_robust((0.15, 0.10, 0.05))
    assert not block.active[:15].any() and block.active[15:].all()
    # Converged to the least-squares optimum over the inliers (which Kabsch gives in closed form).
    np.testing.assert_allclose(prob.variables["camera"].matrix, kabsch(p_j[15:], p_i[15:]), atol=1e-7)
    dt, dr = pose_error(prob.variables["camera"].matrix, T)
    assert dt < 0.3 and dr < 0.1


def _five_point_jacobian(f, n: int, h: float = 1e-3) -> np.ndarray:
    """[rows x n] derivative of f at 0 by the five-point stencil (error h^4: about 1e-12 here)."""
    columns = []
    for k in range(n):
        e = np.zeros(n)
        e[k] = h
        columns.append((-f(2 * e) + 8 * f(e) - 8 * f(-e) + f(-2 * e)) / (12 * h))
    return np.stack(columns, axis=1)


@pytest.mark.parametrize("rotation", ["euler", "lie"])
def test_closed_form_jacobians_equal_the_derivative_of_the_residuals(rotation):
    """The keypoint and object blocks' own Jacobians, which the solver uses, against the residuals'
    derivative (a fourth-order difference, to 1e-8), away from the start (updated variables, some
    points inactive, a negative scale) so that no term vanishes by accident. A block without a
    closed form gets the solver's own central differences, which agree to 1e-6."""
    rng = np.random.default_rng(7)
    prob = Problem()
    prob.add_variable("camera", PoseVariable(random_pose(2, angle=40), rotation))
    prob.add_variable("object0", ObjectVariable(random_pose(3, angle=70), np.array([0.6, -0.4, 0.9]), rotation))
    kp = KeypointBlock(scene_points(30, 2), scene_points(30, 3))
    obj = ObjectBlock(*(rng.uniform(-1, 1, (k, 3)) for k in (12, 12, 9, 9)), "object0", weight=0.3)
    for b in (kp, obj):
        prob.add_block(b)
        b.active[::4] = False
    for v in prob.variables.values():
        v.update(rng.normal(scale=0.2, size=v.dim))
    slices, n = prob._slices()
    derivative = _five_point_jacobian(lambda d: prob.residual_vector(d, slices), n)
    closed = prob.jacobian(slices, n)
    assert closed.shape == derivative.shape == (3 * (22 + 15), 15)
    assert float(np.abs(derivative).max(axis=0).min()) > 0  # every column is exercised
    np.testing.assert_allclose(closed, derivative, rtol=1e-8, atol=1e-10)

    class ResidualsOnly:  # a block without a closed form: the solver differentiates it itself
        name, reject_floor = "keypoints", 0.0

        def __init__(self, block):
            self.residuals = block.residuals

    prob.blocks = [ResidualsOnly(kp), obj]
    np.testing.assert_allclose(prob.jacobian(slices, n), closed, rtol=1e-6, atol=1e-8)


def test_keypoint_tightening_removes_matches_a_few_centimetres_off_and_leaves_object_points():
    """A quarter of the matches 3.5 cm off in one direction (a repeated texture, a keypoint on an
    edge): under the shared 5 cm cut they pull the pose; the keypoint-only 3 and 2 cm steps remove
    them, while an object's NOC residuals (imperfect predictions, 2-5 cm) keep the shared cut."""

    rng = np.random.default_rng(7)
    T = random_pose(8, angle=15, shift=0.3)
    p_j = scene_points(160)
    p_i = p_j @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.003, size=p_j.shape)
    p_i[:40] += [0.035, 0.0, 0.0]
    noc = rng.uniform(-0.5, 0.5, (60, 3))
    P_o, scale = make_pose(np.eye(3), [0.2, 0.1, 2.0]), np.array([0.8, 0.6, 0.9])
    d_i = (noc * scale) @ P_o[:3, :3].T + P_o[:3, 3] + rng.normal(scale=0.02, size=noc.shape).clip(-0.04, 0.04)
    d_j = (d_i - T[:3, 3]) @ T[:3, :3]

    def solved(tighter, with_object):
        prob = Problem()
        prob.add_variable("camera", PoseVariable(T, "euler"))
        kp = KeypointBlock(p_i, p_j)
        prob.add_block(kp)
        obj = None
        if with_object:
            prob.add_variable("object0", ObjectVariable(P_o, scale, "euler"))
            obj = ObjectBlock(noc, d_i, noc, d_j, "object0")
            prob.add_block(obj)
        prob.solve_robust((0.15, 0.10, 0.05), tighter=tighter)
        return prob, kp, obj

    loose, kp_loose, _ = solved({}, False)
    tight, kp_tight, _ = solved({"keypoints": (0.03, 0.02)}, False)
    assert kp_loose.active.all() and not kp_tight.active[:40].any() and kp_tight.active[40:].mean() > 0.95
    (dt_loose, dr_loose), (dt_tight, dr_tight) = (pose_error(p.variables["camera"].matrix, T) for p in (loose, tight))
    assert dt_loose > 1.5 * dt_tight and dr_loose > 3 * dr_tight, (dt_loose, dr_loose, dt_tight, dr_tight)
    few = Problem()  # with few matches left a step is not applied: dropping one moves the pose too much
    few.add_variable("camera", PoseVariable(T, "euler"))
    few_kp = KeypointBlock(p_i[30:42], p_j[30:42])  # 10 matches 3.5 cm off, 2 right
    few.add_block(few_kp)
    few.solve_robust((0.15, 0.10, 0.05), tighter={"keypoints": (0.03, 0.02)}, tighter_min_active=15)
    assert few_kp.active.all()
    # The edge's evidence still counts the matches within the shared 5 cm of the final pose.
    from omslam.registration.pairwise import _support

    conf = RegistrationConfig()
    assert int(_support(tight, kp_tight, conf).sum()) == len(p_i) > kp_tight.n_active
    assert np.array_equal(_support(loose, kp_loose, dataclasses.replace(conf, gn_reject_keypoints=())), kp_loose.active)
    prob, kp, obj = solved({"keypoints": (0.03, 0.02)}, True)
    e = obj.errors(prob.current_values())
    assert not kp.active[:40].any()
    assert int(((e > 0.02) & obj.active).sum()) > 20  # object points 2-5 cm off are still in


def test_object_reject_floor_keeps_object_points_the_shared_schedule_would_cut():
    """registration.object_reject_floor: NOC residuals 5-10 cm off (an imperfect object) survive the
    schedule's 5 cm step with a 10 cm floor; the keypoints are still cut at 5 cm."""
    rng = np.random.default_rng(5)
    T = random_pose(5, angle=20, shift=0.3)
    p_j = scene_points(100)
    p_i = p_j @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=0.002, size=p_j.shape)
    p_i[:10] += 0.07  # keypoints 7 cm off
    noc = rng.uniform(-0.5, 0.5, (60, 3))
    P_o, scale = make_pose(np.eye(3), [0.2, 0.1, 2.0]), np.array([0.8, 0.6, 0.9])
    d_i = (noc * scale) @ P_o[:3, :3].T + P_o[:3, 3]
    d_i[:20] += rng.choice([-1, 1], (20, 1)) * 0.07 * np.array([[0.0, 0.0, 1.0]])  # 7 cm off along z
    d_j = (d_i - T[:3, 3]) @ T[:3, :3]
    kept = {}
    for floor in (0.0, 0.10):
        prob = Problem()
        prob.add_variable("camera", PoseVariable(T, "euler"))
        kp = KeypointBlock(p_i, p_j)
        prob.add_block(kp)
        prob.add_variable("object0", ObjectVariable(P_o, scale, "euler"))
        obj = ObjectBlock(noc, d_i, noc, d_j, "object0", reject_floor=floor)
        prob.add_block(obj)
        prob.solve_robust((0.15, 0.10, 0.05))
        assert not kp.active[:10].any() and kp.active[10:].all()
        kept[floor] = obj.active.copy()
    assert not kept[0.0][:20].any() and not kept[0.0][60:80].any()
    assert kept[0.10].all()


@pytest.fixture(scope="session")
def fr1():
    return open_sequence(FR1)


def prepared(frame, extractor="aliked", conf=None):
    conf = conf or RegistrationConfig()
    return prepare_frame(frame, extract(frame.color, FeatureConfig(extractor)), conf)


@pytest.mark.parametrize("extractor", ["aliked", "sift"])
def test_fr1_desk_pair_matches_ground_truth(fr1, extractor):
    a, b = fr1[0], fr1[4]
    r = register_pair(prepared(a, extractor), prepared(b, extractor), FeatureConfig(extractor), RegistrationConfig())
    assert r.success, r.reason
    dt, dr = pose_error(r.T_ij, relative(a.pose, b.pose))
    assert dt < 2.0 and dr < 1.0, (dt, dr)
    assert r.inliers["keypoints"] >= 50 and r.icp_fitness > 0.5
    assert np.all(np.linalg.eigvalsh(r.information) > 0)
    assert set(r.timings) >= {"match", "filter", "gn", "icp"}


def test_aliked_in_channels_last_order_finds_the_same_features_under_its_own_cache_key(fr1, monkeypatch):
    """ALIKED runs in channels-last memory order for speed (benchmarks/aliked_layout.py). Its
    features must be the plain layout's to within float rounding, and the layout must be part of
    the cache key, since they are not equal to the bit."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from aliked_layout import same_keypoints  # the benchmark's comparison of the two layouts

    from omslam.features import EXTRACTORS, feature_key

    color = np.ascontiguousarray(fr1[0].color[::2, ::2])  # 320 x 240: a quarter of the time
    conf = FeatureConfig("aliked")
    fast, key = extract(color, conf), feature_key(conf)
    assert EXTRACTORS["aliked"]["layout"] == "channels_last"
    monkeypatch.setitem(EXTRACTORS, "aliked", {**EXTRACTORS["aliked"], "layout": "contiguous"})
    plain = extract(color, conf)
    assert feature_key(conf) != key
    assert len(fast) == len(plain) > 100
    found, score, descriptor = same_keypoints(plain, fast)
    assert found == len(plain)  # every keypoint found again, within 1e-3 px
    assert score < 1e-4 and descriptor < 1e-4


def test_kabsch_removal_setting_reaches_the_filter(fr1, monkeypatch):
    """A spy on the filter (the real one runs): the setting picks how many violators go per refit."""
    import omslam.registration.pairwise as pairwise

    seen = []
    real = pairwise.kabsch_filter
    monkeypatch.setattr(pairwise, "kabsch_filter", lambda *a, **kw: seen.append(kw["drop_fraction"]) or real(*a, **kw))
    a, b = prepared(fr1[0], "sift"), prepared(fr1[4], "sift")
    for removal in ("worst_first", "all_at_once"):
        conf = dataclasses.replace(RegistrationConfig(), kabsch_removal=removal)
        assert register_pair(a, b, FeatureConfig("sift"), conf).success
    assert seen == [0.1, 1.0]


def test_no_overlap_reports_failure(fr1):
    """Frames of two different rooms must not produce a pose."""
    other = open_sequence(FR3)[0]
    a = fr1[0]
    b = Frame(1, 0.0, other.color, other.depth, a.K, None)
    r = register_pair(prepared(a), prepared(b), FeatureConfig("aliked"), RegistrationConfig())
    assert not r.success and r.reason


def test_a_sift_registration_imports_no_torch():
    """A run with SIFT features needs no torch (the energy is NumPy, the learned extractors import
    it when they run): a fresh interpreter registers two fr1/desk frames with omslam's run and
    output modules loaded, as `omslam run --matcher sift` has them, and torch is not among its
    modules (its import was 1.7 s of every such process's start)."""
    import subprocess
    import sys

    probe = (
        "import sys; import omslam.cli, omslam.pipeline.run, omslam.pipeline.outputs; "
        "from omslam.config import FeatureConfig, RegistrationConfig; from omslam.data import open_sequence; "
        "from omslam.features import extract; from omslam.registration.pairwise import prepare_frame, register_pair; "
        f"seq = open_sequence({str(FR1)!r}); conf = RegistrationConfig(); "
        "a, b = (prepare_frame(f, extract(f.color, FeatureConfig('sift')), conf) for f in (seq[0], seq[2])); "
        "r = register_pair(a, b, FeatureConfig('sift'), conf); "
        "print(r.success, sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'kornia', 'torchvision')))"
    )
    cp = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert cp.returncode == 0 and cp.stdout.split() == ["True", "[]"], cp.stdout + cp.stderr


def test_textureless_and_depthless_frames_fail_with_reason(fr1):
    a = fr1[0]
    flat = Frame(1, 0.0, np.full_like(a.color, 128), a.depth, a.K, None)
    r = register_pair(prepared(a, "sift"), prepared(flat, "sift"), FeatureConfig("sift"), RegistrationConfig())
    assert not r.success and "keypoint" in r.reason
    nodepth = Frame(2, 0.0, fr1[1].color, np.zeros_like(a.depth), a.K, None)
    r = register_pair(prepared(a, "sift"), prepared(nodepth, "sift"), FeatureConfig("sift"), RegistrationConfig())
    assert not r.success and "depth" in r.reason


def test_free_space_check_separates_right_from_wrong_poses(fr1):
    from omslam.registration.verify import check_pose

    a, b = fr1[0], fr1[6]
    T = relative(a.pose, b.pose)
    assert check_pose(T, a.depth, b.depth, a.K, 4.0).violating < 0.05
    wrong = T @ make_pose(Rotation.from_euler("y", 25, degrees=True).as_matrix(), [0.3, 0, -0.4])
    assert check_pose(wrong, a.depth, b.depth, a.K, 4.0).violating > 0.15
