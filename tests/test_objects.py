import json

import numpy as np
import pytest
from conftest import made_once
from scipy.spatial.transform import Rotation

from omslam.config import FeatureConfig, GraphConfig, RegistrationConfig
from omslam.data import open_sequence
from omslam.data.frame import Frame
from omslam.features import extract
from omslam.geometry import make_pose, pose_error, relative
from omslam.graph.filters import Rule, gate
from omslam.objects.matching import match_objects
from omslam.objects.observation import ObjectObservation, sample
from omslam.objects.sources import Perturbed, Scan2CADTruth, SynthTruth
from omslam.registration.energy import KeypointBlock, ObjectBlock, ObjectVariable, PoseVariable, Problem
from omslam.registration.pairwise import prepare_frame, register_pair
from omslam.synth.generate import SynthConfig, generate
from omslam.synth.overlap import overlap


@pytest.fixture(scope="session")
def orbit(tmp_path_factory):
    # A narrow (34 deg) view orbiting a sofa: frames 0 and 7 see it from opposite sides.
    conf = SynthConfig(scene_seed=6, frames=8, fps=1.0, speed=1.1, path="orbit", width=320, height=240, clean=True)
    return made_once(tmp_path_factory, "orbit", lambda d: generate(conf, d / "orbit")) / "orbit"


def prepared(seq, src, k, conf):
    f = seq[k]
    return prepare_frame(f, extract(f.color, FeatureConfig("sift")), conf, src(f, seq.records[k].name) if src else None)


def test_zero_overlap_registers_from_the_shared_object(orbit):
    seq, src, conf = open_sequence(orbit), SynthTruth(orbit), RegistrationConfig()
    a, b = prepared(seq, src, 0, conf), prepared(seq, src, 7, conf)
    assert overlap(a.frame.depth, a.frame.pose, b.frame.depth, b.frame.pose, a.frame.K) < 0.01
    without = register_pair(prepared(seq, None, 0, conf), prepared(seq, None, 7, conf), FeatureConfig("sift"), conf)
    assert not without.success
    r = register_pair(a, b, FeatureConfig("sift"), conf)
    assert r.success and r.used_objects and r.inliers["keypoints"] == 0 and r.inliers["objects"] > 100
    dt, dr = pose_error(r.T_ij, relative(a.frame.pose, b.frame.pose))
    assert dt < 5.0 and dr < 3.0, (dt, dr)
    o = r.objects[0]
    objects = {x["id"]: x for x in json.loads((orbit / "objects.json").read_text())["objects"]}
    np.testing.assert_allclose(o["extent"], objects[o["instance"]]["extent"], atol=0.02)


def _points(n, seed):
    return np.random.default_rng(seed).uniform([-1, -1, 1.5], [1, 1, 3.5], (n, 3))


def test_wrong_object_match_is_outvoted_by_keypoints():
    """An object correspondence implying a 40 cm different pose loses against good keypoints."""
    T = make_pose(Rotation.from_euler("xyz", [5, -10, 8], degrees=True).as_matrix(), [0.2, -0.1, 0.15])
    p_j = _points(120, 1)
    p_i = p_j @ T[:3, :3].T + T[:3, 3]
    # object seen in i at pose O_i; its "match" in j is really another instance 40 cm away
    O_i = make_pose(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [0.3, 0.2, 2.5])
    wrong = make_pose(np.eye(3), [0.4, 0, 0])
    extent = np.array([0.8, 0.9, 0.6])
    noc = np.random.default_rng(2).uniform(-0.5, 0.5, (300, 3))
    obj = noc * extent
    d_i = obj @ O_i[:3, :3].T + O_i[:3, 3]
    O_j_wrong = np.linalg.inv(T) @ wrong @ O_i
    d_j = obj @ O_j_wrong[:3, :3].T + O_j_wrong[:3, 3]
    prob = Problem()
    prob.add_variable("camera", PoseVariable(np.eye(4), "euler"))
    prob.add_variable("object0", ObjectVariable(O_i, extent))
    prob.add_block(KeypointBlock(p_i, p_j))
    blk = ObjectBlock(noc, d_i, noc, d_j, "object0")
    prob.add_block(blk)
    prob.solve_robust((0.15, 0.10, 0.05))
    dt, dr = pose_error(prob.variables["camera"].matrix, T)
    assert dt < 2.0 and dr < 1.0, (dt, dr)
    assert blk.n_active == 0  # the contradicting object was dropped


