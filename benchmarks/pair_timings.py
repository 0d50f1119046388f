"""Where a run's pair registrations spent their time: the per-part timings every pair result
records (``PairResult.timings``: LightGlue or ratio matching, the Kabsch filter, the Gauss-Newton
solve, ICP, the free-space check), summed and per pair, read from a finished run folder's pair
cache. The timings are those of the run that registered the pairs (a run that reused a cache
shows the first run's).

    python3 benchmarks/pair_timings.py RUN_DIR [RUN_DIR ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def pair_timings(run: Path) -> dict:
    """{part: {"pairs": n, "total_s": s, "per_pair_s": s / n}} over the run's cached pairs."""
    totals: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    files = sorted((run / "cache").glob("pairs/*/*.json"))
    if not files:
        raise SystemExit(f"{run}: no pair cache (cache/pairs/*/*.json) in this folder")
    for f in files:
        for part, seconds in json.loads(f.read_text()).get("timings", {}).items():
            totals[part] += seconds
            counts[part] += 1
    return {
        part: {"pairs": counts[part], "total_s": totals[part], "per_pair_s": totals[part] / counts[part]}
        for part in totals
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    args = ap.parse_args()
    out = {}
    for run in args.runs:
        out[str(run)] = t = pair_timings(run)
        parts = ", ".join(f"{p} {v['per_pair_s']:.3f} s x {v['pairs']}" for p, v in t.items())
        print(f"{run}: {parts}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
