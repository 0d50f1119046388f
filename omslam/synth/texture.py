"""Procedural surface texture: value noise, sharp blotches, stripes and plain paint.

Colour is a function of the surface point in the surface's own frame (the object frame for
furniture), so texture sticks to objects and is identical from every viewpoint; shading adds
the viewpoint dependence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("noise", "blotch", "stripes", "plain")


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFFFF).astype(np.float64) / float(0xFFFFFF)


def value_noise(p: np.ndarray, seed: int, octaves: int = 4, base: float = 4.0) -> np.ndarray:
    """Smooth noise in [0, 1] at points p [N x 3] (metres); ``base`` cycles per metre."""
    total, amp, norm = np.zeros(len(p)), 1.0, 0.0
    for o in range(octaves):
        q = p * base * (2.0**o)
        i = np.floor(q).astype(np.int64)
        f = q - i
        f = f * f * (3 - 2 * f)
        acc = np.zeros(len(p))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (
                        (f[:, 0] if dx else 1 - f[:, 0])
                        * (f[:, 1] if dy else 1 - f[:, 1])
                        * (f[:, 2] if dz else 1 - f[:, 2])
                    )
                    acc += w * _hash(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed + o)
        total += amp * acc
        norm += amp
        amp *= 0.5
    return total / norm


@dataclass
class Texture:
    kind: str
    color_a: np.ndarray  # (3) in [0, 1]
    color_b: np.ndarray
    scale: float
    seed: int

    def colour(self, p: np.ndarray) -> np.ndarray:
        """[N x 3] colours in [0, 1] at local points p [N x 3]."""
        if self.kind == "plain":
            t = 0.5 + 0.08 * (value_noise(p, self.seed, 2, 1.0) - 0.5)
        elif self.kind == "noise":
            t = np.clip((value_noise(p, self.seed, 4, self.scale) - 0.5) * 2.5 + 0.5, 0, 1)
        elif self.kind == "blotch":
            n = value_noise(p, self.seed, 3, self.scale)
            t = np.clip((n - 0.5) * 8 + 0.5, 0, 1)  # sharp-edged blotches: corners for detectors
        else:
            d = np.array([0.8, 0.5, 0.3])
            t = 0.5 + 0.5 * np.sign(np.sin(p @ d * self.scale * 6.0 + 3 * value_noise(p, self.seed, 2, 2.0)))
        return self.color_a * (1 - t[:, None]) + self.color_b * t[:, None]


def random_texture(rng: np.random.Generator, plain_probability: float = 0.2) -> Texture:
    kind = (
        "plain"
        if rng.random() < plain_probability
        else str(rng.choice(["noise", "blotch", "stripes"], p=[0.4, 0.4, 0.2]))
    )
    a = rng.uniform(0.1, 0.9, 3)
    b = np.clip(a + rng.uniform(-0.6, 0.6, 3), 0.0, 1.0)
    return Texture(kind, a, b, float(rng.uniform(3.0, 10.0)), int(rng.integers(0, 2**31 - 1)))
