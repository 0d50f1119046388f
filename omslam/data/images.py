"""Decoding colour and depth images with checks that name the file and the problem."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import OmslamError


def _read(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise OmslamError(path, "image file is missing")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise OmslamError(path, "cannot decode image (corrupt or not an image)")
    return img


def read_color(path: str | Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """8-bit colour image as [H x W x 3] RGB; ``size`` (w, h) resizes (ScanNet colour to depth size)."""
    path = Path(path)
    img = _read(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint8:
        raise OmslamError(path, f"colour image must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if size is not None and (img.shape[1], img.shape[0]) != size:
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    return img


def read_depth(path: str | Path, scale: float, invalid: int | None = None) -> np.ndarray:
    """16-bit single-channel depth PNG to [H x W] float32 metres (value / scale, 0 = invalid);
    ``invalid`` is a further value meaning no reading (65535 in 7-Scenes)."""
    path = Path(path)
    img = _read(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2:
        raise OmslamError(path, f"depth image must have one channel, got {img.shape[2]}")
    if img.dtype != np.uint16:
        raise OmslamError(path, f"depth image must be 16-bit, got {img.dtype}")
    depth = img.astype(np.float32) / np.float32(scale)
    if invalid is not None:
        depth[img == invalid] = 0.0
    return depth


def check_same_size(color: np.ndarray, depth: np.ndarray, path: str | Path) -> None:
    if color.shape[:2] != depth.shape[:2]:
        raise OmslamError(
            path, f"colour is {color.shape[1]}x{color.shape[0]} but depth is {depth.shape[1]}x{depth.shape[0]}"
        )


def image_size(path: str | Path) -> tuple[int, int] | None:
    """(w, h) from the file's header without decoding it; None where it cannot be read."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, ValueError):
        return None
