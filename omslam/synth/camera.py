"""Smooth hand-held-like camera paths (camera-to-world poses, OpenCV camera axes)."""

from __future__ import annotations

import numpy as np

from ..geometry import make_pose
from .scene import Room

PATHS = ("walk", "orbit", "look", "sweep")
SWEEP_PERIOD_S = 2.5  # a hand-held look left and right, and back


Z_UP = (0.0, 0.0, 1.0)


def look_at(position: np.ndarray, target: np.ndarray, up=Z_UP) -> np.ndarray:
    """Camera-to-world pose at ``position`` looking at ``target`` (x right, y down, z forward)."""
    z = target - position
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], 1), position)


def _wobble(t: np.ndarray, rng: np.random.Generator, amplitude: float, n: int = 3) -> np.ndarray:
    """Smooth pseudo-random motion [len(t) x 3]: a few sinusoids per axis (hand shake, sway)."""
    out = np.zeros((len(t), 3))
    for k in range(n):
        f = rng.uniform(0.05, 0.4, 3) * (k + 1)
        ph = rng.uniform(0, 2 * np.pi, 3)
        out += amplitude / (k + 1) * np.sin(2 * np.pi * f * t[:, None] + ph)
    return out


def trajectory(
    room: Room,
    kind: str,
    frames: int,
    fps: float,
    speed: float,
    rng: np.random.Generator,
    target_object: int | None = None,
) -> np.ndarray:
    """[frames x 4 x 4] poses. ``speed``: m/s along the path (walk, orbit), rad/s of turning (look) or
    the peak turning rate of a sweep (look left and right every ``SWEEP_PERIOD_S``, standing)."""
    t = np.arange(frames) / fps
    X, Y, H = room.size
    eye_h = rng.uniform(1.3, 1.6)
    if kind == "walk":
        a, b = 0.22 * X, 0.22 * Y
        perimeter = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))
        phase = rng.uniform(0, 2 * np.pi) + 2 * np.pi * speed * t / perimeter
        pos = np.stack([a * np.cos(phase), b * np.sin(phase), np.full_like(t, eye_h)], 1)
        # Look outwards-and-ahead at the walls' furniture, turning with the walk.
        look_dir = np.stack([np.cos(phase + 1.2), np.sin(phase + 1.2), np.full_like(t, -0.35)], 1)
        targets = pos + 1.5 * look_dir
    elif kind == "orbit":
        objs = room.objects
        o = objs[(target_object or 1) - 1] if objs else None
        centre = o.translation.copy() if o is not None else np.zeros(3)
        radius = (o.footprint_radius() if o is not None else 0.5) + rng.uniform(1.0, 1.5)
        phase = rng.uniform(0, 2 * np.pi) + speed * t / radius
        pos = np.stack(
            [centre[0] + radius * np.cos(phase), centre[1] + radius * np.sin(phase), np.full_like(t, eye_h)], 1
        )
        pos[:, :2] = np.clip(pos[:, :2], -np.array([X, Y]) / 2 + 0.3, np.array([X, Y]) / 2 - 0.3)
        targets = np.tile(centre, (frames, 1))
    elif kind == "look":
        yaw = rng.uniform(0, 2 * np.pi) + speed * t
        pos = np.tile([0.0, 0.0, eye_h], (frames, 1))
        targets = pos + np.stack([np.cos(yaw), np.sin(yaw), -0.3 + 0.15 * np.sin(0.5 * t)], 1)
    elif kind == "sweep":
        w = 2 * np.pi / SWEEP_PERIOD_S
        yaw = rng.uniform(0, 2 * np.pi) + speed / w * np.sin(w * t)
        pos = np.tile([rng.uniform(-0.1, 0.1) * X, rng.uniform(-0.1, 0.1) * Y, eye_h], (frames, 1))
        targets = pos + np.stack([np.cos(yaw), np.sin(yaw), np.full_like(t, -0.3)], 1)
    else:
        raise ValueError(kind)
    pos = pos + _wobble(t, rng, 0.03)
    targets = targets + _wobble(t, rng, 0.08)
    return np.stack([look_at(p, q) for p, q in zip(pos, targets)])
