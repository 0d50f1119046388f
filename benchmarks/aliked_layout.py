"""ALIKED's extraction time per frame in each memory layout, and how far the features differ.

python3 benchmarks/aliked_layout.py --data ../shared/data/tum/fr3_cabinet58 --frames 12

The two layouts run one frame after the other (A B A B ...), so that a machine whose speed drifts
during the run slows both alike. Writes benchmarks/results/aliked_layout.json.
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

from omslam.config import FeatureConfig
from omslam.data import open_sequence
from omslam.features import extract, extractor_settings

LAYOUTS = ("contiguous", "channels_last")


def same_keypoints(a, b) -> tuple[int, float, float]:
    """How many of a's keypoints b has within 1e-3 px, and the largest score and descriptor
    difference of those."""
    d = np.linalg.norm(a.keypoints[:, None] - b.keypoints[None], axis=2)
    near = d.argmin(1)
    hit = d[np.arange(len(a)), near] < 1e-3
    if not hit.any():
        return 0, 0.0, 0.0
    score = float(np.abs(a.scores[hit] - b.scores[near[hit]]).max())
    return int(hit.sum()), score, float(np.abs(a.descriptors[hit] - b.descriptors[near[hit]]).max())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=12)
    args = ap.parse_args()
    seq = open_sequence(args.data)
    step = max(1, len(seq) // args.frames)
    frames = [seq[k].color for k in range(0, len(seq), step)][: args.frames]
    conf = FeatureConfig(extractor="aliked")
    # the module, not the function of the same name that omslam.features exports
    ex = importlib.import_module("omslam.features.extract")

    def run(layout: str, color):
        settings = dict(extractor_settings(conf), layout=layout)
        t0 = time.perf_counter()
        f = ex._EXTRACT["aliked"](color, settings)
        return f, time.perf_counter() - t0

    for layout in LAYOUTS:  # the networks built and warmed up outside the timing
        run(layout, frames[0])
    seconds = {layout: [] for layout in LAYOUTS}
    agreement = []
    for color in frames:
        out = {}
        for layout in LAYOUTS:
            out[layout], dt = run(layout, color)
            seconds[layout].append(dt)
        agreement.append(same_keypoints(out["contiguous"], out["channels_last"]) + (len(out["contiguous"]),))
    rows = {
        "data": str(args.data),
        "frames": len(frames),
        "size": list(frames[0].shape[:2][::-1]),
        "torch_threads": torch.get_num_threads(),
        "seconds_per_frame": {k: float(np.mean(v)) for k, v in seconds.items()},
        "keypoints_same": [a[0] for a in agreement],
        "keypoints": [a[3] for a in agreement],
        "largest_score_difference": max(a[1] for a in agreement),
        "largest_descriptor_difference": max(a[2] for a in agreement),
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads",
        "date": str(date.today()),
        "default_layout": extractor_settings(conf)["layout"],
        "default_keypoints": len(extract(frames[0], conf)),
    }
    (Path(__file__).parent / "results" / "aliked_layout.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
