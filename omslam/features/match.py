"""Matching two frames' features: LightGlue for learned features, ratio test for SIFT."""

from __future__ import annotations

import functools

import cv2
import numpy as np

from ..config import FeatureConfig
from ..errors import InputError
from .extract import Features, device
from .weights import weight_file


def matcher_settings(conf: FeatureConfig) -> dict:
    """LightGlue for the learned features, the ratio test for SIFT, with the configured settings."""
    if conf.extractor == "sift":
        return {"name": "ratio", "ratio": conf.sift_ratio, "mutual": conf.sift_mutual}
    return {
        "name": "lightglue",
        "filter_threshold": conf.lightglue_filter_threshold,
        "depth_confidence": conf.lightglue_depth_confidence,
        "width_confidence": conf.lightglue_width_confidence,
    }


@functools.lru_cache(maxsize=2)
def _lightglue(features: str, filter_threshold: float, depth_confidence: float, width_confidence: float):
    import torch
    from kornia.feature import LightGlue

    # Adaptive depth/width pruning (LightGlue's defaults) halves CPU time; one pair at a time it is deterministic.
    net = LightGlue(
        features=None,
        input_dim=128,
        add_scale_ori=False,
        filter_threshold=filter_threshold,
        depth_confidence=depth_confidence,
        width_confidence=width_confidence,
        flash=False,
    )
    state = torch.load(weight_file(f"{features}_lightglue.pth"), map_location="cpu", weights_only=True)
    for i in range(net.conf.n_layers):
        state = {
            k.replace(f"self_attn.{i}.", f"transformers.{i}.self_attn.").replace(
                f"cross_attn.{i}.", f"transformers.{i}.cross_attn."
            ): v
            for k, v in state.items()
        }
    # The DISK file carries an unused scalar ``log_assignment.{i}.r`` (all ones) from an older release.
    state = {k: v for k, v in state.items() if not (k.startswith("log_assignment.") and k.endswith(".r"))}
    missing, unexpected = net.load_state_dict(state, strict=False)
    # confidence_thresholds is a buffer LightGlue computes itself; nothing else may be missing.
    bad = [k for k in missing if k != "confidence_thresholds"] + list(unexpected)
    if bad:
        raise InputError(
            weight_file(f"{features}_lightglue.pth"), f"LightGlue weights do not fit the network: {bad[:5]}"
        )
    return net.eval().to(device())


def _match_lightglue(f0: Features, f1: Features, features: str, conf: dict):
    import torch  # as the extractors: SIFT's ratio test needs none of it

    net = _lightglue(features, conf["filter_threshold"], conf["depth_confidence"], conf["width_confidence"])
    dev = device()

    def side(f: Features):
        return {
            "keypoints": torch.from_numpy(f.keypoints)[None].to(dev),
            "descriptors": torch.from_numpy(f.descriptors)[None].to(dev),
            "image_size": torch.tensor([f.image_size], dtype=torch.float32, device=dev),
        }

    with torch.inference_mode():
        out = net({"image0": side(f0), "image1": side(f1)})
    m = out["matches"][0].cpu().numpy().astype(np.int64)
    s = out["scores"][0].cpu().numpy().astype(np.float32)
    return m, s


def _match_ratio(f0: Features, f1: Features, conf: dict):
    if len(f0) < 2 or len(f1) < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    knn = bf.knnMatch(f0.descriptors, f1.descriptors, k=2)
    pairs, scores = [], []
    best10 = None
    if conf.get("mutual"):
        best10 = np.array([m[0].trainIdx for m in bf.knnMatch(f1.descriptors, f0.descriptors, k=1)])
    for m in knn:
        if len(m) < 2:
            continue
        a, b = m
        if a.distance < conf["ratio"] * b.distance and (best10 is None or best10[a.trainIdx] == a.queryIdx):
            pairs.append((a.queryIdx, a.trainIdx))
            scores.append(1.0 - a.distance / max(b.distance, 1e-9))
    if not pairs:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    return np.array(pairs, np.int64), np.array(scores, np.float32)


def match(f0: Features, f1: Features, conf: FeatureConfig):
    """Matches [M x 2] (indices into f0, f1) and their scores [M], best first."""
    settings = matcher_settings(conf)
    if len(f0) == 0 or len(f1) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    if settings["name"] == "lightglue":
        m, s = _match_lightglue(f0, f1, conf.extractor, settings)
    else:
        m, s = _match_ratio(f0, f1, settings)
    order = np.argsort(-s, kind="stable")
    return m[order], s[order]
