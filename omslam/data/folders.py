"""Captures without a dataset's index files: Open3D's recorder folder, 7-Scenes, a generic folder.

Each pairs colour and depth images by frame number (or by name), resizes colour to the depth size
where they differ (the intrinsics are the depth camera's, as for ScanNet), and takes timestamps as
``frame / fps`` because these layouts store none. Layouts and options: data/README.md.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import OmslamError
from ..trajectory import read_tum
from .frame import FrameRecord, Sequence, Source
from .images import image_size, read_color, read_depth
from .intrinsics import check_intrinsics, matrix, read_intrinsics_file

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
COLOR_DIRS = ("color", "rgb", "image", "images")
DEFAULT_FPS = 30.0
MAX_GT_DIFF = 0.02  # seconds, as for TUM ground truth
# 7-Scenes (Shotton et al. 2013): the dataset's stated depth camera, 16-bit millimetres, 65535 = none.
SEVEN_SCENES_K = (585.0, 585.0, 320.0, 240.0)
SEVEN_SCENES_INVALID = 65535
OPEN3D_INTRINSICS = ("camera_intrinsic.json", "intrinsic.json")


def _number(path: Path) -> int | None:
    m = re.search(r"(\d+)(?!.*\d)", path.name.split(".")[0])
    return int(m.group(1)) if m else None


def pair_images(colors: list[Path], depths: list[Path], where: Path) -> tuple[list[tuple[Path, Path]], int, int]:
    """Colour and depth files paired by frame number when every name holds a distinct one, else by
    identical stem; returns (pairs in frame order, colour without depth, depth without colour)."""

    def keyed(files: list[Path]) -> dict | None:
        numbers = [_number(p) for p in files]
        if None in numbers or len(set(numbers)) != len(numbers):
            return None
        return dict(zip(numbers, files))

    by_c, by_d = keyed(colors), keyed(depths)
    if by_c is None or by_d is None:
        by_c, by_d = {p.name.split(".")[0]: p for p in colors}, {p.name.split(".")[0]: p for p in depths}
    common = sorted(set(by_c) & set(by_d))
    if not common:
        raise OmslamError(where, "no colour image has a depth partner (paired by frame number or by name)")
    return [(by_c[k], by_d[k]) for k in common], len(by_c) - len(common), len(by_d) - len(common)


def _images(folder: Path, pattern: str = "*") -> list[Path]:
    return sorted(p for p in folder.glob(pattern) if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def read_open3d_intrinsics(path: Path) -> tuple[np.ndarray, tuple[int, int]]:
    """Open3D's PinholeCameraIntrinsic JSON: width, height, intrinsic_matrix (9 numbers, column-major)."""
    try:
        doc = json.loads(path.read_text())
        m = np.asarray(doc["intrinsic_matrix"], dtype=float).reshape(3, 3).T  # stored column-major
        size = (int(doc["width"]), int(doc["height"]))
    except (OSError, ValueError, KeyError, TypeError):
        raise OmslamError(
            path, "not an Open3D camera intrinsic JSON (expected width, height and a 9-number intrinsic_matrix)"
        ) from None
    return check_intrinsics(m, path), size


