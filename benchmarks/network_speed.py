"""Inference speed of the release-sized networks (random weights: speed does not depend on them).

    python3 benchmarks/network_speed.py --frames 5

NOC network: three ResNet-50-FPN backbones at 640x480 with the release's thresholds, except the score
threshold at 0 so the mask and NOC heads always run (random weights still leave few detections after
NMS: the head time per extra detection is small next to the backbones). Identification network:
four ResNet-18 trunks on a batch of 224x224 crops. Results: benchmarks/results/network_speed.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

from omslam.objects.idnet import IDNet
from omslam.objects.nocnet import NOCNet, NOCNetConfig, count_parameters
from omslam.objects.preprocess import noc_inputs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--detections", type=int, default=8)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    dev = torch.device(args.device)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    noc = NOCNet(dataclasses.replace(NOCNetConfig(), score_threshold=0.0)).eval().to(dev)
    idn = IDNet().eval().to(dev)
    color = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 4.0, (480, 640)).astype(np.float32)
    t0 = time.perf_counter()
    x = noc_inputs(color, depth)
    prep_s = time.perf_counter() - t0
    x = {k: v.to(dev) for k, v in x.items()}
    times, id_times = [], []
    with torch.no_grad():
        noc([x])  # warm-up
        for _ in range(args.frames):
            t0 = time.perf_counter()
            d = noc([x])[0]
            if dev.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
        crop = torch.rand(args.detections, 3, 224, 224, device=dev)
        mask = torch.rand(args.detections, 1, 224, 224, device=dev) > 0.5
        idn(crop, crop, mask)
        for _ in range(args.frames):
            t0 = time.perf_counter()
            idn(crop, crop, mask)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            id_times.append(time.perf_counter() - t0)
    out = {
        "date": str(date.today()),
        "device": str(dev),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "torch_threads": torch.get_num_threads(),
        "noc_parameters": count_parameters(noc),
        "id_parameters": count_parameters(idn),
        "preprocess_s": prep_s,
        "noc_s_per_frame_median": float(np.median(times)),
        "detections": int(len(d["boxes"])),
        "id_s_per_batch_median": float(np.median(id_times)),
        "id_batch": args.detections,
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
    }
    print(json.dumps(out, indent=2))
    dst = Path(__file__).parent / "results" / "network_speed.json"
    dst.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
