"""Per-frame keypoint extraction (extracted once per frame and cached by the pipeline).

Presets (``EXTRACTORS``) follow hloc's style: a name maps to a configuration dictionary, and the
configuration is part of the cache key.
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..config import FeatureConfig
from ..errors import InputError
from .weights import weight_file

# torch is imported where a learned extractor runs, not here: a run with SIFT features never
# imports it (1.9 s of each such process's start).
if TYPE_CHECKING:
    import torch

EXTRACTORS: dict[str, dict] = {
    "aliked": {
        "name": "aliked",
        "model": "aliked-n16",
        "max_keypoints": 1024,
        "detection_threshold": 0.01,
        "nms_radius": 2,
        # The network's tensors in channels-last memory order: oneDNN's convolutions take 0.52 s a
        # 640 x 480 frame of fr3_cabinet58 instead of 0.78 s on 2 cores (benchmarks/aliked_layout.py).
        # The keypoints are the same to 1e-3 px, the scores and descriptors to 6e-6, not to the
        # bit: the memory order is part of the features' cache key. DISK gained nothing (1.82
        # against 1.71 s a frame).
        "layout": "channels_last",
    },
    "disk": {"name": "disk", "max_keypoints": 1024, "window_size": 5},
    "sift": {"name": "sift", "max_keypoints": 2048, "contrast_threshold": 0.02, "root_sift": True},
}


@dataclass
class Features:
    """keypoints [N x 2] float32 (x = column, y = row, pixels); descriptors [N x D] float32;
    scores [N] float32; image_size (W, H)."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return len(self.keypoints)

    def to_npz(self) -> dict:
        return {
            "keypoints": self.keypoints,
            "descriptors": self.descriptors,
            "scores": self.scores,
            "image_size": np.array(self.image_size),
        }

    @classmethod
    def from_npz(cls, d) -> Features:
        w, h = (int(v) for v in d["image_size"])
        return cls(d["keypoints"], d["descriptors"], d["scores"], (w, h))


def _memory_format(layout: str) -> torch.memory_format:
    import torch

    return {"channels_last": torch.channels_last, "contiguous": torch.contiguous_format}[layout]


def device() -> torch.device:
    import torch

    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@functools.lru_cache(maxsize=4)
def _aliked(model: str, max_keypoints: int, detection_threshold: float, nms_radius: int, layout: str):
    import torch
    from kornia.feature import ALIKED

    net = ALIKED(
        model_name=model,
        max_num_keypoints=max_keypoints,
        detection_threshold=detection_threshold,
        nms_radius=nms_radius,
    )
    state = torch.load(weight_file(f"{model}.pth"), map_location="cpu", weights_only=True)
    missing, unexpected = net.load_state_dict(state, strict=False)
    # dkd.hw_grid is a coordinate buffer the detector builds itself.
    bad = [k for k in missing if k != "dkd.hw_grid"] + list(unexpected)
    if bad:
        raise InputError(weight_file(f"{model}.pth"), f"ALIKED weights do not fit the network: {bad[:5]}")
    return net.eval().to(device()).to(memory_format=_memory_format(layout))


@functools.lru_cache(maxsize=1)
def _disk():
    import torch
    from kornia.feature import DISK

    net = DISK()
    state = torch.load(weight_file("disk-depth-save.pth"), map_location="cpu", weights_only=True)
    net.load_state_dict(state["extractor"], strict=True)
    return net.eval().to(device())


def _to_tensor(color: np.ndarray) -> torch.Tensor:
    """[H x W x 3] uint8 RGB -> [1 x 3 x H x W] float in [0, 1]."""
    import torch

    return torch.from_numpy(color).permute(2, 0, 1)[None].float().div(255.0).to(device())


def _empty(w: int, h: int, dim: int) -> Features:
    return Features(np.zeros((0, 2), np.float32), np.zeros((0, dim), np.float32), np.zeros(0, np.float32), (w, h))


def _extract_aliked(color: np.ndarray, conf: dict) -> Features:
    import torch

    memory_format = _memory_format(conf["layout"])
    net = _aliked(conf["model"], conf["max_keypoints"], conf["detection_threshold"], conf["nms_radius"], conf["layout"])
    with torch.inference_mode():
        f = net(_to_tensor(color).contiguous(memory_format=memory_format))[0]
    return Features(
        f.keypoints.cpu().numpy().astype(np.float32),
        f.descriptors.cpu().numpy().astype(np.float32),
        f.keypoint_scores.cpu().numpy().astype(np.float32),
        (color.shape[1], color.shape[0]),
    )


def _extract_disk(color: np.ndarray, conf: dict) -> Features:
    import torch

    net = _disk()
    with torch.inference_mode():
        f = net(_to_tensor(color), n=conf["max_keypoints"], window_size=conf["window_size"], pad_if_not_divisible=True)[
            0
        ]
    return Features(
        f.keypoints.cpu().numpy().astype(np.float32),
        f.descriptors.cpu().numpy().astype(np.float32),
        f.detection_scores.cpu().numpy().astype(np.float32),
        (color.shape[1], color.shape[0]),
    )


def _extract_sift(color: np.ndarray, conf: dict) -> Features:
    gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(  # type: ignore[attr-defined]
        nfeatures=conf["max_keypoints"], contrastThreshold=conf["contrast_threshold"]
    )
    kps, desc = sift.detectAndCompute(gray, None)
    h, w = gray.shape
    if desc is None or not kps:
        return _empty(w, h, 128)
    desc = desc.astype(np.float32)
    if conf.get("root_sift"):
        # RootSIFT (Arandjelovic & Zisserman 2012): Hellinger kernel via L1-normalize and sqrt.
        desc = np.sqrt(desc / (np.abs(desc).sum(1, keepdims=True) + 1e-7))
    pts = np.array([k.pt for k in kps], np.float32)
    scores = np.array([k.response for k in kps], np.float32)
    return Features(pts, desc, scores, (w, h))


_EXTRACT = {"aliked": _extract_aliked, "disk": _extract_disk, "sift": _extract_sift}


def extractor_settings(conf: FeatureConfig) -> dict:
    """The extractor's full settings: its preset in EXTRACTORS with the configured keypoint count."""
    return dict(EXTRACTORS[conf.extractor], max_keypoints=conf.max_keypoints)


def feature_key(conf: FeatureConfig) -> str:
    """Short hash of what determines a frame's features (the feature cache key)."""
    blob = json.dumps(extractor_settings(conf), sort_keys=True).encode()
    return f"{conf.extractor}-{hashlib.sha1(blob).hexdigest()[:8]}"


def extract(color: np.ndarray, conf: FeatureConfig) -> Features:
    """Keypoints of one [H x W x 3] uint8 RGB image."""
    settings = extractor_settings(conf)
    return _EXTRACT[settings["name"]](color, settings)
