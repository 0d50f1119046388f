"""RealSense .bag recordings: the fixture was written by librealsense itself (pyrealsense2 2.56's
software device and recorder, tests/fixtures/make_realsense_bag.py) from a rendered room, with
depth and colour as separate cameras; its .npz holds what was rendered."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from omslam.cli import app
from omslam.data import open_sequence
from omslam.data.rsbag import brown_conrady, distort, read_bag_index

BAG = Path(__file__).parent / "fixtures" / "realsense" / "room.bag"
runner = CliRunner()


@pytest.fixture(scope="session")
def truth():
    return dict(np.load(BAG.with_suffix(".npz")))


def test_a_bag_reads_back_every_frame_with_its_depth_intrinsics_and_stamps(truth):
    seq = open_sequence(BAG)
    n = len(truth["stamps"])
    assert seq.source.layout == "realsense" and len(seq) == n  # the first frame too
    assert seq.source.color_size == (224, 168) and seq.source.depth_size == (160, 120)
    np.testing.assert_allclose(seq.K, truth["K_depth"], atol=1e-4)  # camera_info holds float32
    np.testing.assert_allclose(seq.timestamps, truth["stamps"], atol=1e-6)
    assert seq.depth_scale == pytest.approx(1 / float(truth["depth_unit"]))
    again = open_sequence(BAG)
    for k, frame in enumerate(seq):
        expected = truth["depth_raw"][k] * float(truth["depth_unit"])
        assert frame.depth.shape == frame.color.shape[:2] == (120, 160)
        seen = frame.color.sum(-1) > 0  # depth outside the colour camera's view is dropped
        assert seen.mean() > 0.85 and not frame.depth[~seen].any()
        assert np.abs(frame.depth - expected)[seen].max() < 1e-5  # metres, the recorded units exactly
        repeat = again[k]  # a second read gives the same frame, not a real-time playback's
        assert np.array_equal(repeat.color, frame.color) and np.array_equal(repeat.depth, frame.depth)


def test_colour_is_registered_into_the_depth_camera(truth):
    seq = open_sequence(BAG)
    bag = read_bag_index(BAG)
    R = bag.color.R @ bag.depth.R.T
    np.testing.assert_allclose(R, truth["depth_to_color"][:3, :3], atol=1e-6)
    for k, frame in enumerate(seq):
        rendered = truth["color_from_depth_camera"][k].astype(int)
        covered = frame.color.sum(-1) > 0  # depth pixels the colour camera does not see stay black
        assert covered.mean() > 0.85
        registered = np.abs(frame.color.astype(int) - rendered).mean(-1)[covered]
        # What a reader ignoring the cameras' offset and focal lengths would give: colour resized.
        naive = _resized_colour(k, bag)
        ignored = np.abs(naive.astype(int) - rendered).mean(-1)[covered]
        assert np.median(registered) < 1.0 and registered.mean() < 6.0, (k, registered.mean())
        assert ignored.mean() > 1.5 * registered.mean(), (k, ignored.mean(), registered.mean())


def _resized_colour(k: int, bag) -> np.ndarray:
    from omslam.data.rsbag import BagFrames, decode_color, pair_by_stamp

    _, colour_msg = pair_by_stamp(bag.depth_images, bag.color_images, 0.02)[k]
    colour = decode_color(BagFrames(BAG).raw(colour_msg), "colour")
    return cv2.resize(colour, (160, 120), interpolation=cv2.INTER_AREA)


def test_info_on_a_bag_and_poses_matched_by_stamp(truth):
    res = runner.invoke(app, ["info", str(BAG), "--json", "--poses", str(BAG.with_suffix(".gt.txt"))])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    assert info["layout"] == "realsense" and info["frames"] == len(truth["stamps"])
    assert info["frame_rate_hz"] == pytest.approx(2.0) and info["depth_units_per_metre"] == pytest.approx(4000.0)
    assert info["groundtruth_frames"] == len(truth["stamps"]) and info["warnings"] == []
    seq = open_sequence(BAG, poses=BAG.with_suffix(".gt.txt"))
    for frame, pose in zip(seq, truth["poses"]):
        np.testing.assert_allclose(frame.pose, pose, atol=1e-5)


def test_bad_bags_give_one_line_errors(tmp_path):
    truncated = tmp_path / "truncated.bag"
    truncated.write_bytes(BAG.read_bytes()[:5000])
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"not a bag at all\n" * 10)
    cases = [
        (["info", str(truncated)], "truncated.bag: "),
        (["info", str(garbage)], "garbage.bag: not a readable ROS 1 bag"),
        (["info", str(_without_colour(tmp_path))], "no colour stream in the bag"),
        (["info", str(BAG), "--fps", "5"], "--fps is for layouts without timestamps"),
        (["info", str(_touch(tmp_path / "rs2.db3"))], "rs2.db3: a ROS 2 recording (.db3"),
    ]
    for argv, message in cases:
        res = runner.invoke(app, argv)
        assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output, (argv, res.output)


def _touch(path: Path) -> Path:
    path.write_bytes(b"SQLite format 3\x00")
    return path


def _without_colour(tmp_path: Path) -> Path:
    """The fixture re-written by rosbags without its colour topics."""
    from rosbags.rosbag1 import Reader, Writer

    out = tmp_path / "depth_only.bag"
    with Reader(BAG) as reader, Writer(out) as writer:
        kept = {}
        for c in reader.connections:
            if "Color_0" not in c.topic:
                kept[c.id] = writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
        for c, t, raw in reader.messages([c for c in reader.connections if c.id in kept]):
            writer.write(kept[c.id], t, raw)
    return out


def test_lens_models_match_opencv_and_invert():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-0.5, 0.5, (2, 200))
    k = np.array([0.12, -0.05, 0.001, -0.002, 0.01])  # k1 k2 p1 p2 k3
    xd, yd = distort(x, y, "brown_conrady", k)
    projected, _ = cv2.projectPoints(np.stack([x, y, np.ones_like(x)], 1), np.zeros(3), np.zeros(3), np.eye(3), k)
    np.testing.assert_allclose(np.stack([xd, yd], 1), projected[:, 0], atol=1e-9)
    xi, yi = distort(x, y, "inverse_brown_conrady", k)  # the pixel whose deprojection gives (x, y)
    xr, yr = brown_conrady(xi, yi, k)
    np.testing.assert_allclose(np.stack([xr, yr]), np.stack([x, y]), atol=1e-9)
    assert np.abs(xi - x).max() > 1e-3  # the model did move the points
