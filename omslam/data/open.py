"""Recognizing what kind of sequence a path is."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import OmslamError
from .frame import Sequence
from .scannet import open_scannet_export, open_sens
from .tum import open_tum


def detect_layout(path: Path) -> str:
    if path.is_file() and path.suffix == ".sens":
        return "sens"
    if path.is_dir():
        if (path / "rgb.txt").exists():
            return "tum"
        if (path / "color").is_dir() and (path / "depth").is_dir():
            return "scannet"
        sens = sorted(path.glob("*.sens"))
        if len(sens) == 1:
            return "sens"
        raise OmslamError(
            path, "not a sequence folder: expected rgb.txt (TUM), color/ + depth/ (ScanNet export) or one .sens file"
        )
    raise OmslamError(path, "does not exist" if not path.exists() else "not a folder or .sens file")


def open_sequence(path: str | Path, K: np.ndarray | None = None) -> Sequence:
    """Open a TUM folder, a ScanNet export folder, a ``.sens`` file or a folder holding one."""
    path = Path(path)
    layout = detect_layout(path)
    if layout == "tum":
        return open_tum(path, K)
    if layout == "scannet":
        return open_scannet_export(path, K)
    if path.is_dir():
        path = sorted(path.glob("*.sens"))[0]
    return open_sens(path, K)
