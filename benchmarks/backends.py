"""The pose-graph back ends side by side on exactly the same edges: GTSAM (GNC, the default) and
Open3D's global_optimization with the paper's settings (`--backend open3d`).

    python3 benchmarks/backends.py --work /tmp/omslam-backends [--reuse /tmp/omslam-budget]

Per sequence (the wide-gap set of benchmarks/wide_gaps.py plus fr1_desk9), the GTSAM run goes
first into a fresh folder (or a copy of ``--reuse``/<sequence>/enough-0, a finished run of the
same sequence and settings, whose pairs are then cached); the Open3D run goes into a copy of it, so
both back ends see the same registered pairs and edge decisions. Results:
benchmarks/results/backends.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from datetime import date
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from wide_gaps import TUM, data_for, stride_start  # noqa: E402

FR1 = Path(__file__).resolve().parents[1] / "data" / "tum" / "fr1_desk9"


def run(data: Path, stride: int, start: int, out: Path, backend: str) -> dict:
    cmd = [sys.executable, "-m", "omslam", "run", str(data), "--no-mesh"]
    cmd += ["--stride", str(stride), "--start", str(start)]
    subprocess.run([*cmd, "--out", str(out), "--backend", backend], check=True, capture_output=True, text=True)
    s = json.loads((out / "report.json").read_text())["summary"]
    return {
        "ate_cm": None if s["ate_rmse_m"] is None else 100 * s["ate_rmse_m"],
        "loops_kept": s["loops_kept"],
        "rejected": s["loops_rejected"],
        "graph_s": s["timings"]["graph"],
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, default=Path("/tmp/omslam-backends"))
    ap.add_argument("--reuse", type=Path, default=None)
    ap.add_argument("--only", default="cab58-s1,cab58-s2,sweep-1hz,walk-1hz,fr1_desk9-s2")
    args = ap.parse_args()
    rows = []
    for name in args.only.split(","):
        data = FR1 if name.startswith("fr1_desk9") else data_for(name, args.work, TUM)
        stride, start = (2, 0) if name == "fr1_desk9-s2" else stride_start(name)
        first = args.work / name / "gtsam"
        shutil.rmtree(first, ignore_errors=True)
        if args.reuse is not None and (args.reuse / name / "enough-0" / "cache").is_dir():
            shutil.copytree(args.reuse / name / "enough-0", first)
        rows.append({"sequence": name, "backend": "gtsam", **run(data, stride, start, first, "gtsam")})
        print(json.dumps(rows[-1]), flush=True)
        second = args.work / name / "open3d"
        shutil.rmtree(second, ignore_errors=True)
        shutil.copytree(first, second)
        rows.append({"sequence": name, "backend": "open3d", **run(data, stride, start, second, "open3d")})
        print(json.dumps(rows[-1]), flush=True)
    dst = Path(__file__).parent / "results" / "backends.json"
    dst.write_text(json.dumps({"date": str(date.today()), "cpus": os.cpu_count(), "rows": rows}, indent=2))
    print("wrote", dst)


if __name__ == "__main__":
    main()
