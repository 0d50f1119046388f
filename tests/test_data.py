import shutil
import struct

import cv2
import numpy as np
import pytest
from conftest import FR1, FR3
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from omslam.data import open_sequence
from omslam.data.intrinsics import tum_camera_from_name
from omslam.data.scannet import read_sens_index, write_sens
from omslam.errors import OmslamError


def test_fr1_desk9():
    s = open_sequence(FR1)
    assert len(s) == 9
    np.testing.assert_allclose(s.K[[0, 1, 0, 1], [0, 1, 2, 2]], [517.3, 516.5, 318.6, 255.3])
    assert s.records[0].timestamp == pytest.approx(1305031453.359684)
    assert all(r.pose is not None for r in s.records)
    f = s[0]
    assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
    assert f.depth.dtype == np.float32 and 0.3 < np.median(f.depth[f.depth > 0]) < 5
    # ground truth 1305031453.3596 is the nearest stamp: tx ty tz = 1.3112 0.8507 1.5186
    np.testing.assert_allclose(f.pose[:3, 3], [1.3112, 0.8507, 1.5186], atol=1e-4)


def test_fr3_cabinet():
    s = open_sequence(FR3)
    assert len(s) == 6
    np.testing.assert_allclose(s.K[[0, 1, 0, 1], [0, 1, 2, 2]], [535.4, 539.2, 320.1, 247.6])
    assert all(r.pose is not None for r in s.records)


def test_subsample():
    s = open_sequence(FR1)
    sub = s.subsample(stride=3, start=1)
    assert [r.index for r in sub.records] == [1, 4, 7]
    assert len(s.subsample(max_frames=2)) == 2
    assert [r.index for r in s.subsample(stride=2, end=5).records] == [0, 2, 4]


@pytest.mark.parametrize(
    "name, cam",
    [("fr1_desk", 1), ("rgbd_dataset_freiburg2_xyz", 2), ("fr3_cabinet58", 3), ("office", None), ("fr12", None)],
)
def test_camera_from_name(name, cam):
    assert tum_camera_from_name(name) == cam


def copy_tum(tmp_path, name="myseq"):
    dst = tmp_path / name
    shutil.copytree(FR1, dst)
    return dst


def test_unknown_camera_is_an_error_not_a_guess(tmp_path):
    d = copy_tum(tmp_path)
    with pytest.raises(OmslamError, match="unknown camera"):
        open_sequence(d)
    (d / "intrinsics.txt").write_text("500 500 320 240\n")
    assert open_sequence(d).K[0, 0] == 500


def test_missing_folder_and_rgb_txt(tmp_path):
    with pytest.raises(OmslamError, match="does not exist"):
        open_sequence(tmp_path / "nope")
    d = copy_tum(tmp_path, "fr1_x")
    (d / "rgb.txt").unlink()
    with pytest.raises(OmslamError, match="not a sequence folder"):
        open_sequence(d)


def test_bad_images(tmp_path):
    d = copy_tum(tmp_path, "fr1_x")
    s = open_sequence(d)
    first_rgb = sorted((d / "rgb").glob("*.png"))[0]
    first_rgb.write_bytes(b"not a png")
    with pytest.raises(OmslamError, match="cannot decode"):
        s[0]
    depth = sorted((d / "depth").glob("*.png"))
    cv2.imwrite(str(depth[1]), np.zeros((480, 640), np.uint8))
    with pytest.raises(OmslamError, match="16-bit"):
        s[1]
    cv2.imwrite(str(depth[2]), np.zeros((240, 320), np.uint16))
    with pytest.raises(OmslamError, match="640x480 but depth is 320x240"):
        s[2]


