"""How omslam run's time grows with sequence length (50 to 500 keyframes) on one synthetic walk.

    python3 benchmarks/scaling.py --frames 500 --matcher sift

The sequence is rendered at 1 fps (0.3 m/s walk); each length is a fresh run (no cache) of
``--max-frames N``; results go to benchmarks/results/scaling-<matcher>.json. Peak RSS is each run's
own (``os.wait4``), the ``omslam run`` process with everything it imported.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

from omslam.synth.generate import SynthConfig, generate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--lengths", default="50,100,200,500")
    ap.add_argument("--matcher", default="sift")
    ap.add_argument("--work", type=Path, default=Path("/tmp/omslam-scaling"))
    ap.add_argument("--label", default="", help="suffix of the results file (scaling-<matcher><label>.json)")
    args = ap.parse_args()
    seq = args.work / "walk"
    if not (seq / "groundtruth.txt").is_file():
        generate(SynthConfig(scene_seed=7, frames=args.frames, fps=1.0, speed=0.3), seq)
    rows = []
    for n in [int(v) for v in args.lengths.split(",")]:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            cmd = [sys.executable, "-m", "omslam", "run", str(seq), "--stride", "1", "--max-frames", str(n)]
            cmd += ["--matcher", args.matcher, "--no-mesh", "--out", f"{tmp}/r"]
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            assert proc.stderr is not None
            err = proc.stderr.read()
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            wall = time.perf_counter() - t0
            rep = json.loads(Path(f"{tmp}/r/report.json").read_text()) if proc.returncode == 0 else {}
        s = rep.get("summary", {})
        rows.append(
            {
                "frames": n,
                "wall_s": wall,
                "pairs": s.get("pairs_tried"),
                "registered": s.get("registered"),
                "unregistered": s.get("unregistered"),
                "ate_rmse_m": s.get("ate_rmse_m"),
                "timings": s.get("timings"),
                "peak_rss_mb": usage.ru_maxrss / 1024,
                "rc": proc.returncode,
                "error": err.strip().splitlines()[-1:] if proc.returncode else None,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    out = {"date": str(date.today()), "cpus": os.cpu_count(), "matcher": args.matcher, "rows": rows}
    (Path(__file__).parent / "results" / f"scaling-{args.matcher}{args.label}.json").write_text(
        json.dumps(out, indent=2)
    )


if __name__ == "__main__":
    main()
