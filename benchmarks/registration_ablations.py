"""Ablations behind three registration choices, on real TUM pairs (ALIKED + LightGlue):

1. the residual-rejection schedule (the paper's single 15 cm vs 15 -> 10 -> 5 cm);
2. ICP: off, trusted blindly (the release), or kept only inside the keypoint pose's confidence region;
3. the free-space check: violating fractions of correct vs wrong poses (fr3 gaps 4 and 8, check off).

    python3 benchmarks/registration_ablations.py ../shared/data/tum/fr3_cabinet58
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np

from omslam.config import FeatureConfig, RegistrationConfig
from omslam.data import open_sequence
from omslam.features import extract
from omslam.geometry import pose_error, relative
from omslam.registration.pairwise import prepare_frame, register_pair
from omslam.registration.verify import check_pose

REPO = Path(__file__).resolve().parents[1]


def frames(seq, ks, conf):
    fc = FeatureConfig("aliked")
    return {k: prepare_frame(seq[k], extract(seq[k].color, fc), conf) for k in ks}


def errors(fds, pairs, conf):
    out = []
    for a, b in pairs:
        r = register_pair(fds[a], fds[b], FeatureConfig("aliked"), conf)
        if r.success:
            out.append(pose_error(r.T_ij, relative(fds[a].frame.pose, fds[b].frame.pose)))
    e = np.array(out)
    return {
        "registered": len(out),
        "pairs": len(pairs),
        "mean_cm": float(e[:, 0].mean()),
        "mean_deg": float(e[:, 1].mean()),
        "median_cm": float(np.median(e[:, 0])),
        "max_cm": float(e[:, 0].max()),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("fr3", type=Path)
    args = ap.parse_args()
    base = RegistrationConfig(max_free_space_violation=1.0)
    fr1 = open_sequence(REPO / "data" / "tum" / "fr1_desk9")
    fr3 = open_sequence(args.fr3)
    sets = {
        "fr1_desk9 (10 pairs, 2-8 frames apart)": (fr1, [(a, b) for a in range(0, 9, 2) for b in range(a + 2, 9, 2)]),
        "fr3_cabinet58 (30 pairs, 1-3 keyframes apart)": (
            fr3,
            [(a, b) for a in range(12) for b in range(a + 1, min(a + 4, 12))],
        ),
    }
    variants = {
        "reject 15 cm (paper)": replace(base, gn_reject=(0.15,), icp=False),
        "reject 15/10/5 cm": replace(base, icp=False),
        "reject 15/10/5 + ICP blindly": replace(
            base, icp_keypoint_noise=10.0, icp_max_shift_m=10.0, icp_max_shift_deg=180.0, icp_min_fitness=0.0
        ),
        "reject 15/10/5 + ICP gated (default)": base,
    }
    out = {"date": str(date.today()), "ablations": {}}
    for sname, (seq, pairs) in sets.items():
        ks = sorted({k for p in pairs for k in p})
        fds = frames(seq, ks, base)
        for vname, conf in variants.items():
            res = errors(fds, pairs, conf)
            out["ablations"][f"{sname} | {vname}"] = res
            print(sname, "|", vname, json.dumps(res), flush=True)
    # free-space check on wide gaps, where wrong poses occur
    n = len(fr3)
    pairs = [(i, i + g) for g in (4, 8) for i in range(n - g)]
    fds = frames(fr3, range(n), base)
    rows = []
    for a, b in pairs:
        r = register_pair(fds[a], fds[b], FeatureConfig("aliked"), base)
        if not r.success:
            continue
        dt, dr = pose_error(r.T_ij, relative(fds[a].frame.pose, fds[b].frame.pose))
        v = check_pose(r.T_ij, fds[a].frame.depth, fds[b].frame.depth, fr3.K, base.max_depth).violating
        rows.append((dt <= 30 and dr <= 15, v))
    good = np.array([v for ok, v in rows if ok])
    bad = np.array([v for ok, v in rows if not ok])
    fs = {"correct": len(good), "wrong": len(bad)}
    for thr in (0.05, 0.10, 0.15, 0.20, 0.30):
        fs[f"kept_correct@{thr}"] = float((good <= thr).mean()) if len(good) else None
        fs[f"kept_wrong@{thr}"] = float((bad <= thr).mean()) if len(bad) else None
    out["free_space"] = fs
    print(json.dumps(fs), flush=True)
    (Path(__file__).parent / "results" / "registration_ablations.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