def make_frames(n=3, h=48, w=64, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    colors = [
        np.stack([xx * 255 // w, yy * 255 // h, np.full_like(xx, 40 * k + 20)], -1).astype(np.uint8) for k in range(n)
    ]
    depths = [rng.integers(0, 4000, (h, w), dtype=np.uint16) for _ in range(n)]
    poses = [np.eye(4) for _ in range(n)]
    for k, P in enumerate(poses):
        P[:3, 3] = [k * 0.1, 0, 0]
    return colors, depths, poses


def test_sens_roundtrip(tmp_path):
    colors, depths, poses = make_frames()
    poses[1] = np.full((4, 4), -np.inf)
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    path = tmp_path / "scene0000_00.sens"
    write_sens(path, colors, depths, poses, K, stamps_us=[1000000, 1033333, 1066666])
    s = open_sequence(path)
    assert len(s) == 3 and s.dataset == "scannet"
    np.testing.assert_allclose(s.K, K)
    f0 = s[0]
    np.testing.assert_array_equal(f0.depth, depths[0].astype(np.float32) / 1000)  # zlib is lossless
    assert np.abs(f0.color.astype(int) - colors[0]).mean() < 3  # JPEG
    assert s.records[1].pose is None  # -inf pose marked invalid
    np.testing.assert_allclose(s.records[2].pose[:3, 3], [0.2, 0, 0], atol=1e-6)
    assert s.records[1].timestamp == pytest.approx(1.033333)
    assert open_sequence(tmp_path).name == "scene0000_00"  # a folder holding one .sens


def test_sens_truncated_and_corrupt(tmp_path):
    colors, depths, poses = make_frames()
    K = np.eye(3)
    path = tmp_path / "s.sens"
    write_sens(path, colors, depths, poses, K)
    data = path.read_bytes()
    (tmp_path / "t.sens").write_bytes(data[: len(data) - 10])
    with pytest.raises(OmslamError, match="truncated"):
        read_sens_index(tmp_path / "t.sens")
    bad = bytearray(data)
    n_off = 12 + len(b"omslam") + 256 + 8 + 16 + 4
    bad[n_off : n_off + 8] = struct.pack("<Q", 10**15)  # absurd frame count: refused before allocating
    (tmp_path / "c.sens").write_bytes(bytes(bad))
    with pytest.raises(OmslamError, match="cannot hold"):
        read_sens_index(tmp_path / "c.sens")
    (tmp_path / "v.sens").write_bytes(b"\x05\x00\x00\x00" + data[4:])
    with pytest.raises(OmslamError, match="version"):
        read_sens_index(tmp_path / "v.sens")


@pytest.fixture(scope="session")
def sens_bytes(tmp_path_factory):
    colors, depths, poses = make_frames(n=2, h=8, w=8)
    p = tmp_path_factory.mktemp("s") / "f.sens"
    write_sens(p, colors, depths, poses, np.eye(3))
    return p.read_bytes()


# derandomize: the same examples on every run, so that a failure in CI is one a checkout reproduces
@settings(
    max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_sens_fuzz(sens_bytes, tmp_path, data):
    """Random corruption either parses (and decodes or fails cleanly) or raises OmslamError."""
    buf = bytearray(sens_bytes)
    for _ in range(data.draw(st.integers(1, 6))):
        pos = data.draw(st.integers(0, len(buf) - 1))
        buf[pos] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    p = tmp_path / "fuzz.sens"
    p.write_bytes(bytes(buf[:cut]))
    try:
        s = open_sequence(p)
        for i in range(len(s)):
            s[i]
    except OmslamError:
        pass


def test_scannet_export(tmp_path):
    colors, depths, poses = make_frames(n=2, h=48, w=64)
    root = tmp_path / "scene0001_00"
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    for k in range(2):
        big = cv2.resize(colors[k], (130, 97))
        cv2.imwrite(str(root / "color" / f"{k}.jpg"), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"{k}.png"), depths[k])
        np.savetxt(root / "pose" / f"{k}.txt", poses[k] if k == 0 else np.full((4, 4), -np.inf))
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", np.diag([50.0, 50, 1, 1]))
    s = open_sequence(root)
    assert len(s) == 2 and s.records[1].pose is None and s.records[0].pose is not None
    f = s[0]
    assert f.color.shape == (48, 64, 3)  # colour resized to depth resolution
    np.testing.assert_array_equal(f.depth, depths[0] / np.float32(1000))
    assert s.records[1].timestamp == pytest.approx(1 / 30)


@pytest.mark.parametrize("fx", [0.0, float("nan")])
def test_sens_header_intrinsics_are_checked(tmp_path, fx):
    colors, depths, poses = make_frames()
    path = tmp_path / "s.sens"
    write_sens(path, colors, depths, poses, np.array([[fx, 0, 32], [0, 50, 24], [0, 0, 1]]))
    with pytest.raises(OmslamError, match="header's depth intrinsics.*positive focal lengths"):
        open_sequence(path)
