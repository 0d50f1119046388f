"""Pose recall on a TUM sequence for frame gaps 1, 2, 4, 8, per matcher, and time per pair by stage.

    python3 benchmarks/pairs_gaps.py ../shared/data/tum/fr3_cabinet58 --matchers aliked,disk,sift

Writes benchmarks/results/pairs_gaps-<sequence>.json; BENCHMARKS.md quotes it.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from omslam.config import preset
from omslam.data import open_sequence
from omslam.pipeline.pairs import PairSpec, run_pairs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data", type=Path)
    ap.add_argument("--matchers", default="aliked,disk,sift")
    ap.add_argument("--gaps", default="1,2,4,8")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/omslam-bench-cache"))
    args = ap.parse_args()
    n = len(open_sequence(args.data))
    gaps = [int(g) for g in args.gaps.split(",")]
    out = {
        "data": str(args.data),
        "frames": n,
        "date": str(date.today()),
        "machine": platform.processor() or platform.machine(),
        "cpus": __import__("os").cpu_count(),
        "results": {},
    }
    seq = open_sequence(args.data)
    for m in args.matchers.split(","):
        conf = preset("tum")
        conf.features.extractor = m
        from omslam.features import extract

        ec = conf.features
        extract(seq[0].color, ec)  # warm-up: model load
        t0 = time.perf_counter()
        counts = [len(extract(seq[k].color, ec)) for k in range(min(10, n))]
        out.setdefault("extract", {})[m] = {
            "seconds_per_image": (time.perf_counter() - t0) / len(counts),
            "median_keypoints": float(np.median(counts)),
        }
        for g in gaps:
            specs = [PairSpec(None, i, i + g) for i in range(n - g)]
            t0 = time.perf_counter()
            res = run_pairs(conf, args.data, specs, args.cache / args.data.name)
            wall = time.perf_counter() - t0
            stages = {}
            for r in res.records:
                for k, v in r["timings"].items():
                    stages.setdefault(k, []).append(v)
            errs = [(r["trans_err_cm"], r["rot_err_deg"]) for r in res.records if r["success"]]
            row = {
                "pairs": len(specs),
                "registered": sum(r["success"] for r in res.records),
                "recall": res.recall["all"],
                "wall_s": wall,
                "median_stage_s": {k: float(np.median(v)) for k, v in stages.items()},
                "median_err_cm_deg": np.median(errs, axis=0).tolist() if errs else None,
            }
            out["results"][f"{m}/gap{g}"] = row
            print(m, g, json.dumps(row["recall"]), f"{wall:.0f}s", flush=True)
    dst = Path(__file__).parent / "results" / f"pairs_gaps-{args.data.name}.json"
    dst.write_text(json.dumps(out, indent=2))
    print("wrote", dst)


if __name__ == "__main__":
    main()
