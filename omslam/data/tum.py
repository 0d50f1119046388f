"""TUM RGB-D folders: ``rgb.txt``, ``depth.txt``, optional ``groundtruth.txt`` and ``intrinsics.txt``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import OmslamError
from ..trajectory import associate_tum, read_tum
from .frame import FrameRecord, Sequence, Source
from .images import check_same_size, image_size, read_color, read_depth
from .intrinsics import TUM_CAMERAS, matrix, read_intrinsics_file, tum_camera_from_name

DEPTH_SCALE = 5000.0
MAX_RGB_DEPTH_DIFF = 0.02  # seconds, as TUM's associate.py
MAX_GT_DIFF = 0.02


def read_file_list(path: Path) -> list[tuple[float, str]]:
    """``timestamp path`` lines of rgb.txt / depth.txt; ``#`` comments skipped."""
    if not path.is_file():
        raise OmslamError(path, "file is missing (not a TUM RGB-D folder?)")
    out = []
    for lineno, raw in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < 2:
            raise OmslamError(path, f"line {lineno}: expected 'timestamp filename'")
        try:
            stamp = float(parts[0])
        except ValueError:
            raise OmslamError(path, f"line {lineno}: timestamp {parts[0]!r} is not a number") from None
        out.append((stamp, parts[1]))
    if not out:
        raise OmslamError(path, "lists no images")
    return out


def resolve_intrinsics(root: Path, K: np.ndarray | None) -> tuple[np.ndarray, str]:
    """The intrinsics and where they came from: ``--intrinsics``, intrinsics.txt, the folder name."""
    if K is not None:
        return K, "--intrinsics"
    if (root / "intrinsics.txt").is_file():
        return read_intrinsics_file(root / "intrinsics.txt"), str(root / "intrinsics.txt")
    cam = tum_camera_from_name(root.resolve().name)
    if cam is None:
        raise OmslamError(
            root,
            "unknown camera: the folder name names no freiburg1/2/3 camera "
            "(fr1_*, rgbd_dataset_freiburg2_*) and there is no intrinsics.txt; "
            "pass --intrinsics fx,fy,cx,cy",
        )
    return matrix(*TUM_CAMERAS[cam]), f"TUM freiburg{cam} calibration (from the folder name)"


def open_tum(root: str | Path, K: np.ndarray | None = None, depth_scale: float | None = None) -> Sequence:
    """A TUM RGB-D folder; ``depth_scale`` (units per metre) overrides TUM's 5000."""
    root = Path(root)
    if not root.is_dir():
        raise OmslamError(root, "folder does not exist")
    rgb = read_file_list(root / "rgb.txt")
    depth = read_file_list(root / "depth.txt")
    K, k_from = resolve_intrinsics(root, K)
    scale = DEPTH_SCALE if depth_scale is None else depth_scale
    ia, ib = associate_tum(np.array([s for s, _ in rgb]), np.array([s for s, _ in depth]), MAX_RGB_DEPTH_DIFF)
    if len(ia) == 0:
        raise OmslamError(root / "depth.txt", f"no depth image within {MAX_RGB_DEPTH_DIFF} s of any colour image")
    gt_path = root / "groundtruth.txt"
    gt = read_tum(gt_path) if gt_path.is_file() else None
    poses = gt.poses() if gt is not None else None
    records, files = [], {}
    for n, (i, j) in enumerate(zip(ia, ib)):
        stamp, rgb_name = rgb[i]
        pose = None
        if gt is not None:
            k = int(np.abs(gt.stamps - stamp).argmin())
            if abs(gt.stamps[k] - stamp) < MAX_GT_DIFF and poses is not None:
                pose = poses[k]
        name = Path(rgb_name).stem
        records.append(FrameRecord(n, stamp, name, pose))
        files[n] = (root / rgb_name, root / depth[j][1])

    def load(rec: FrameRecord):
        color_path, depth_path = files[rec.index]
        color = read_color(color_path)
        d = read_depth(depth_path, scale)
        check_same_size(color, d, depth_path)
        return color, d

    source = Source(
        "tum",
        k_from,
        "--depth-scale" if depth_scale is not None else "TUM's 5000 units per metre",
        "rgb.txt and depth.txt",
        color_only=len(rgb) - len(ia),
        depth_only=len(depth) - len(ib),
        color_size=image_size(files[0][0]),
        depth_size=image_size(files[0][1]),
    )
    gt_file = str(gt_path) if gt is not None else None
    return Sequence(
        root.resolve().name, str(root), K, records, load, "tum", scale, gt_file, source, lambda rec: files[rec.index]
    )
