"""Which loop-closure robustness gives the lowest ATE: GNC (TLS) vs Cauchy, Huber, DCS and none.

    python3 benchmarks/robust_kernels.py ../shared/data/tum/fr3_cabinet58 --stride 1

One run registers the pairs; the others reuse its cached pair results, so only the graph differs.
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import date
from pathlib import Path

from omslam.data import open_sequence
from omslam.pipeline.configure import build_config
from omslam.pipeline.outputs import write_run_folder
from omslam.pipeline.run import run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data", type=Path)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--matcher", default=None)
    ap.add_argument("--work", type=Path, default=Path("/tmp/omslam-robust"))
    args = ap.parse_args()
    full = open_sequence(args.data)
    rows = []
    for robust in ("gnc", "cauchy", "huber", "dcs", "none"):
        conf = build_config(
            args.data,
            "tum",
            stride=args.stride,
            mesh=False,
            **{"features.extractor": args.matcher, "graph.robust": robust},
        )
        t0 = time.perf_counter()
        s = write_run_folder(run(conf, full, args.work / args.data.name), args.work / args.data.name)
        rows.append(
            {
                "robust": robust,
                "ate_rmse_m": s.ate_rmse_m,
                "loops_kept": s.loops_kept,
                "loops_rejected": s.loops_rejected,
                "graph_s": s.timings["graph"],
                "wall_s": time.perf_counter() - t0,
                "pairs_cached": s.pairs_cached,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    (Path(__file__).parent / "results" / f"robust-{args.data.name}.json").write_text(
        json.dumps({"date": str(date.today()), "data": str(args.data), "rows": rows}, indent=2)
    )


if __name__ == "__main__":
    main()
