import json
import shutil

import cv2
import numpy as np
import pytest
from conftest import FR3, made_once
from typer.testing import CliRunner

from omslam.cli import app
from omslam.data import open_sequence
from omslam.geometry import backproject, invert, make_pose
from omslam.synth.camera import look_at, trajectory
from omslam.synth.generate import SynthConfig, decode_noc, generate
from omslam.synth.overlap import bin_of, overlap
from omslam.synth.scene import make_room

W, H = 160, 120


@pytest.fixture(scope="session")
def clean_tum(tmp_path_factory):
    conf = SynthConfig(scene_seed=3, frames=6, fps=2.0, width=W, height=H, fx=130, fy=130, clean=True)
    return made_once(tmp_path_factory, "clean_tum", lambda d: generate(conf, d / "room")) / "room", conf


def test_reader_takes_tum_layout_without_options(clean_tum):
    out, conf = clean_tum
    seq = open_sequence(out)
    assert len(seq) == 6
    np.testing.assert_allclose(seq.K, conf.K)
    assert all(r.pose is not None for r in seq.records)


def test_groundtruth_is_the_rendered_poses(clean_tum):
    out, conf = clean_tum
    room = make_room(conf.scene_seed)
    poses = trajectory(room, conf.path, conf.frames, conf.fps, conf.speed, np.random.default_rng(conf.scene_seed + 1))
    seq = open_sequence(out)
    for r, P in zip(seq.records, poses):
        np.testing.assert_allclose(r.pose, P, atol=2e-6)


def test_noc_and_depth_agree_with_object_poses(clean_tum):
    """Back-projected depth equals R (noc * extent) + t in the camera frame within 1 mm."""
    out, conf = clean_tum
    seq = open_sequence(out)
    objects = {o["id"]: o for o in json.loads((out / "objects.json").read_text())["objects"]}
    checked = 0
    for k in range(len(seq)):
        f = seq[k]
        name = seq.records[k].name
        inst = cv2.imread(str(out / "instance" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        noc = decode_noc(cv2.imread(str(out / "noc" / f"{name}.png"), cv2.IMREAD_UNCHANGED))
        v, u = np.nonzero((inst > 0) & (f.depth > 0))
        p_cam = backproject(u.astype(float), v.astype(float), f.depth[v, u].astype(float), f.K)
        for oid in np.unique(inst[v, u]):
            o = objects[int(oid)]
            m = inst[v, u] == oid
            R, t, e = np.array(o["rotation"]), np.array(o["translation"]), np.array(o["extent"])
            world = (noc[v[m], u[m]] * e) @ R.T + t
            cam = world @ invert(f.pose)[:3, :3].T + invert(f.pose)[:3, 3]
            err = np.linalg.norm(cam - p_cam[m], axis=1)
            # depth is stored in 1/5000 m steps; rays hit pixel corners (integer pixel coordinates)
            assert np.percentile(err, 99) < 1e-3, (oid, np.percentile(err, 99))
            checked += m.sum()
    assert checked > 1000


def test_depth_reprojects_consistently(clean_tum):
    out, _ = clean_tum
    seq = open_sequence(out)
    a, b = seq[0], seq[1]
    v, u = np.nonzero(b.depth > 0)
    p = backproject(u.astype(float), v.astype(float), b.depth[v, u].astype(float), b.K)
    T = invert(a.pose) @ b.pose
    q = p @ T[:3, :3].T + T[:3, 3]
    front = q[:, 2] > 0.1
    uu = np.floor(a.K[0, 0] * q[front, 0] / q[front, 2] + a.K[0, 2] + 0.5).astype(int)
    vv = np.floor(a.K[1, 1] * q[front, 1] / q[front, 2] + a.K[1, 2] + 0.5).astype(int)
    inside = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
    za = a.depth[vv[inside], uu[inside]]
    zq = q[front][inside, 2]
    close = np.abs(za - zq) < 0.02
    assert inside.sum() > 1000 and close.mean() > 0.8  # the rest: occlusion and pixel rounding at edges


def test_overlap_on_hand_built_cases():
    K = np.array([[100.0, 0, 49.5], [0, 100, 39.5], [0, 0, 1]])
    wall = np.full((80, 100), 2.0, np.float32)
    P = np.eye(4)
    assert overlap(wall, P, wall, P, K) == pytest.approx(1.0)
    behind = look_at(np.zeros(3), np.array([0, 0, -1.0]), up=np.array([0, -1.0, 0]))
    assert overlap(wall, P, wall, behind, K) == 0.0
    # shifted sideways by half the view width at 2 m: half of each view is shared
    shift = make_pose(np.eye(3), [1.0, 0, 0])  # view width at 2 m = 2 * 2 * 49.5 / 100 = 1.98 m
    o = overlap(wall, P, wall, shift, K)
    assert 0.45 < o < 0.55 and bin_of(o) == ">=30%"
    assert bin_of(0.05) == "<=10%" and bin_of(0.2) == "10-30%"


def test_scannet_layout_and_pairs(tmp_path):
    out = tmp_path / "scene"
    info = generate(
        SynthConfig(scene_seed=5, frames=8, fps=1.0, width=W, height=H, fx=130, fy=130, layout="scannet", pairs=2), out
    )
    seq = open_sequence(out)
    assert len(seq) == 8 and seq.dataset == "scannet"
    assert (out / "instance" / "0.png").is_file() and (out / "noc" / "7.png").is_file()
    lines = [l.split() for l in (out / "pairs.txt").read_text().splitlines() if not l.startswith("#")]
    assert len(lines) == info["pairs"] >= 2
    assert all(0 <= int(i) < int(j) < 8 and 0 < float(o) <= 1 for i, j, o in lines)


def test_deterministic(tmp_path):
    conf = SynthConfig(scene_seed=9, frames=2, width=W, height=H, fx=130, fy=130)
    generate(conf, tmp_path / "a")
    generate(conf, tmp_path / "b")
    for sub in ("rgb", "depth", "noc", "instance"):
        for fa in sorted((tmp_path / "a" / sub).iterdir()):
            assert fa.read_bytes() == (tmp_path / "b" / sub / fa.name).read_bytes()


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--frames", "-3"], "at least 1"),
        (["--layout", "x"], "unknown layout"),
        (["--fps", "0"], "positive"),
        (["--fps", "inf"], "--fps: must be a positive finite number"),
        (["--speed", "nan"], "--speed: must be a finite number >= 0, got nan"),
        (["--speed", "-1"], "--speed: must be a finite number >= 0"),
        (["--width", "100000", "--height", "100000"], "--width/--height: images must be at most 4096x4096"),
        (["--frames", "1000000000"], "--frames: at most 100000"),
        (["--scene-seed", "-5"], "--scene-seed: must be at least 0, got -5"),
    ],
)
def test_bad_arguments(tmp_path, args, msg):
    res = CliRunner().invoke(app, ["synth", str(tmp_path / "o"), *args])
    assert res.exit_code == 2 and msg in res.output, res.output
    assert not (tmp_path / "o").exists()  # refused before anything is written