def test_object_filters_reject_far_or_degenerate_objects():
    from omslam.registration.pairwise import PairResult

    conf = GraphConfig(loop_filters=True, chain_check=False, min_fitness_ratio=0)
    base = dict(i=0, j=5, T_ij=make_pose(np.eye(3), [0.3, 0, 0]), success=True, used_objects=True)
    far = PairResult(**base, objects=[{"class": "sofa", "extent": [1, 1, 1], "z_i": 3.0, "z_j": 2.6}])
    assert not gate(0, 5, far, conf).accepted and gate(0, 5, far, conf).rule is Rule.OBJECT_FILTER
    flat = PairResult(**base, objects=[{"class": "sofa", "extent": [1, 0.01, 1], "z_i": 1.0, "z_j": 1.2}])
    assert not gate(0, 5, flat, conf).accepted
    good = PairResult(**base, objects=[{"class": "sofa", "extent": [1, 0.5, 1], "z_i": 1.9, "z_j": 3.0}])
    assert gate(0, 5, good, conf).accepted


def _obs(instance, symmetry="none", cls="chair", n=40):
    o = ObjectObservation(
        cls, 5, np.ones((4, 4), bool), np.zeros((4, 4, 3)), np.array([0.5, 0.9, 0.5]), symmetry, instance=instance
    )
    o.points_noc = np.zeros((n, 3))
    return o


def test_symmetric_objects_are_excluded_and_scale_checked():
    assert match_objects([_obs(1, "infinite")], [_obs(1, "infinite")], 0.05) == []
    assert len(match_objects([_obs(1, "infinite")], [_obs(1, "infinite")], 0.05, use_symmetric=True)) == 1
    big = _obs(1)
    big.scale = big.scale * 2
    assert match_objects([_obs(1)], [big], 0.05) == []  # scale ratio >= 1.5
    m = match_objects([_obs(1, n=20), _obs(2, n=80)], [_obs(2, n=90), _obs(1, n=30)], 0.05)
    assert len(m) == 1 and (m[0].a, m[0].b) == (1, 0)  # top-1 by surviving points


def test_perturbation_is_deterministic_and_wrong_ids(orbit):
    seq = open_sequence(orbit)
    f, name = seq[0], seq.records[0].name
    p = Perturbed(SynthTruth(orbit), noc_noise=0.02, scale_error=0.1, wrong_id_rate=1.0, seed=3)
    a, b = p(f, name), p(f, name)
    assert all(x.instance < 0 for x in a)
    np.testing.assert_array_equal(a[0].noc, b[0].noc)
    clean = SynthTruth(orbit)(f, name)[0]
    assert 0.01 < np.abs(a[0].noc[a[0].mask] - clean.noc[clean.mask]).mean() < 0.03


def test_scan2cad_reader_maps_a_hand_built_annotation(tmp_path):
    """Camera at the scan origin looking along +z at a wall 2 m away; a chair box centred at (1, 0, 2)."""
    ann = [
        {
            "id_scan": "scene0000_00",
            "trs": {"translation": [0, 0, 0], "rotation": [1, 0, 0, 0], "scale": [1, 1, 1]},
            "aligned_models": [
                {
                    "catid_cad": "03001627",
                    "id_cad": "x",
                    "sym": "__SYM_NONE",
                    "center": [0, 0, 0],
                    "bbox": [0.25, 0.4, 0.25],
                    "trs": {"translation": [1.0, 0.0, 2.0], "rotation": [1, 0, 0, 0], "scale": [1, 1, 1]},
                }
            ],
        }
    ]
    path = tmp_path / "full_annotations.json"
    path.write_text(json.dumps(ann))
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    depth = np.full((80, 100), 2.0, np.float32)
    frame = Frame(0, 0.0, np.zeros((80, 100, 3), np.uint8), depth, K, np.eye(4))
    obs = Scan2CADTruth(path, "scene0000_00")(frame, "0")
    assert len(obs) == 1 and obs[0].cls == "chair" and obs[0].symmetry == "none"
    np.testing.assert_allclose(obs[0].scale, [0.5, 0.8, 0.5])
    # pixel (u, v) = (90, 40): x = (90 - 50) * 2 / 100 = 0.8, y = 0 -> NOC ((0.8 - 1) / 0.5, 0, 0)
    assert obs[0].mask[40, 90] and not obs[0].mask[40, 50]
    np.testing.assert_allclose(obs[0].noc[40, 90], [-0.4, 0.0, 0.0], atol=1e-9)
    assert sample(obs[0], depth, K, min_points=5)


def test_run_with_ground_truth_objects(tmp_path):
    import csv

    from typer.testing import CliRunner

    from omslam.cli import app

    data = tmp_path / "walk"
    generate(SynthConfig(scene_seed=6, frames=5, fps=1.0, speed=1.1, path="orbit", width=320, height=240), data)
    res = CliRunner().invoke(
        app,
        [
            "run",
            str(data),
            "--stride",
            "1",
            "--matcher",
            "sift",
            "--objects",
            "gt",
            "--no-mesh",
            "--out",
            str(tmp_path / "r"),
        ],
    )
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader((tmp_path / "r" / "edges.csv").open()))
    assert any(r["used_objects"] == "1" and int(r["object_points"]) > 0 for r in rows)
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["summary"]["ate_rmse_m"] < 0.05


