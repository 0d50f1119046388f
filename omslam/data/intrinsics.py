"""Camera intrinsics: the TUM cameras, intrinsics files, and user overrides."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import OmslamError

# Calibrated fx fy cx cy of the TUM RGB-D Kinects (Sturm et al. 2012).
TUM_CAMERAS = {
    1: (517.3, 516.5, 318.6, 255.3),
    2: (520.9, 521.0, 325.1, 249.7),
    3: (535.4, 539.2, 320.1, 247.6),
}


def matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def tum_camera_from_name(name: str) -> int | None:
    """1, 2 or 3 for folder names like ``fr1_desk`` or ``rgbd_dataset_freiburg3_office``."""
    m = re.search(r"(?:^|[^a-z])(?:fr|freiburg)([123])(?:[^0-9]|$)", name.lower())
    return int(m.group(1)) if m else None


def parse_intrinsics_text(text: str, path: str | Path) -> np.ndarray:
    """Four numbers ``fx fy cx cy``, or a 3x3 / 4x4 matrix (top-left 3x3 used)."""
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise OmslamError(path, "intrinsics must be numbers: 'fx fy cx cy' or a 3x3/4x4 matrix") from None
    if len(values) == 4:
        K = matrix(*values)
    elif len(values) in (9, 16):
        n = 3 if len(values) == 9 else 4
        K = np.array(values).reshape(n, n)[:3, :3]
    else:
        raise OmslamError(path, f"intrinsics need 4, 9 or 16 numbers, found {len(values)}")
    return check_intrinsics(K, path)


def check_intrinsics(K: np.ndarray, path: str | Path) -> np.ndarray:
    """``K`` if it is a usable pinhole matrix, else a one-line error naming where it came from."""
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise OmslamError(path, "intrinsics must be finite with positive focal lengths")
    return K


def read_intrinsics_file(path: str | Path) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise OmslamError(path, "intrinsics file is missing")
    return parse_intrinsics_text(path.read_text(), path)


def parse_intrinsics_option(value: str) -> np.ndarray:
    """``--intrinsics`` accepts ``fx,fy,cx,cy`` or the path of an intrinsics file."""
    if Path(value).is_file():
        return read_intrinsics_file(value)
    separated = any(c in value for c in ", \t")
    if "/" in value or value.endswith((".txt", ".json")) or not (separated or any(c.isdigit() for c in value)):
        # no numbers: a file's path, mistyped ("must be numbers" sent users looking at the values)
        raise OmslamError(value, "intrinsics file is missing (--intrinsics takes fx,fy,cx,cy or a file)")
    return parse_intrinsics_text(value, "--intrinsics")
