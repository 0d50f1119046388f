"""omslam fuse: frames per second and peak memory of both integrators, and the accuracy of the
mesh fused along omslam's trajectory against the mesh fused along the ground truth.

    python3 benchmarks/fuse_speed.py ../shared/data/tum/fr3_cabinet58 /tmp/omslam-scaling/walk \
        --run /tmp/omslam-robust/fr3_cabinet58

Each fusion runs in its own process (`omslam fuse`), peak RSS from ru_maxrss of that child.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path


def fuse(args: list[str]) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    cp = subprocess.run([sys.executable, "-m", "omslam", "fuse", *args], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if cp.returncode != 0:
        return {"error": cp.stderr.strip().splitlines()[-1] if cp.stderr else "failed"}
    return {"wall_s": wall, "peak_rss_mb": max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sequences", type=Path, nargs="+")
    ap.add_argument("--run", type=Path, default=None, help="an omslam run folder to score against ground truth")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seq in args.sequences:
            for integ in ("scalable", "vbg"):
                out = Path(tmp) / f"{seq.name}-{integ}.ply"
                r = fuse(
                    [
                        str(seq),
                        "--trajectory",
                        str(seq / "groundtruth.txt"),
                        "--out",
                        str(out),
                        "--integrator",
                        integ,
                        "--voxel",
                        "0.01",
                        "--depth-max",
                        "3.0",
                    ]
                )
                if "error" not in r:
                    rep = json.loads(out.with_name(out.stem + "_report.json").read_text())
                    r.update(
                        frames=rep["frames_fused"], vertices=rep["vertices"], fps=rep["frames_fused"] / r["wall_s"]
                    )
                rows.append({"sequence": seq.name, "integrator": integ, **r})
                print(json.dumps(rows[-1]), flush=True)
        acc = None
        if args.run:
            out = Path(tmp) / "run.ply"
            r = fuse([str(args.run), "--out", str(out), "--compare-gt", "--voxel", "0.02"])
            if "error" not in r:
                acc = json.loads(out.with_name(out.stem + "_report.json").read_text())["accuracy"]
            print(json.dumps(acc), flush=True)
    (Path(__file__).parent / "results" / "fuse_speed.json").write_text(
        json.dumps({"date": str(date.today()), "rows": rows, "run_vs_gt": acc}, indent=2)
    )


if __name__ == "__main__":
    main()
