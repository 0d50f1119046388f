"""A rerun's time with and without the refinement read back from the cache (session 21).

Runs ``omslam run`` once into a fresh folder, then reruns it into the same folder (every feature
and pair from the cache) with this checkout and with another (``--old``: a checkout of an omslam
that solves the refinement again on every run), each ``--repeat`` times, and prints the wall
time of each process and the run's own stage times from report.json.

    python benchmarks/rerun_cache.py DATA --out DIR [--old CHECKOUT] [-- omslam run options]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def omslam_run(data: str, out: Path, options: list[str], checkout: Path | None) -> dict:
    # ``python -m`` puts its working folder first on sys.path: run from the checkout whose omslam runs
    where = Path(checkout or Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": str(where)}
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "omslam", "run", str(Path(data).resolve()), "--out", str(out.resolve()), *options]
    subprocess.run(cmd, check=True, env=env, cwd=where, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    summary = json.loads((out / "report.json").read_text())["summary"]
    refinement = summary.get("refinement") or {}
    return {
        "wall_s": round(wall, 2),
        "total_s": round(summary["timings"]["total"], 2),
        "refine_s": round(summary["timings"].get("refine", 0.0), 2),
        "refinement_from_cache": refinement.get("from_cache", False),
        "pairs_cached": summary["pairs_cached"],
        "pairs_tried": summary["pairs_tried"],
        "ate_cm": None if summary["ate_rmse_m"] is None else round(100 * summary["ate_rmse_m"], 3),
        "trajectory": (out / "trajectory.txt").read_text(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--old", type=Path, help="a checkout whose omslam solves the refinement on every run")
    ap.add_argument("--repeat", type=int, default=2)
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    args = ap.parse_args(argv[:cut])
    args.options = argv[cut + 1 :]  # omslam run's options, after --
    if args.out.exists():
        raise SystemExit(f"{args.out}: exists; give a new folder")
    rows = [("fresh", omslam_run(args.data, args.out, args.options, None))]
    for _ in range(args.repeat):
        rows.append(("rerun", omslam_run(args.data, args.out, args.options, None)))
        if args.old is not None:
            rows.append(("rerun, old", omslam_run(args.data, args.out, args.options, args.old)))
    first = rows[0][1]["trajectory"]
    for name, r in rows:
        same = r.pop("trajectory") == first
        print(json.dumps({"run": name, **r, "trajectory_as_fresh": same}))


if __name__ == "__main__":
    main()