def _positive(value, what: str, where: Path | str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise OmslamError(where, f"{what} {value!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise OmslamError(where, f"{what} must be a positive number, got {value!r}")
    return v


def _per_frame_poses(files: Iterable[tuple[int, Path]]) -> dict[int, np.ndarray]:
    poses = {}
    for n, path in files:
        try:
            P = np.loadtxt(path).reshape(4, 4)
        except ValueError:
            raise OmslamError(path, "pose must be a 4x4 matrix of numbers") from None
        if np.all(np.isfinite(P)):
            poses[n] = P
    return poses


def stamped_poses(path: Path, stamps: list[float]) -> list[np.ndarray | None]:
    gt = read_tum(path)
    poses = gt.poses()
    out: list[np.ndarray | None] = []
    for t in stamps:
        k = int(np.abs(gt.stamps - t).argmin())
        out.append(poses[k] if abs(gt.stamps[k] - t) < MAX_GT_DIFF else None)
    return out


def _sequence(
    root: Path,
    layout: str,
    pairs: list[tuple[Path, Path]],
    K: np.ndarray,
    scale: float,
    fps: float,
    poses: list[np.ndarray | None],
    source: Source,
    gt_path: Path | None,
    invalid_depth: int | None = None,
) -> Sequence:
    names = [c.name.split(".")[0] for c, _ in pairs]
    records = [FrameRecord(k, k / fps, names[k], poses[k]) for k in range(len(pairs))]

    def load(rec: FrameRecord):
        color_path, depth_path = pairs[rec.index]
        depth = read_depth(depth_path, scale, invalid=invalid_depth)
        return read_color(color_path, size=(depth.shape[1], depth.shape[0])), depth

    source = replace(
        source,
        color_size=image_size(pairs[0][0]),
        depth_size=image_size(pairs[0][1]),
        fps=fps,
        poses_file=str(gt_path) if gt_path is not None and gt_path.is_file() else None,
    )
    gt = None if gt_path is None else str(gt_path)
    return Sequence(
        root.resolve().name, str(root), K, records, load, layout, scale, gt, source, lambda rec: pairs[rec.index]
    )


def _fps(fps: float | None, config: dict, where: Path) -> tuple[float, str]:
    if fps is not None:
        return fps, "--fps"
    if "fps" in config:
        return _positive(config["fps"], "fps", where), f"{where} (fps)"
    return DEFAULT_FPS, f"assumed {DEFAULT_FPS:g} Hz (the layout stores no timestamps; pass --fps)"


def _poses(root: Path, pairs: list[tuple[Path, Path]], stamps: list[float], poses_file: Path | None):
    """Ground truth: a TUM file (``--poses`` or groundtruth.txt, matched by stamp), else pose/<N>.txt."""
    path = poses_file or (root / "groundtruth.txt" if (root / "groundtruth.txt").is_file() else None)
    if path is not None:
        return stamped_poses(path, stamps), path
    if (root / "pose").is_dir():
        files = [(k, root / "pose" / f"{c.name.split('.')[0]}.txt") for k, (c, _) in enumerate(pairs)]
        found = _per_frame_poses((k, p) for k, p in files if p.is_file())
        if found:
            return [found.get(k) for k in range(len(pairs))], root / "pose"
    return [None] * len(pairs), None


def open_open3d_folder(
    root: Path,
    K: np.ndarray | None = None,
    depth_scale: float | None = None,
    fps: float | None = None,
    poses_file: Path | None = None,
) -> Sequence:
    """Open3D's reconstruction-system / RealSense recorder folder: color/, depth/,
    camera_intrinsic.json, optional config.json (depth_scale in units per metre, fps)."""
    config_path = root / "config.json"
    config: dict = {}
    if config_path.is_file():
        try:
            config = json.loads(config_path.read_text())
        except ValueError:
            raise OmslamError(config_path, "not valid JSON") from None
        if not isinstance(config, dict):
            raise OmslamError(config_path, "expected a JSON object")
    intrinsics_path = next((root / n for n in OPEN3D_INTRINSICS if (root / n).is_file()), None)
    if K is not None:
        k_from = "--intrinsics"
    elif intrinsics_path is not None:
        K, _ = read_open3d_intrinsics(intrinsics_path)
        k_from = str(intrinsics_path)
    else:
        raise OmslamError(root, "no camera_intrinsic.json; pass --intrinsics fx,fy,cx,cy")
    if depth_scale is not None:
        scale, s_from = depth_scale, "--depth-scale"
    elif "depth_scale" in config:
        scale, s_from = _positive(config["depth_scale"], "depth_scale", config_path), f"{config_path} (depth_scale)"
    else:
        scale, s_from = 1000.0, "Open3D's default 1000 units per metre"
    rate, f_from = _fps(fps, config, config_path)
    pairs, c_only, d_only = pair_images(_images(root / "color"), _images(root / "depth"), root)
    stamps = [k / rate for k in range(len(pairs))]
    poses, gt_path = _poses(root, pairs, stamps, poses_file)
    source = Source("open3d", k_from, s_from, f_from, c_only, d_only)
    return _sequence(root, "open3d", pairs, K, scale, rate, poses, source, gt_path)


def open_seven_scenes(
    root: Path, K: np.ndarray | None = None, depth_scale: float | None = None, fps: float | None = None
) -> Sequence:
    """A 7-Scenes sequence folder (seq-XX): frame-NNNNNN.color.png / .depth.png / .pose.txt."""
    colors, depths = _images(root, "frame-*.color.*"), _images(root, "frame-*.depth.*")
    pairs, c_only, d_only = pair_images(colors, depths, root)
    rate, f_from = (fps, "--fps") if fps is not None else (DEFAULT_FPS, "7-Scenes' 30 Hz Kinect")
    files = [(k, c.with_name(c.name.split(".")[0] + ".pose.txt")) for k, (c, _) in enumerate(pairs)]
    found = _per_frame_poses((k, p) for k, p in files if p.is_file())
    poses = [found.get(k) for k in range(len(pairs))]
    source = Source(
        "7scenes",
        "--intrinsics" if K is not None else "7-Scenes' stated depth camera (585, 585, 320, 240)",
        "--depth-scale" if depth_scale is not None else "7-Scenes' millimetres (65535 = no reading)",
        f_from,
        c_only,
        d_only,
    )
    K = matrix(*SEVEN_SCENES_K) if K is None else K
    scale = 1000.0 if depth_scale is None else depth_scale
    gt_path = root if found else None
    return _sequence(root, "7scenes", pairs, K, scale, rate, poses, source, gt_path, SEVEN_SCENES_INVALID)


def open_image_folder(
    root: Path,
    K: np.ndarray | None = None,
    depth_scale: float | None = None,
    fps: float | None = None,
    poses_file: Path | None = None,
) -> Sequence:
    """A folder of colour images (color/, rgb/, image/ or images/) and 16-bit depth/ images."""
    color_dir = next((root / d for d in COLOR_DIRS if (root / d).is_dir()), None)
    if color_dir is None or not (root / "depth").is_dir():
        raise OmslamError(root, f"expected a colour folder ({', '.join(COLOR_DIRS)}) and depth/")
    if K is not None:
        k_from = "--intrinsics"
    elif (root / "intrinsics.txt").is_file():
        K, k_from = read_intrinsics_file(root / "intrinsics.txt"), str(root / "intrinsics.txt")
    depth_flag = "--depth-scale (metres per depth unit, 0.001 for millimetres)"
    if K is None and depth_scale is None:  # both named at once: one command to fix, not two
        raise OmslamError(
            root,
            f"unknown camera (no intrinsics.txt here) and depth unit: pass --intrinsics fx,fy,cx,cy and {depth_flag}",
        )
    if K is None:
        raise OmslamError(root, "unknown camera: no intrinsics.txt here; pass --intrinsics fx,fy,cx,cy")
    if depth_scale is None:
        raise OmslamError(root, f"unknown depth unit: pass {depth_flag}")
    rate, f_from = _fps(fps, {}, root)
    pairs, c_only, d_only = pair_images(_images(color_dir), _images(root / "depth"), root)
    stamps = [k / rate for k in range(len(pairs))]
    poses, gt_path = _poses(root, pairs, stamps, poses_file)
    source = Source("folder", k_from, "--depth-scale", f_from, c_only, d_only)
    return _sequence(root, "folder", pairs, K, depth_scale, rate, poses, source, gt_path)
