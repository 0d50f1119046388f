"""The loop-closure budget (graph.loop_enough): ATE, pairs registered and loop closures kept for
each budget, on the wide-gap sequences (benchmarks/wide_gaps.py).

    python3 benchmarks/loop_budget.py --work /tmp/omslam-budget [--enough 0,2,3,4] [--only cab58-s1,walk-1hz]

For each sequence the full run (budget 0: every candidate) goes first into a fresh folder; every
budget then runs in a copy of that folder, so its pairs come from the pair cache and the budget
changes only which pairs are used: the ATE and counts are exact, the time is not (a fresh run with
the budget, timed, is `omslam run ... --loop-enough N` into an empty folder). ``recall`` is the
share of the full run's accepted loop closures that the budgeted run also accepts.
Results: benchmarks/results/loop-budget.json.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
from datetime import date
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from wide_gaps import TUM, data_for, stride_start  # noqa: E402


def accepted_loops(out: Path) -> set[tuple[int, int]]:
    with (out / "edges.csv").open() as fh:
        return {
            (int(r["i"]), int(r["j"]))
            for r in csv.DictReader(fh)
            if r["accepted"] == "1" and r["context"] != "odometry"
        }


def run(data: Path, stride: int, start: int, out: Path, enough: int, matcher: str) -> dict:
    cmd = [sys.executable, "-m", "omslam", "run", str(data), "--no-mesh"]
    cmd += ["--stride", str(stride), "--start", str(start)]
    cmd += ["--matcher", matcher, "--out", str(out), "--loop-enough", str(enough)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    s = json.loads((out / "report.json").read_text())["summary"]
    return {
        "ate_cm": None if s["ate_rmse_m"] is None else 100 * s["ate_rmse_m"],
        "registered": f"{s['registered']}/{s['frames']}",
        "pairs": s["pairs_tried"],
        "loop_candidates": s["loop_candidates"],
        "loops_skipped": s.get("loops_skipped", 0),
        "loops_kept": s["loops_kept"],
        "seconds": s["timings"]["total"],
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, default=Path("/tmp/omslam-budget"))
    ap.add_argument("--enough", default="0,2,3,4")
    ap.add_argument("--only", default="cab58-s1,cab58-s2,sweep-1hz,walk-1hz")
    ap.add_argument("--matcher", default="aliked")
    args = ap.parse_args()
    rows = []
    for name in args.only.split(","):
        data, (stride, start) = data_for(name, args.work, TUM), stride_start(name)
        full = args.work / name / "enough-0"
        shutil.rmtree(full, ignore_errors=True)
        base = run(data, stride, start, full, 0, args.matcher)
        reference = accepted_loops(full)
        rows.append({"sequence": name, "enough": 0, **base, "recall": 1.0, "fresh": True})
        print(json.dumps(rows[-1]), flush=True)
        for enough in (int(k) for k in args.enough.split(",") if int(k) > 0):
            out = args.work / name / f"enough-{enough}"
            shutil.rmtree(out, ignore_errors=True)
            shutil.copytree(full, out)
            row = run(data, stride, start, out, enough, args.matcher)
            recall = len(accepted_loops(out) & reference) / max(1, len(reference))
            rows.append({"sequence": name, "enough": enough, **row, "recall": round(recall, 3), "fresh": False})
            print(json.dumps(rows[-1]), flush=True)
    dst = Path(__file__).parent / "results" / "loop-budget.json"
    dst.write_text(json.dumps({"date": str(date.today()), "cpus": os.cpu_count(), "rows": rows}, indent=2))
    print("wrote", dst)


if __name__ == "__main__":
    main()