def test_zero_initialization_starts_everything_at_zero_as_the_release(orbit):
    """object_init zero: camera and objects at the identity, scales 1 (the release); procrustes:
    the camera from Kabsch (or an object match) and each object from its per-frame fit."""
    import dataclasses

    from omslam.registration import pairwise

    seq, src = open_sequence(orbit), SynthTruth(orbit)
    results = {}
    for init in ("procrustes", "zero"):
        conf = dataclasses.replace(RegistrationConfig(), object_init=init)
        a, b = prepared(seq, src, 0, conf), prepared(seq, src, 1, conf)
        km = pairwise._keypoints(a, b, FeatureConfig("sift"), conf, "pair", {})
        p_i, p_j, kab = km.p_i, km.p_j, km.kab
        matches = pairwise._object_matches(a, b, conf, "pair", kab is not None and kab.success)
        problem, _, blocks = pairwise._joint_problem(a, b, p_i, p_j, kab, matches, conf)
        camera, objects = problem.variables["camera"].matrix, [problem.variables[blk.variable] for blk, _ in blocks]
        assert blocks, "the orbit's first frames share an object"
        if init == "zero":
            np.testing.assert_allclose(camera, np.eye(4))
            for var in objects:
                np.testing.assert_allclose(var.matrix, np.eye(4))
                np.testing.assert_allclose(var.scale, np.ones(3))
        else:  # from Kabsch, or here (too few keypoints) from the first object match
            assert kab is None or not kab.success or np.allclose(camera, kab.T)
            assert not np.allclose(camera, np.eye(4)) and not np.allclose(objects[0].matrix, np.eye(4))
        results[init] = register_pair(a, b, FeatureConfig("sift"), conf)
    dt, dr = pose_error(results["zero"].T_ij, results["procrustes"].T_ij)
    assert results["zero"].success and dt < 1.0 and dr < 1.0, (dt, dr)


def test_object_reject_floor_reaches_the_object_blocks(orbit):
    """registration.object_reject_floor is carried by every object block of the joint problem
    (the floor's effect on a solve: tests/test_registration.py), and by no keypoint block."""
    import dataclasses

    from omslam.registration import pairwise

    seq, src = open_sequence(orbit), SynthTruth(orbit)
    conf = dataclasses.replace(RegistrationConfig(), object_reject_floor=0.1)
    a, b = prepared(seq, src, 0, conf), prepared(seq, src, 1, conf)
    km = pairwise._keypoints(a, b, FeatureConfig("sift"), conf, "pair", {})
    matches = pairwise._object_matches(a, b, conf, "pair", km.kab is not None and km.kab.success)
    problem, kp, blocks = pairwise._joint_problem(a, b, km.p_i, km.p_j, km.kab, matches, conf)
    assert blocks and all(blk.reject_floor == 0.1 for blk, _ in blocks)
    assert kp is None or kp.reject_floor == 0.0


def test_objects_alone_replace_a_joint_pose_that_wrong_keypoints_pulled_away(orbit, monkeypatch):
    """Frames 0 and 7 share nothing but the sofa. A test double stands in for keypoint matching:
    twelve matches that agree with each other on a camera that did not move (what a few wrong
    matches on repeated texture look like). They outweigh every object point in the joint energy;
    the objects solved alone give the right pose, and the free-space check says which to keep: the
    still camera puts 60 % of frame 7's points in space frame 0 saw empty."""
    from dataclasses import replace

    from omslam.registration import pairwise

    seq, src, conf = open_sequence(orbit), SynthTruth(orbit), RegistrationConfig()
    a, b = prepared(seq, src, 0, conf), prepared(seq, src, 7, conf)
    truth = relative(a.frame.pose, b.frame.pose)
    p_i = p_j = np.random.default_rng(0).uniform([-1, -0.5, 1.5], [1, 0.5, 3.0], (12, 3))
    monkeypatch.setattr(pairwise, "match", lambda *_: (np.stack([np.arange(12)] * 2, 1), np.ones(12)))
    monkeypatch.setattr(pairwise, "lift_matches", lambda *_: (p_i, p_j, np.arange(12)))
    joint = register_pair(a, b, FeatureConfig("sift"), replace(conf, object_alone_alternative=False))
    assert joint.inliers["keypoints"] == 12
    assert not joint.success or pose_error(joint.T_ij, truth)[0] > 30  # the wrong matches won
    r = register_pair(a, b, FeatureConfig("sift"), conf)
    assert r.success and r.used_objects and r.inliers["keypoints"] == 0
    dt, dr = pose_error(r.T_ij, truth)
    assert dt < 5.0 and dr < 3.0, (dt, dr)
