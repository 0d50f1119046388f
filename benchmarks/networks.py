"""Train CPU-sized NOC and identification networks on synthetic rooms, evaluate them on held-out
rooms, and register held-out synthetic pairs with them versus keypoints only.

    python3 benchmarks/networks.py --train-scenes 8 --noc-iterations 900 --id-iterations 150 --id-lr 1e-4

Training rooms: omslam synth seeds 200.. (walk, 2 fps, 640x480, noise on); held-out rooms: seeds
100.. with pairs.txt (the rooms of benchmarks/objects_pairs.py). Everything is cached in --work
(rendered rooms, checkpoints: a rerun resumes training). Results:
benchmarks/results/networks-id-lr<lr>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

import torch
from objects_pairs import read_pairs  # benchmarks/ is on sys.path when run

from omslam.config import preset
from omslam.objects import checkpoints
from omslam.objects.dataset import open_dataset
from omslam.objects.evaluate import evaluate_id, evaluate_noc
from omslam.objects.training import TRAIN_PRESETS, train
from omslam.pipeline.pairs import recall, run_pairs
from omslam.synth.generate import SynthConfig, generate


def render(root: Path, conf: SynthConfig) -> Path:
    if not (root / "synth.json").is_file():
        generate(conf, root)
    return root


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--train-scenes", type=int, default=6)
    ap.add_argument("--train-frames", type=int, default=40)
    ap.add_argument("--test-scenes", type=int, default=2)
    ap.add_argument("--test-frames", type=int, default=80)
    ap.add_argument("--pairs-per-bin", type=int, default=10)
    ap.add_argument("--noc-iterations", type=int, default=600)
    ap.add_argument("--id-iterations", type=int, default=150)
    ap.add_argument("--id-lr", type=float, default=1e-4)
    ap.add_argument("--noc-name", default="noc", help="Folder name of the NOC run in --work (resumed if present).")
    ap.add_argument("--matcher", default="aliked")
    ap.add_argument("--work", type=Path, default=Path("/tmp/omslam-networks-bench"))
    ap.add_argument("--skip-pairs", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    out = {
        "date": str(date.today()),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
        f"{'CUDA ' + torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'CPU only'}",
        "args": {k: str(v) for k, v in vars(args).items()},
    }
    t0 = time.perf_counter()
    train_roots = [
        render(args.work / f"train{s}", SynthConfig(scene_seed=200 + s, frames=args.train_frames, fps=2.0, speed=0.4))
        for s in range(args.train_scenes)
    ]
    test_roots = [
        render(
            args.work / f"test{s}",
            SynthConfig(scene_seed=100 + s, frames=args.test_frames, fps=2.0, speed=0.4, pairs=args.pairs_per_bin),
        )
        for s in range(args.test_scenes)
    ]
    out["render_s"] = time.perf_counter() - t0
    train_ds, test_ds = open_dataset(train_roots), open_dataset(test_roots)
    out["train_frames"], out["test_frames"] = len(train_ds), len(test_ds)

    runs = {}
    folders = {"noc": args.work / args.noc_name, "objectid": args.work / f"objectid-lr{args.id_lr:g}"}
    for network, iters in (("noc", args.noc_iterations), ("objectid", args.id_iterations)):
        conf = replace(TRAIN_PRESETS[f"{network}-cpu"], iterations=iters, val_every=10**9, save_every=50)
        if network == "objectid":
            conf = replace(conf, lr=args.id_lr)
        folder = folders[network]
        t1 = time.perf_counter()
        res = train(conf, train_ds, folder, resume=True)
        losses = [h["loss"] for h in res["history"] if "loss" in h]
        k = max(1, len(losses) // 10)
        runs[network] = {
            "iterations": res["step"],
            "train_s_this_call": time.perf_counter() - t1,
            "loss_first_10pct": sum(losses[:k]) / k,
            "loss_last_10pct": sum(losses[-k:]) / k,
            "config": conf.to_dict(),
        }
        print(network, json.dumps({k: v for k, v in runs[network].items() if k != "config"}), flush=True)
    out["training"] = runs

    noc_net, _ = checkpoints.load_noc(folders["noc"] / "model.pth")
    id_net, _ = checkpoints.load_id(folders["objectid"] / "model.pth")
    torch.manual_seed(0)
    t1 = time.perf_counter()
    out["noc_eval"] = evaluate_noc(noc_net, test_ds, frames=40)
    out["noc_eval_s"] = time.perf_counter() - t1
    out["noc_eval_train"] = evaluate_noc(noc_net, train_ds, frames=20)
    out["id_eval"] = evaluate_id(id_net, test_ds, pairs=100, min_gap=3, min_pixels=100)
    out["id_eval_train"] = evaluate_id(id_net, train_ds, pairs=50, min_gap=3, min_pixels=100)
    print("noc held-out", json.dumps(out["noc_eval"]), flush=True)
    print("id held-out", json.dumps(out["id_eval"]), flush=True)

    if not args.skip_pairs:
        variants = {
            "keypoints": ("none", True),
            "keypoints+objects (network)": ("network", True),
            "objects only (network)": ("network", False),
            "keypoints+objects (gt)": ("gt", True),
        }
        out["pairs"] = {}
        for name, (source, keypoints) in variants.items():
            conf = preset("tum")
            conf.features.extractor = args.matcher
            conf.objects.source = source
            conf.registration.use_keypoints = keypoints
            conf.objects.noc_weights = str(folders["noc"] / "model.pth")
            conf.objects.id_weights = str(folders["objectid"] / "model.pth")
            records, t1 = [], time.perf_counter()
            for root in test_roots:
                res = run_pairs(conf, root, read_pairs(root), args.work / "cache" / root.name)
                records += res.records
            out["pairs"][name] = {
                "recall": recall(records),
                "seconds": time.perf_counter() - t1,
                "used_objects": sum(r["used_objects"] for r in records),
                "pairs": len(records),
            }
            print(
                name,
                json.dumps(out["pairs"][name]["recall"]),
                "used objects",
                out["pairs"][name]["used_objects"],
                flush=True,
            )
    suffix = "" if args.noc_name == "noc" else f"-{args.noc_name}"
    dst = Path(__file__).parent / "results" / f"networks-id-lr{args.id_lr:g}{suffix}.json"
    dst.write_text(json.dumps(out, indent=2))
    print("wrote", dst)


if __name__ == "__main__":
    main()
