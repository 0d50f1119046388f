"""Trajectories and the TUM trajectory file format (``timestamp tx ty tz qx qy qz qw``).

Rules for files found in the wild (documented in the README):
- ``#`` comments and blank lines are skipped; spaces, tabs and commas all separate fields.
- A line without exactly 8 numbers, or with NaN/inf, is an error naming the line.
- Quaternions are renormalized when their norm is within 1 % of 1 (rounding in files);
  further off, the file is rejected (usually a wrong column order or corrupt data).
- Unsorted stamps are sorted (and a note says so); duplicate stamps are an error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import OmslamError
from .geometry import matrix_to_quat, quat_to_matrix
from .io import write_text

QUAT_NORM_TOLERANCE = 0.01


@dataclass
class Trajectory:
    """stamps [N] (seconds), positions [N x 3], quats [N x 4] (x y z w), camera-to-world."""

    stamps: np.ndarray
    positions: np.ndarray
    quats: np.ndarray
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.stamps)

    @classmethod
    def from_poses(cls, stamps, poses) -> Trajectory:
        poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
        return cls(np.asarray(stamps, dtype=float), poses[:, :3, 3].copy(), matrix_to_quat(poses[:, :3, :3]))

    def poses(self) -> np.ndarray:
        """[N x 4 x 4] camera-to-world matrices."""
        T = np.tile(np.eye(4), (len(self), 1, 1))
        if len(self):
            T[:, :3, :3] = quat_to_matrix(self.quats).reshape(-1, 3, 3)
            T[:, :3, 3] = self.positions
        return T

    def subset(self, idx) -> Trajectory:
        return Trajectory(self.stamps[idx], self.positions[idx], self.quats[idx], list(self.notes))

    def path_length(self) -> float:
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum()) if len(self) > 1 else 0.0


def parse_tum(text: str, path: str | Path = "<trajectory>") -> Trajectory:
    rows, lines = [], []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise OmslamError(
                path, f"line {lineno}: expected 8 values (timestamp tx ty tz qx qy qz qw), found {len(fields)}"
            )
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise OmslamError(path, f"line {lineno}: not a number in {line[:60]!r}") from None
        if not all(map(math.isfinite, values)):  # per value: an array a line was two thirds of the parse
            raise OmslamError(path, f"line {lineno}: NaN or infinite value")
        rows.append(values)
        lines.append(lineno)
    if not rows:
        raise OmslamError(path, "no poses found (empty file or only comments)")
    data = np.array(rows)
    stamps, positions, quats = data[:, 0], data[:, 1:4], data[:, 4:8]
    norms = np.linalg.norm(quats, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > QUAT_NORM_TOLERANCE)
    if bad.size:
        raise OmslamError(
            path, f"line {lines[bad[0]]}: quaternion norm {norms[bad[0]]:.4f} is not 1 (expected qx qy qz qw)"
        )
    quats = quats / norms[:, None]
    notes = []
    order = np.argsort(stamps, kind="stable")
    if np.any(np.diff(stamps) < 0):
        notes.append("stamps were not sorted; poses were sorted by time")
    stamps, positions, quats = stamps[order], positions[order], quats[order]
    dup = np.flatnonzero(np.diff(stamps) == 0)
    if dup.size:
        raise OmslamError(path, f"duplicate timestamp {stamps[dup[0]]:.6f}")
    return Trajectory(stamps, positions, quats, notes)


def read_tum(path: str | Path) -> Trajectory:
    path = Path(path)
    if not path.is_file():
        raise OmslamError(path, "trajectory file is missing")
    try:
        text = path.read_text(errors="strict")
    except UnicodeDecodeError:
        raise OmslamError(path, "not a text file") from None
    return parse_tum(text, path)


def _fixed(x: float) -> str:
    """``x`` to 6 decimals, without the sign of a value that rounds to zero: the first pose's
    rotation is the identity up to 1e-17 of either sign (Open3D's threaded sums), and a rerun of
    the same pairs must write the same file."""
    text = f"{x:.6f}"
    return "0.000000" if text == "-0.000000" else text


def format_tum(traj: Trajectory) -> str:
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for s, p, q in zip(traj.stamps, traj.positions, traj.quats):
        lines.append(" ".join(_fixed(float(v)) for v in (s, *p, *q)))
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, traj: Trajectory) -> None:
    write_text(path, format_tum(traj))


# Matching the stamps of two trajectories.
# ``tum``: TUM's associate.py — every pair with |a - (b + offset)| < max_diff (strict), taken greedily
# by increasing difference, one-to-one.
# ``evo``: evo's sync.associate_trajectories — for each stamp of the shorter list the nearest stamp of
# the longer one, kept when the difference is <= max_diff; not guaranteed one-to-one.


def associate_tum(a: np.ndarray, b: np.ndarray, max_diff: float = 0.02, offset: float = 0.0):
    """Index arrays (ia, ib) of matched stamps, ordered by ``a``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float) + offset
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    # Only neighbours in time can be within max_diff, so search a window around each stamp.
    order_b = np.argsort(b, kind="stable")
    sb = b[order_b]
    cand = []
    lo = np.searchsorted(sb, a - max_diff, side="left")
    hi = np.searchsorted(sb, a + max_diff, side="right")
    for i in range(len(a)):
        for k in range(lo[i], hi[i]):
            d = abs(a[i] - sb[k])
            if d < max_diff:
                cand.append((d, i, int(order_b[k])))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    if not pairs:
        return np.zeros(0, int), np.zeros(0, int)
    ia, ib = np.array(pairs, dtype=int).T
    return ia, ib


def associate_evo(a: np.ndarray, b: np.ndarray, max_diff: float = 0.01, offset: float = 0.0):
    """evo's rule: nearest stamp of the longer list for each stamp of the shorter one."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float) + offset
    # As evo: with equal lengths the second list (b) is the one searched from.
    swap = len(a) >= len(b)
    short, long_ = (b, a) if swap else (a, b)
    if len(short) == 0 or len(long_) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(long_, kind="stable")
    sl = long_[order]
    pos = (
        np.clip(np.searchsorted(sl, short, side="right"), 1, len(sl) - 1) if len(sl) > 1 else np.zeros(len(short), int)
    )
    lower = np.maximum(pos - 1, 0)
    # Ties go to the earlier stamp, as in evo.
    take_upper = np.abs(sl[pos] - short) < np.abs(short - sl[lower])
    nearest = order[np.where(take_upper, pos, lower)]
    keep = np.abs(long_[nearest] - short) <= max_diff
    i_short = np.flatnonzero(keep)
    i_long = nearest[keep]
    return (i_long, i_short) if swap else (i_short, i_long)


ASSOCIATIONS = {"tum": associate_tum, "evo": associate_evo}
