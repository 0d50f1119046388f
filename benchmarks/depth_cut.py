"""The 4 m depth cut (registration.max_depth, #17 item 3) against no cut (10 m, beyond what TUM's
sensor gives), on real TUM pairs with ALIKED + LightGlue: pose error of close pairs, and correct /
wrong registrations at wide gaps (4 and 8 frames on fr3_cabinet58, 15 deg / 30 cm as correct).

    python3 benchmarks/depth_cut.py ../shared/data/tum/fr3_cabinet58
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

REPO = Path(__file__).resolve().parents[1]
FEATURES = FeatureConfig("aliked")


def evaluate(seq, feats, pairs, conf, features: FeatureConfig = FEATURES) -> dict:
    fds = {k: prepare_frame(seq[k], feats[k], conf) for k in sorted({k for p in pairs for k in p})}
    errs, correct, wrong = [], 0, 0
    for a, b in pairs:
        r = register_pair(fds[a], fds[b], features, conf)
        if r.success:
            dt, dr = pose_error(r.T_ij, relative(fds[a].frame.pose, fds[b].frame.pose))
            errs.append(dt)
            ok = dt <= 30 and dr <= 15
            correct, wrong = correct + ok, wrong + (not ok)
    e = np.array(errs)
    return {
        "pairs": len(pairs),
        "correct": correct,
        "wrong": wrong,
        "median_cm": float(np.median(e)) if len(e) else None,
        "mean_cm_of_correct": float(e[e <= 30].mean()) if (e <= 30).any() else None,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("fr3", type=Path)
    args = ap.parse_args()
    fr1 = open_sequence(REPO / "data" / "tum" / "fr1_desk9")
    fr3 = open_sequence(args.fr3)
    sets = {
        "fr1_desk9, 10 pairs 2-8 frames apart": (fr1, [(a, b) for a in range(0, 9, 2) for b in range(a + 2, 9, 2)]),
        "fr3_cabinet58, 30 pairs 1-3 apart": (fr3, [(a, b) for a in range(12) for b in range(a + 1, min(a + 4, 12))]),
        "fr3_cabinet58, gaps 4 and 8": (fr3, [(i, i + g) for g in (4, 8) for i in range(len(fr3) - g)]),
    }
    variants = {
        "cut at 4 m (default)": RegistrationConfig(),
        "no cut (10 m)": replace(RegistrationConfig(), max_depth=10.0),
    }
    out = {"date": str(date.today()), "rows": []}
    for sname, (seq, pairs) in sets.items():
        feats = {k: extract(seq[k].color, FEATURES) for k in sorted({k for p in pairs for k in p})}
        for vname, conf in variants.items():
            row = {"set": sname, "variant": vname, **evaluate(seq, feats, pairs, conf)}
            out["rows"].append(row)
            print(json.dumps(row), flush=True)
    (Path(__file__).parent / "results" / "depth_cut.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
