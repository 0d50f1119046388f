"""ATE and RPE: functions from trajectories to result objects."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import ConfigError, OmslamError
from ..geometry import invert
from ..trajectory import ASSOCIATIONS, Trajectory
from .alignment import Alignment, align

MIN_MATCHED = 3
DELTA_UNITS = ("frames", "seconds", "meters")


@dataclass(frozen=True)
class Stats:
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    count: int

    @classmethod
    def of(cls, e: np.ndarray) -> Stats:
        e = np.asarray(e, dtype=float)
        return cls(
            float(np.sqrt(np.mean(e**2))),
            float(e.mean()),
            float(np.median(e)),
            float(e.std()),
            float(e.min()),
            float(e.max()),
            float((e**2).sum()),
            int(len(e)),
        )

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class Matched:
    """Ground truth and estimate at associated stamps."""

    gt: Trajectory
    est: Trajectory
    association: str
    max_diff: float
    offset: float


@dataclass
class AteResult:
    stats: Stats
    errors: np.ndarray  # [N] metres, per matched pose
    stamps: np.ndarray  # [N] estimate stamps of the matched poses
    alignment: Alignment
    align_method: str
    gt_positions: np.ndarray  # [N x 3]
    est_positions_aligned: np.ndarray  # [N x 3]
    settings: dict = field(default_factory=dict)


@dataclass
class RpeResult:
    trans: Stats  # metres
    rot: Stats  # degrees
    delta: float
    delta_unit: str
    trans_errors: np.ndarray
    rot_errors: np.ndarray
    all_pairs: bool = False


def match(
    gt: Trajectory,
    est: Trajectory,
    max_diff: float = 0.02,
    offset: float = 0.0,
    association: str = "tum",
    gt_name: str = "ground truth",
    est_name: str = "estimate",
) -> Matched:
    ia, ib = ASSOCIATIONS[association](gt.stamps, est.stamps, max_diff, offset)
    if len(ia) < MIN_MATCHED:
        raise OmslamError(
            est_name,
            f"only {len(ia)} poses match {gt_name} within {max_diff} s "
            f"(offset {offset} s); at least {MIN_MATCHED} are needed",
        )
    return Matched(gt.subset(ia), est.subset(ib), association, max_diff, offset)


def ate(m: Matched, align_method: str = "se3") -> AteResult:
    gt_P, est_P = m.gt.poses(), m.est.poses()
    if align_method == "sim3" and np.ptp(m.est.positions, axis=0).max() < 1e-9:
        # A scale fit to a motionless estimate divides by zero (NaN): there is no scale to find.
        raise ConfigError("align", "sim3 needs an estimate that moves; this one stands still (use se3)")
    al = align(est_P, gt_P, align_method)
    est_aligned = al.apply_points(m.est.positions)
    errors = np.linalg.norm(est_aligned - m.gt.positions, axis=1)
    settings = {"align": align_method, "association": m.association, "max_diff": m.max_diff, "offset": m.offset}
    return AteResult(Stats.of(errors), errors, m.est.stamps, al, align_method, m.gt.positions, est_aligned, settings)


def _chain(ids: list[int]) -> list[tuple[int, int]]:
    return list(zip(ids, ids[1:]))


def _rpe_pairs(m: Matched, delta: float, unit: str, all_pairs: bool) -> list[tuple[int, int]]:
    """Pose pairs for RPE.

    Consecutive (evo's default): a chain of poses each ``delta`` after the previous one.
    All pairs (TUM's evaluate_rpe.py): from every pose, the first pose at least ``delta`` later.
    """
    n = len(m.gt)
    if unit == "frames":
        d = int(delta)
        if d < 1 or d != delta:
            raise ConfigError("delta", "a delta in frames must be a whole number >= 1")
        return [(i, i + d) for i in range(n - d)] if all_pairs else _chain(list(range(0, n, d)))
    if unit == "seconds":
        along = m.gt.stamps - m.gt.stamps[0]
    elif unit == "meters":
        # Path length along the estimate, as evo measures it by default (pairs_from_reference=False).
        along = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(m.est.positions, axis=0), axis=1))]
    else:
        raise ConfigError("delta_unit", f"unknown unit {unit!r}; choose from {', '.join(DELTA_UNITS)}")
    if not delta > 0:
        raise ConfigError("delta", "must be positive")
    if all_pairs:
        j = np.searchsorted(along, along + delta, side="left")
        return [(i, int(k)) for i, k in enumerate(j) if k < n]
    ids = [0]
    for i in range(1, n):
        if along[i] - along[ids[-1]] >= delta:
            ids.append(i)
    return _chain(ids)


def rpe(m: Matched, delta: float = 1, unit: str = "frames", all_pairs: bool = False) -> RpeResult:
    """E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) over pose pairs ``delta`` apart (Q ground truth, P estimate)."""
    pairs = _rpe_pairs(m, delta, unit, all_pairs)
    if not pairs:
        raise ConfigError("delta", f"no pose pairs are {delta} {unit} apart in the matched trajectory")
    Q, P = m.gt.poses(), m.est.poses()
    trans, rot = [], []
    for i, j in pairs:
        E = invert(invert(Q[i]) @ Q[j]) @ (invert(P[i]) @ P[j])
        trans.append(np.linalg.norm(E[:3, 3]))
        c = np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        rot.append(np.degrees(np.arccos(c)))
    te, re = np.array(trans), np.array(rot)
    return RpeResult(Stats.of(te), Stats.of(re), float(delta), unit, te, re, all_pairs)
