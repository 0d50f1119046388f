"""Sensor realism: each effect a knob; ``clean()`` turns all off (exact data for tests)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SensorModel:
    depth_noise: bool = True  # sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m (Nguyen et al. 2012, Kinect)
    grazing_holes: float = 0.15  # |cos| of the view angle below which depth is dropped
    edge_holes: float = 0.05  # relative depth jump marking an edge, whose pixels are dropped
    min_depth: float = 0.3
    max_depth: float = 6.0  # range limit
    color_noise: float = 2.0  # sigma in 8-bit levels
    exposure: float = 0.03  # per-frame step of the log gain
    # Auto-exposure pulls the gain back: log gain_k = memory x log gain_(k-1) + step (stationary
    # spread 0.03 / sqrt(1 - 0.95^2), about +-20 %). A pure random walk (1.0, before 2026-12-13)
    # left a 1000-frame walk at a sixth of its brightness by the end, too dark for any feature.
    exposure_memory: float = 0.95

    @classmethod
    def clean(cls) -> SensorModel:
        return cls(False, 0.0, 0.0, 0.0, np.inf, 0.0, 0.0)


def exposure_gains(steps: np.ndarray, memory: float) -> np.ndarray:
    """[N] per-frame colour gains from [N] steps of the log gain, pulled back by ``memory``."""
    log_gain = np.zeros(len(steps))
    for k, step in enumerate(steps):
        log_gain[k] = (memory * log_gain[k - 1] if k else 0.0) + step
    return np.exp(log_gain)


def apply_depth(depth: np.ndarray, normal_dot: np.ndarray, m: SensorModel, rng: np.random.Generator) -> np.ndarray:
    d = depth.astype(np.float64).copy()
    valid = d > 0
    if m.depth_noise:
        sigma = 0.0012 + 0.0019 * (d - 0.4) ** 2
        d = d + rng.normal(size=d.shape) * sigma
    if m.grazing_holes > 0:
        valid &= normal_dot >= m.grazing_holes
    if m.edge_holes > 0:
        dz = np.zeros_like(d, bool)
        rel_x = np.abs(np.diff(depth, axis=1)) > m.edge_holes * np.maximum(depth[:, 1:], 1e-3)
        rel_y = np.abs(np.diff(depth, axis=0)) > m.edge_holes * np.maximum(depth[1:], 1e-3)
        dz[:, 1:] |= rel_x
        dz[:, :-1] |= rel_x
        dz[1:] |= rel_y
        dz[:-1] |= rel_y
        valid &= ~dz
    valid &= (depth >= m.min_depth) & (depth <= m.max_depth)
    return np.where(valid, d, 0.0).astype(np.float32)


def apply_color(color: np.ndarray, gain: float, m: SensorModel, rng: np.random.Generator) -> np.ndarray:
    c = color * 255.0 * gain
    if m.color_noise > 0:
        c = c + rng.normal(scale=m.color_noise, size=c.shape)
    return np.clip(np.round(c), 0, 255).astype(np.uint8)
