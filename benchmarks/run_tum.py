"""ATE and wall time of omslam run and two baselines on the same frames, each in its own process.

Methods: omslam[:matcher], omslam+objects[:matcher] (ground-truth objects of omslam synth data),
o3d-odometry, o3d-multiway.

    python3 benchmarks/run_tum.py ../shared/data/tum/fr3_cabinet58 --stride 1
    python3 benchmarks/run_tum.py ../shared/data/tum/fr1_desk9 --stride 1

Peak memory is the process's maximum resident set (ru_maxrss). Results go to
benchmarks/results/run-<sequence>-<stride>.json; BENCHMARKS.md quotes them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

HERE = Path(__file__).resolve().parent


def one(method: str, data: Path, stride: int, out: Path, extra: list[str]) -> dict:
    """Run in this process (called by the child)."""
    from omslam.data import open_sequence
    from omslam.evaluation.pipeline import evaluate
    from omslam.trajectory import Trajectory, read_tum

    t0 = time.perf_counter()
    if method.startswith("omslam"):
        from omslam.pipeline.configure import build_config
        from omslam.pipeline.outputs import write_run_folder
        from omslam.pipeline.run import run

        matcher = method.split(":")[1] if ":" in method else None
        objects = "gt" if method.startswith("omslam+objects") else None
        conf = build_config(data, "tum", stride=stride, **{"features.extractor": matcher, "objects.source": objects})
        s = write_run_folder(run(conf, open_sequence(data), out), out)
        est = read_tum(out / "trajectory.txt")
        extra_info = {"pairs": s.pairs_tried, "loops_kept": s.loops_kept, "timings": s.timings}
    else:
        sys.path.insert(0, str(HERE))
        import baselines

        seq = open_sequence(data).subsample(stride)
        poses = {"o3d-odometry": baselines.o3d_odometry, "o3d-multiway": baselines.o3d_multiway}[method](seq)
        est = Trajectory.from_poses(seq.timestamps, poses)
        extra_info = {}
    wall = time.perf_counter() - t0
    d, _, _ = evaluate(est, read_tum(data / "groundtruth.txt"))
    return {
        "method": method,
        "ate_rmse_m": d["ate_m"]["rmse"],
        "matched": d["ate_m"]["count"],
        "wall_s": wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        **extra_info,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data", type=Path)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--methods", default="omslam,o3d-odometry,o3d-multiway")
    ap.add_argument("--child", default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(one(args.child, args.data, args.stride, args.out, [])))
        return
    rows = []
    for m in args.methods.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            cp = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    str(args.data),
                    "--stride",
                    str(args.stride),
                    "--child",
                    m,
                    "--out",
                    str(Path(tmp) / "run"),
                ],
                capture_output=True,
                text=True,
            )
            if cp.returncode != 0:
                print(cp.stderr[-2000:], file=sys.stderr)
                rows.append({"method": m, "error": cp.stderr.strip().splitlines()[-1] if cp.stderr else "failed"})
                continue
            rows.append(json.loads(cp.stdout.strip().splitlines()[-1]))
            print(json.dumps(rows[-1]), flush=True)
    res = {
        "data": str(args.data),
        "stride": args.stride,
        "date": str(date.today()),
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
        "rows": rows,
    }
    dst = HERE / "results" / f"run-{args.data.name}-{args.stride}.json"
    dst.write_text(json.dumps(res, indent=2))
    print("wrote", dst)


if __name__ == "__main__":
    main()
