"""Rendering speed and memory of omslam synth at 640x480 (frames per second, peak RSS).

python3 benchmarks/synth_speed.py --frames 60
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from datetime import date
from pathlib import Path

from omslam.synth.generate import SynthConfig, generate


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    rows = {}
    for clean in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            generate(SynthConfig(scene_seed=0, frames=args.frames, fps=30.0, clean=clean), Path(tmp) / "s")
            dt = time.perf_counter() - t0
        rows["clean" if clean else "noisy"] = {"frames": args.frames, "seconds": dt, "fps": args.frames / dt}
        print(rows)
    rows["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rows["date"] = str(date.today())
    (Path(__file__).parent / "results" / "synth_speed.json").write_text(json.dumps(rows, indent=2))
    print(rows)


if __name__ == "__main__":
    main()
