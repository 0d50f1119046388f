"""Readers for captures without a dataset's index (Open3D recorder, 7-Scenes, a generic folder),
``omslam info``, and a run on an Open3D-recorder folder against the same room in the TUM layout."""

from __future__ import annotations

import dataclasses
import json
import shutil

import cv2
import numpy as np
import pytest
from conftest import FR1, FR3, made_once
from typer.testing import CliRunner

from omslam.cli import app
from omslam.data import open_sequence
from omslam.data.inspect import describe, stamp_warnings
from omslam.errors import OmslamError
from omslam.synth.generate import SynthConfig, generate

runner = CliRunner()
SMALL = dict(scene_seed=1, frames=4, fps=2.0, width=160, height=120, fx=131.25, fy=131.25)
# What each layout needs from the user beyond its files (data/README.md).
NEEDS = {"7scenes": {"fps": 2.0}, "folder": {"depth_scale": 1000.0, "fps": 2.0}}


@pytest.fixture(scope="session")
def layouts(tmp_path_factory):
    def make(root):
        for layout in ("tum", "scannet", "open3d", "7scenes", "folder"):
            generate(SynthConfig(**SMALL, layout=layout), root / layout)

    return made_once(tmp_path_factory, "layouts", make)


@pytest.mark.parametrize("layout", ["open3d", "7scenes", "folder"])
def test_each_reader_round_trips_frames_intrinsics_depth_and_poses(layouts, layout):
    conf = SynthConfig(**SMALL)
    ref = open_sequence(layouts / "tum")  # depth in 1/5000 m; these layouts store millimetres
    kw = dict(NEEDS.get(layout, {}))
    if layout == "7scenes":
        kw["K"] = conf.K  # 7-Scenes has no intrinsics file: its reader assumes the dataset's camera
    seq = open_sequence(layouts / layout, **kw)
    assert seq.source.layout == layout and len(seq) == len(ref) == SMALL["frames"]
    np.testing.assert_allclose(seq.K, conf.K)
    np.testing.assert_allclose(seq.timestamps, ref.timestamps)
    for a, b in zip(seq, ref):
        assert np.array_equal(a.color, b.color)
        assert np.array_equal(a.depth > 0, b.depth > 0)  # holes are holes (65535 in 7-Scenes)
        assert np.abs(a.depth - b.depth).max() <= 0.00061  # metres: half a millimetre plus half of 1/5000 m
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-5)  # groundtruth.txt holds 6-7 digits


def test_bad_layouts_give_one_line_errors(layouts, tmp_path):
    o3d = tmp_path / "o3d"
    shutil.copytree(layouts / "open3d", o3d)
    (o3d / "camera_intrinsic.json").write_text('{"width": 160}')
    folder = tmp_path / "folder"
    shutil.copytree(layouts / "folder", folder)
    for p in (folder / "depth").iterdir():
        p.rename(p.with_name("d" + p.name.replace("0", "x")))  # no number, no matching name
    bare = tmp_path / "bare"  # a user's own capture: neither the camera nor the depth unit known
    shutil.copytree(layouts / "folder", bare)
    (bare / "intrinsics.txt").unlink()
    cases = [
        (["info", str(o3d)], "camera_intrinsic.json: not an Open3D camera intrinsic JSON"),
        (["info", str(layouts / "folder")], "unknown depth unit: pass --depth-scale"),
        (
            ["info", str(bare)],
            "unknown camera (no intrinsics.txt here) and depth unit: pass --intrinsics fx,fy,cx,cy and",
        ),
        (["info", str(folder), "--depth-scale", "0.001"], "no colour image has a depth partner"),
        (["info", str(layouts / "folder"), "--depth-scale", "1000"], "looks like units per metre: pass 0.001"),
        (["info", str(FR1), "--fps", "10"], "--fps is for layouts without timestamps"),
        (["info", str(layouts / "open3d"), "--poses", str(tmp_path / "nope.txt")], "nope.txt: poses file is missing"),
        (["info", str(tmp_path)], "not a sequence folder"),
        # a mistyped file name was answered "intrinsics must be numbers"
        (["info", str(bare), "--intrinsics", str(tmp_path / "cam.txt")], "cam.txt: intrinsics file is missing"),
        (
            ["info", str(bare), "--intrinsics", "500,500,80"],
            "--intrinsics: intrinsics need 4, 9 or 16 numbers, found 3",
        ),
    ]
    for argv, message in cases:
        res = runner.invoke(app, argv)
        assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output, (argv, res.output)


