"""Recognizing what kind of sequence a path is, and opening it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import OmslamError
from .folders import COLOR_DIRS, OPEN3D_INTRINSICS, open_image_folder, open_open3d_folder, open_seven_scenes
from .frame import Sequence
from .rsbag import open_realsense_bag
from .scannet import open_scannet_export, open_sens
from .tum import open_tum

LAYOUTS = ("tum", "7scenes", "scannet", "open3d", "sens", "realsense", "folder")


def detect_layout(path: Path) -> str:
    """The first layout whose marker the path holds, in the order of LAYOUTS (data/README.md)."""
    if path.is_file() and path.suffix == ".sens":
        return "sens"
    if path.is_file() and path.suffix == ".bag":
        return "realsense"
    if path.suffix == ".db3" or (path.is_dir() and next(path.glob("*.db3"), None) is not None):
        raise OmslamError(
            path,
            "a ROS 2 recording (.db3, what librealsense 2.57 and later record): omslam reads ROS 1 .bag files "
            "(librealsense 2.56 and earlier, the RealSense Viewer's .bag); see data/README.md",
        )
    if not path.is_dir():
        raise OmslamError(path, "does not exist" if not path.exists() else "not a folder, .sens or .bag file")
    has = {d for d in ("color", "depth", "intrinsic", *COLOR_DIRS) if (path / d).is_dir()}
    if (path / "rgb.txt").exists():
        return "tum"
    if (path / "depth.txt").exists():  # half a TUM folder, not a generic one
        raise OmslamError(path, "not a sequence folder: depth.txt without rgb.txt (a TUM folder needs both)")
    if next(path.glob("frame-*.color.*"), None) is not None:
        return "7scenes"
    if {"color", "depth", "intrinsic"} <= has:
        return "scannet"
    if {"color", "depth"} <= has and any((path / n).is_file() for n in OPEN3D_INTRINSICS):
        return "open3d"
    if len(sorted(path.glob("*.sens"))) == 1:
        return "sens"
    if len(sorted(path.glob("*.bag"))) == 1:
        return "realsense"
    if "depth" in has and has & set(COLOR_DIRS):
        return "folder"
    raise OmslamError(
        path,
        "not a sequence folder: expected rgb.txt (TUM), frame-*.color.png (7-Scenes), color/ + depth/ + "
        "intrinsic/ (ScanNet export), color/ + depth/ + camera_intrinsic.json (Open3D recorder), one .sens "
        "or RealSense .bag file, or a colour folder (color/, rgb/, image/) beside depth/",
    )


def open_sequence(
    path: str | Path,
    K: np.ndarray | None = None,
    depth_scale: float | None = None,
    fps: float | None = None,
    poses: str | Path | None = None,
) -> Sequence:
    """Open any layout omslam reads. ``K`` (intrinsics), ``depth_scale`` (depth units per metre),
    ``fps`` and ``poses`` (a TUM ground-truth file) override what the layout says or supply what it
    lacks; each layout's defaults are in data/README.md."""
    path = Path(path)
    layout = detect_layout(path)
    poses_file = None if poses is None else Path(poses)
    if poses_file is not None and not poses_file.is_file():
        raise OmslamError(poses_file, "poses file is missing")
    if layout in ("tum", "scannet", "sens") and (fps is not None or poses_file is not None):
        what = "--fps" if fps is not None else "--poses"
        raise OmslamError(path, f"{what} is for layouts without timestamps or poses; this {layout} sequence has them")
    if layout == "realsense":
        if fps is not None:
            raise OmslamError(path, "--fps is for layouts without timestamps; a RealSense bag has them")
        bag = path if path.is_file() else sorted(path.glob("*.bag"))[0]
        return open_realsense_bag(bag, K, depth_scale, poses_file)
    if layout == "tum":
        return open_tum(path, K, depth_scale)
    if layout == "7scenes":
        return open_seven_scenes(path, K, depth_scale, fps)
    if layout == "open3d":
        return open_open3d_folder(path, K, depth_scale, fps, poses_file)
    if layout == "folder":
        return open_image_folder(path, K, depth_scale, fps, poses_file)
    if depth_scale is not None:
        raise OmslamError(path, "--depth-scale does not apply: ScanNet stores its depth unit (millimetres)")
    if layout == "scannet":
        return open_scannet_export(path, K)
    if path.is_dir():
        path = sorted(path.glob("*.sens"))[0]
    return open_sens(path, K)