def test_unwritable_output(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    res = CliRunner().invoke(app, ["synth", str(f / "o"), "--frames", "1"])
    assert res.exit_code == 2 and "is a file, not a folder" in res.output


def test_exposure_is_pulled_back_over_a_long_sequence():
    """A random walk of the gain (the generator before 2026-12-13) darkened a 1000-frame walk to a
    sixth of its brightness; auto-exposure's pull keeps it near 1."""
    from omslam.synth.sensor import SensorModel, exposure_gains

    steps = np.random.default_rng(7).normal(scale=SensorModel().exposure, size=1000)
    walk = exposure_gains(steps, 1.0)
    np.testing.assert_allclose(walk, np.exp(np.cumsum(steps)))
    assert walk.min() < 0.1
    pulled = exposure_gains(steps, SensorModel().exposure_memory)
    assert 0.6 < pulled.min() and pulled.max() < 1.6


def _floor_rect(o) -> np.ndarray:
    """World floor rectangle of an object from its 9-DoF pose (xmin, xmax, ymin, ymax)."""
    corners = np.array([[sx * o.extent[0] / 2, 0, sz * o.extent[2] / 2] for sx in (-1, 1) for sz in (-1, 1)])
    xy = o.to_world(corners)[:, :2]
    return np.array([xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()])


@pytest.mark.parametrize("seed", range(8))
def test_a_furnished_room_is_dense_lined_along_its_walls_and_leaves_the_walk_free(seed):
    room = make_room(seed, furniture="furnished")
    X, Y = room.size[:2]
    assert len(room.objects) >= 2 * len(make_room(seed).objects) or len(room.objects) >= 12
    rects = [_floor_rect(o) for o in room.objects]
    for k, (o, r) in enumerate(zip(room.objects, rects)):
        assert o.id == k + 1 and abs(o.translation[2] - o.extent[1] / 2) < 1e-9  # standing on the floor
        assert r[0] >= -X / 2 and r[1] <= X / 2 and r[2] >= -Y / 2 and r[3] <= Y / 2  # inside the room
        for other in rects[:k]:  # no two pieces in the same floor space
            apart_x = r[1] <= other[0] + 1e-6 or other[1] <= r[0] + 1e-6
            apart_y = r[3] <= other[2] + 1e-6 or other[3] <= r[2] + 1e-6
            assert apart_x or apart_y
        # nothing on the camera's walk (an ellipse at 0.22 of the room's size, synth.camera)
        xs, ys = np.meshgrid(np.linspace(r[0], r[1], 7), np.linspace(r[2], r[3], 7))
        assert ((xs / (0.22 * X)) ** 2 + (ys / (0.22 * Y)) ** 2 > 1.0).all()
    classes = [o.cls for o in room.objects]
    # Chairs stand at tables and face them: the table's centre is in front of each chair.
    for o in room.objects:
        if o.cls == "chair":
            front = o.rotation @ np.array([0, 0, 1.0])
            tables = [t for t in room.objects if t.cls == "table"]
            assert tables and any(
                np.dot(front[:2], (t.translation - o.translation)[:2]) > 0
                and np.linalg.norm((t.translation - o.translation)[:2]) < 1.2
                for t in tables
            )
    assert len(set(classes)) >= 3


def test_furniture_is_a_synth_option_named_on_error(tmp_path):
    res = CliRunner().invoke(app, ["synth", str(tmp_path / "r"), "--furniture", "dense", "--frames", "2"])
    assert res.exit_code == 2 and "--furniture: unknown furniture 'dense'" in res.output, res.output
    assert not (tmp_path / "r").exists()


def test_a_new_rendering_replaces_an_earlier_one_whole_and_nothing_else(tmp_path):
    """A second rendering into the same folder with fewer frames left the first one's last frames
    beside its own (read as one 5-frame sequence, two rooms' poses); one into a capture's folder
    overwrote its rgb.txt and groundtruth.txt."""
    out = tmp_path / "room"
    small = dict(width=W, height=H, fx=130, fy=130, layout="scannet")
    generate(SynthConfig(scene_seed=1, frames=5, **small), out)
    generate(SynthConfig(scene_seed=2, frames=3, **small), out)
    assert len(open_sequence(out)) == 3 and sorted(p.name for p in (out / "pose").iterdir()) == [
        "0.txt",
        "1.txt",
        "2.txt",
    ]
    assert json.loads((out / "synth.json").read_text())["config"]["scene_seed"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["room"]  # no temporary folder left beside it

    capture = tmp_path / "fr3_capture"
    shutil.copytree(FR3, capture)
    before = {p: p.read_bytes() for p in capture.rglob("*") if p.is_file()}
    res = CliRunner().invoke(app, ["synth", str(capture), "--frames", "1", "--width", "64", "--height", "48"])
    assert res.exit_code == 2 and "not an omslam synth rendering (depth, depth.txt, groundtruth.txt, ...)" in res.output
    assert {p: p.read_bytes() for p in capture.rglob("*") if p.is_file()} == before
    (out / "notes.txt").write_text("mine")
    res = CliRunner().invoke(app, ["synth", str(out), "--frames", "1", "--width", "64", "--height", "48"])
    assert res.exit_code == 2 and "with other files in it, which a new one would delete (notes.txt)" in res.output
    assert (out / "notes.txt").read_text() == "mine" and len(open_sequence(out)) == 3


def test_a_rendering_that_fails_leaves_the_earlier_one_as_it_was(tmp_path, monkeypatch):
    import omslam.synth.generate as gen

    out = tmp_path / "room"
    conf = SynthConfig(scene_seed=1, frames=2, width=W, height=H, fx=130, fy=130)
    generate(conf, out)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    real, written = gen._write_png, []

    def fails_on_the_fifth(path, img):
        written.append(path)
        if len(written) == 5:
            raise KeyboardInterrupt  # killed in the middle of the second frame
        real(path, img)

    monkeypatch.setattr(gen, "_write_png", fails_on_the_fifth)
    with pytest.raises(KeyboardInterrupt):
        generate(SynthConfig(scene_seed=2, frames=4, width=W, height=H, fx=130, fy=130), out)
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["room"]