@pytest.mark.parametrize("data, camera, fx", [(FR1, 1, 517.3), (FR3, 3, 535.4)])
def test_info_figures_on_the_shipped_sequences(data, camera, fx):
    res = runner.invoke(app, ["info", str(data), "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    depths = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) / 5000.0 for p in sorted((data / "depth").glob("*.png"))]
    n = len(depths)
    picked = np.unique(np.linspace(0, n - 1, min(8, n)).round().astype(int))
    valid = np.concatenate([depths[k][depths[k] > 0] for k in picked])
    assert info["layout"] == "tum" and info["frames"] == n and info["groundtruth_frames"] == n
    assert info["color_size"] == [640, 480] and info["intrinsics"]["fx"] == fx
    assert f"freiburg{camera}" in info["intrinsics_from"] and info["depth_units_per_metre"] == 5000.0
    stamps = open_sequence(data).timestamps
    assert info["frame_rate_hz"] == pytest.approx((n - 1) / (stamps[-1] - stamps[0]))
    assert info["depth_percentiles_m"]["p50"] == pytest.approx(np.median(valid), abs=1e-4)
    assert info["valid_depth_share"] == pytest.approx(valid.size / sum(depths[k].size for k in picked), abs=1e-4)
    assert info["warnings"] == []


@pytest.mark.parametrize("layout", ["tum", "scannet", "open3d", "7scenes", "folder"])
def test_info_on_every_synth_layout(layouts, layout):
    args = {"7scenes": ["--fps", "2"], "folder": ["--depth-scale", "0.001", "--fps", "2"]}.get(layout, [])
    res = runner.invoke(app, ["info", str(layouts / layout), "--json", *args])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    truth = open_sequence(layouts / "tum")
    valid = np.concatenate([f.depth[f.depth > 0] for f in truth])
    assert info["layout"] == layout and info["frames"] == 4 and info["groundtruth_frames"] == 4
    assert info["color_size"] == info["depth_size"] == [160, 120]
    assert info["depth_percentiles_m"]["p50"] == pytest.approx(np.median(valid), abs=0.002)
    if layout == "scannet":  # frame numbers at ScanNet's 30 Hz: the synth's 2 Hz is not in the files
        assert info["frame_rate_hz"] == pytest.approx(30.0)
    else:
        assert info["frame_rate_hz"] == pytest.approx(2.0)
    assert info["warnings"] == []


def test_info_warns_about_a_wrong_depth_scale_a_size_mismatch_and_lost_frames(tmp_path):
    wrong = tmp_path / "cm"  # a TUM folder whose depth was written in centimetres, not 1/5000 m
    generate(SynthConfig(**{**SMALL, "frames": 3}, depth_units=100.0), wrong)
    res = runner.invoke(app, ["info", str(wrong)])
    assert res.exit_code == 0 and "the depth scale is probably wrong" in res.output, res.output
    assert "depth scale is probably wrong" in runner.invoke(app, ["info", str(FR1), "--depth-scale", "1"]).output
    # colour at twice the depth size, no colour intrinsics; one depth image lost
    folder = tmp_path / "folder"
    generate(SynthConfig(**{**SMALL, "frames": 3}, layout="folder"), folder)
    for p in (folder / "rgb").iterdir():
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), cv2.resize(img, (320, 240)))
    (folder / "depth" / "000002.png").unlink()
    res = runner.invoke(app, ["info", str(folder), "--depth-scale", "0.001", "--fps", "2"])
    assert "colour is 320x240 but depth is 160x120" in res.output, res.output
    assert "1 colour images have no depth partner" in res.output
    seq = open_sequence(folder, depth_scale=1000.0, fps=2.0)
    assert seq[0].color.shape == (120, 160, 3)  # colour resized to the depth size, as for ScanNet
    assert "frame rate assumed 30 Hz" in " ".join(describe(open_sequence(folder, depth_scale=1000.0)).warnings)
    assert stamp_warnings(np.array([0.0, 1.0, 1.0, 0.5])) == [
        "timestamps go backwards 1 times (frames are used in file order)",
        "1 duplicate timestamps",
    ]
    # a dropped depth frame (all zero): hidden in the share over all sampled frames
    cv2.imwrite(str(folder / "depth" / "000001.png"), np.zeros((120, 160), np.uint16))
    res = runner.invoke(app, ["info", str(folder), "--depth-scale", "0.001", "--fps", "2"])
    assert "1 of 2 sampled frames have (almost) no depth reading: 000001" in res.output, res.output


