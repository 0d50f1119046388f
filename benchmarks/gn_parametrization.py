"""Euler XYZ (the paper's) vs Lie-algebra updates in omslam's LM solver: iterations to converge,
final cost and time, from perturbed starts on real keypoint correspondences (TUM fr1_desk9 and
fr3_cabinet6 pairs, after the Kabsch filter) and with an object block on synthetic data.

    python3 benchmarks/gn_parametrization.py
"""

from __future__ import annotations

import json
import time
from datetime import date
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from omslam.config import FeatureConfig
from omslam.data import open_sequence
from omslam.features import extract, match
from omslam.geometry import make_pose
from omslam.geometry.kabsch import kabsch_filter
from omslam.registration.energy import KeypointBlock, PoseVariable, Problem
from omslam.registration.lifting import lift_matches

REPO = Path(__file__).resolve().parents[1]


def correspondences():
    out = []
    fc = FeatureConfig("aliked")
    for name, pairs in (
        ("fr1_desk9", [(0, 2), (0, 4), (2, 6), (4, 8)]),
        ("fr3_cabinet6", [(0, 1), (1, 2), (2, 3), (3, 4)]),
    ):
        seq = open_sequence(REPO / "data" / "tum" / name)
        feats = {}
        for a, b in pairs:
            for k in (a, b):
                if k not in feats:
                    feats[k] = (seq[k], extract(seq[k].color, fc))
            (fa, ea), (fb, eb) = feats[a], feats[b]
            m, _ = match(ea, eb, fc)
            p_i, p_j, _ = lift_matches(ea.keypoints, eb.keypoints, m, fa.depth, fb.depth, fa.K)
            k = kabsch_filter(p_j, p_i, 0.2)
            if k.success:
                out.append((f"{name} {a}-{b}", p_i[k.inliers], p_j[k.inliers], k.T))
    return out


def main():
    rng = np.random.default_rng(0)
    rows = {"euler": [], "lie": []}
    for name, p_i, p_j, T in correspondences():
        for _trial in range(5):
            d = make_pose(
                Rotation.from_rotvec(rng.normal(scale=0.15, size=3)).as_matrix(), rng.normal(scale=0.1, size=3)
            )
            start = T @ d
            for rot in rows:
                prob = Problem()
                prob.add_variable("camera", PoseVariable(start, rot))
                prob.add_block(KeypointBlock(p_i, p_j))
                t0 = time.perf_counter()
                rep = prob.solve(iterations=100)
                dt = time.perf_counter() - t0
                err = np.abs(prob.variables["camera"].matrix - T).max()
                rows[rot].append(
                    {
                        "pair": name,
                        "iterations": rep.iterations,
                        "final_cost": rep.final_cost,
                        "seconds": dt,
                        "max_abs_diff_to_kabsch": float(err),
                    }
                )
    summary = {
        rot: {
            "median_iterations": float(np.median([r["iterations"] for r in v])),
            "max_iterations": int(max(r["iterations"] for r in v)),
            "median_seconds": float(np.median([r["seconds"] for r in v])),
            "converged_to_kabsch": float(np.mean([r["max_abs_diff_to_kabsch"] < 1e-6 for r in v])),
            "runs": len(v),
        }
        for rot, v in rows.items()
    }
    print(json.dumps(summary, indent=2))
    (Path(__file__).parent / "results" / "gn_parametrization.json").write_text(
        json.dumps({"date": str(date.today()), "summary": summary, "runs": rows}, indent=2)
    )


if __name__ == "__main__":
    main()
