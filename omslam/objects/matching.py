"""Matching objects across two frames (ObjectMatch section 3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .observation import ObjectObservation


@dataclass
class ObjectMatch:
    a: int  # index into frame i's observations
    b: int
    distance: float
    points: int  # min of the two frames' surviving NOC points


def distance(oa: ObjectObservation, ob: ObjectObservation) -> float:
    """Mean squared embedding difference (not Euclidean, as the release); with no embeddings,
    ground-truth identities: 0 for the same instance, 1 otherwise."""
    if oa.embedding is not None and ob.embedding is not None:
        return float(np.mean((oa.embedding - ob.embedding) ** 2))
    return 0.0 if (oa.instance is not None and oa.instance == ob.instance) else 1.0


def admissible(oa: ObjectObservation, ob: ObjectObservation, max_scale_ratio: float) -> bool:
    if oa.class_id != ob.class_id or oa.n_points == 0 or ob.n_points == 0:
        return False
    sa, sb = np.abs(oa.scale), np.abs(ob.scale)
    ratio = np.max(np.maximum(sa, sb) / np.maximum(np.minimum(sa, sb), 1e-9))
    return bool(ratio < max_scale_ratio)


def match_objects(
    obs_i: list[ObjectObservation],
    obs_j: list[ObjectObservation],
    threshold: float,
    max_scale_ratio: float = 1.5,
    use_symmetric: bool = False,
    top_k: int = 1,
) -> list[ObjectMatch]:
    """Hungarian assignment on the distances of admissible pairs; the ``top_k`` matches under
    ``threshold`` with the most NOC points (top-1 beats top-2 at low overlap in the paper)."""
    ia = [k for k, o in enumerate(obs_i) if use_symmetric or o.symmetry == "none"]
    ib = [k for k, o in enumerate(obs_j) if use_symmetric or o.symmetry == "none"]
    if not ia or not ib:
        return []
    big = 1e6
    cost = np.full((len(ia), len(ib)), big)
    for r, a in enumerate(ia):
        for c, b in enumerate(ib):
            if admissible(obs_i[a], obs_j[b], max_scale_ratio):
                cost[r, c] = distance(obs_i[a], obs_j[b])
    rows, cols = linear_sum_assignment(cost)
    found = [
        ObjectMatch(ia[r], ib[c], float(cost[r, c]), min(obs_i[ia[r]].n_points, obs_j[ib[c]].n_points))
        for r, c in zip(rows, cols)
        if cost[r, c] < threshold
    ]
    found.sort(key=lambda m: (-m.points, m.distance))
    return found[:top_k]