def test_a_run_on_an_open3d_recorder_folder_equals_the_same_room_in_tum_layout(tmp_path):
    room = dict(scene_seed=2, frames=5, fps=3.0, width=320, height=240, fx=262.5, fy=262.5)
    generate(SynthConfig(**room), tmp_path / "tum")
    # The recorder's config.json states the depth unit: written as TUM's 1/5000 m, the depth is the same.
    generate(SynthConfig(**room, layout="open3d", depth_units=5000.0), tmp_path / "open3d")
    # Without the refinement: what the reader gives the run is the subject.
    args = ["--matcher", "sift", "--stride", "1", "--no-mesh", "--no-refine", "--preset", "tum"]
    for layout in ("tum", "open3d"):
        res = runner.invoke(app, ["run", str(tmp_path / layout), "--out", str(tmp_path / f"run-{layout}"), *args])
        assert res.exit_code == 0, res.output
    tum, o3d = ((tmp_path / f"run-{x}" / "trajectory.txt").read_text() for x in ("tum", "open3d"))
    assert tum == o3d and len(tum.splitlines()) >= 5
    report = json.loads((tmp_path / "run-open3d" / "report.json").read_text())
    assert report["evaluation"]["ate_m"]["rmse"] < 0.02


def test_run_warns_before_a_long_run(tmp_path):
    wrong = tmp_path / "cm"
    generate(SynthConfig(**{**SMALL, "frames": 3}, depth_units=100.0), wrong)
    res = runner.invoke(app, ["run", str(wrong), "--out", str(tmp_path / "r"), "--matcher", "sift", "--no-mesh"])
    assert "the depth scale is probably wrong" in res.output


def test_run_warns_when_the_stride_puts_keyframes_seconds_apart(tmp_path):
    """A capture at 0.5 Hz and stride 2: keyframes 4 s apart get a warning naming the stride nearest
    to one a second (the default stride 30 on a 1.5 Hz capture left 2 keyframes 20 s apart and
    a run that registered one of them, without a word). The run still goes ahead; at stride 1 there
    is nothing smaller to suggest, and keyframes a second apart get no warning."""
    from omslam.config import preset
    from omslam.pipeline.run import keyframe_spacing_warning

    sparse = tmp_path / "sparse"
    generate(SynthConfig(**{**SMALL, "frames": 3, "fps": 0.5}), sparse)
    args = ["run", str(sparse), "--stride", "2", "--matcher", "sift", "--no-mesh", "--no-refine"]
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    assert "keyframes are 4 s apart (stride 2 of frames 2 s apart)" in res.output
    assert "stride 1 keeps one every 2 s" in res.output
    conf = preset("tum")
    # fr1_desk9 retimed: frames 0.5 s apart with three 3.5 s gaps, so stride 2's keyframes are 4 s
    # apart, and stride 2 is already the one nearest to a second: nothing smaller to suggest.
    desk = open_sequence(FR1)
    stamps = [0, 0.5, 1, 1.5, 5, 5.5, 9, 9.5, 13]
    gaps = dataclasses.replace(
        desk, records=[dataclasses.replace(r, timestamp=t) for r, t in zip(desk.records, stamps)]
    )
    for seq, stride in ((open_sequence(sparse), 1), (desk, 30), (desk, 2), (gaps, 2)):
        conf.stride = stride
        assert keyframe_spacing_warning(seq, conf) is None, (seq.root, stride)
    conf.stride = 4  # keyframes 5 and 8 s apart: stride 2 comes nearer to a second
    assert "stride 2 keeps one every 1 s" in keyframe_spacing_warning(gaps, conf)


def test_open_sequence_refuses_depth_scale_for_scannet(layouts):
    with pytest.raises(OmslamError, match="does not apply"):
        open_sequence(layouts / "scannet", depth_scale=1000.0)
