"""#17 item 3, the deviations from the ObjectMatch release not measured before, each on the same pairs:

- kabsch: worst-first removal in the Kabsch filter (a tenth of the violators per refit, BundleFusion)
  against the release's all-at-once (every violator per refit): real TUM pairs with ALIKED and SIFT
  (correct / wrong at 15 deg / 30 cm, mean error of the correct ones), and held-out furnished
  synthetic rooms with SIFT, keypoints only (recall by overlap bin).
- object_cut: the 5 cm end of the residual-rejection schedule applied to the NOC residuals of
  imperfect objects (perturbed as in objects_pairs.py) against a floor of 10 cm for them
  (registration.object_reject_floor), keypoints + objects and objects only.
- widening: loop-closure candidates (context "loop", object threshold 0.04) with the object
  thresholds widening when keypoints give nothing (the default) against no widening, perturbed
  objects: the pairs registered correctly and wrongly per bin, since a wrong loop closure is what
  widening risks.

    python3 benchmarks/deviations.py ../shared/data/tum/fr3_cabinet58 [--only kabsch,object_cut,widening]

Synthetic rooms: walk at 2 fps, sensor noise on, furnished rooms 200-203 (not the rooms 100-103 the
object settings were chosen on), rendered into --work as objects_pairs.py does (shared with it).
Results: benchmarks/results/deviations.json.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from datetime import date
from pathlib import Path

from depth_cut import evaluate as evaluate_tum  # benchmarks/ is on sys.path when run
from objects_pairs import read_pairs

from omslam.config import FeatureConfig, RegistrationConfig, RunConfig, preset
from omslam.data import open_sequence
from omslam.features import extract
from omslam.pipeline.pairs import PairSpec, recall, run_pairs
from omslam.synth.generate import SynthConfig, generate
from omslam.synth.overlap import BINS as OVERLAP_BINS

REPO = Path(__file__).resolve().parents[1]
PERTURBED = {"noc_noise": 0.03, "scale_error": 0.1, "wrong_id_rate": 0.1}
SEEDS = (200, 201, 202, 203)


def rooms(work: Path, pairs_per_bin: int) -> list[tuple[Path, list[PairSpec]]]:
    out = []
    for seed in SEEDS:
        root = work / f"furnished-{seed}"
        if not (root / "pairs.txt").is_file():
            generate(
                SynthConfig(
                    scene_seed=seed, frames=120, fps=2.0, speed=0.4, pairs=pairs_per_bin, furniture="furnished"
                ),
                root,
            )
        out.append((root, read_pairs(root)))
    return out


def synthetic(conf: RunConfig, scenes, work: Path, context: str = "pair") -> dict:
    records, t0 = [], time.perf_counter()
    for root, specs in scenes:
        records += run_pairs(conf, root, specs, work / "cache" / root.name, context=context).records
    by_bin = {}
    for name, _, _ in OVERLAP_BINS:
        rs = [r for r in records if r["overlap_bin"] == name]
        ok = [r["success"] and r["rot_err_deg"] <= 15 and r["trans_err_cm"] <= 30 for r in rs]
        by_bin[name] = {
            "pairs": len(rs),
            "correct": sum(ok),
            "wrong": sum(r["success"] and not o for r, o in zip(rs, ok)),
            "used_objects": sum(r["used_objects"] for r in rs),
        }
    return {"recall": recall(records), "by_bin": by_bin, "seconds": time.perf_counter() - t0}


def synth_conf(matcher: str, objects: str, keypoints: bool, perturbed: bool, **registration) -> RunConfig:
    conf = preset("tum")
    conf.features.extractor = matcher
    conf.objects.source = objects
    conf.registration.use_keypoints = keypoints
    for k, v in registration.items():
        setattr(conf.registration, k, v)
    if perturbed:
        for k, v in PERTURBED.items():
            setattr(conf.objects, k, v)
    return conf


def kabsch(fr3: Path, scenes, work: Path, emit) -> None:
    fr1 = open_sequence(REPO / "data" / "tum" / "fr1_desk9")
    cab = open_sequence(fr3)
    sets = {
        "fr1_desk9, 10 pairs 2-8 frames apart": (fr1, [(a, b) for a in range(0, 9, 2) for b in range(a + 2, 9, 2)]),
        "fr3_cabinet58, 30 pairs 1-3 apart": (cab, [(a, b) for a in range(12) for b in range(a + 1, min(a + 4, 12))]),
        "fr3_cabinet58, gaps 4 and 8": (cab, [(i, i + g) for g in (4, 8) for i in range(len(cab) - g)]),
    }
    for matcher in ("aliked", "sift"):
        features = FeatureConfig(matcher)
        for sname, (seq, pairs) in sets.items():
            feats = {k: extract(seq[k].color, features) for k in sorted({k for p in pairs for k in p})}
            for removal in ("worst_first", "all_at_once"):
                conf = replace(RegistrationConfig(), kabsch_removal=removal)
                row = evaluate_tum(seq, feats, pairs, conf, features)
                emit({"study": "kabsch", "set": sname, "matcher": matcher, "removal": removal, **row})
    for removal in ("worst_first", "all_at_once"):
        conf = synth_conf("sift", "none", True, False, kabsch_removal=removal)
        res = synthetic(conf, scenes, work)
        emit({"study": "kabsch", "set": "furnished rooms 200-203", "matcher": "sift", "removal": removal, **res})


def object_cut(scenes, work: Path, emit) -> None:
    for variant, keypoints in (("keypoints+objects (perturbed)", True), ("objects only (perturbed)", False)):
        for floor in (0.0, 0.10):
            conf = synth_conf("sift", "gt", keypoints, True, object_reject_floor=floor)
            res = synthetic(conf, scenes, work)
            emit({"study": "object_cut", "variant": variant, "object_reject_floor": floor, **res})


def widening(scenes, work: Path, emit) -> None:
    # Ground-truth objects carry exact embeddings; only imperfect ones (wrong identities) can match
    # wrongly at a widened threshold.
    for variant, perturbed in (("keypoints+objects (perturbed)", True),):
        for name, steps in (("widening (default)", RegistrationConfig().object_threshold_widening), ("none", ())):
            conf = synth_conf("sift", "gt", True, perturbed, object_threshold_widening=steps)
            res = synthetic(conf, scenes, work, context="loop")
            emit({"study": "widening", "variant": variant, "widening": name, **res})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("fr3", type=Path)
    ap.add_argument("--work", type=Path, default=Path("/tmp/omslam-objects-bench"))
    ap.add_argument("--pairs-per-bin", type=int, default=8)
    ap.add_argument("--only", default="kabsch,object_cut,widening")
    args = ap.parse_args()
    dst = Path(__file__).parent / "results" / "deviations.json"
    out = {"date": str(date.today()), "perturbation": PERTURBED, "seeds": list(SEEDS), "rows": []}
    if dst.is_file():  # a study rerun alone replaces its own rows only
        old = json.loads(dst.read_text())
        out["rows"] = [r for r in old["rows"] if r["study"] not in args.only.split(",")]

    def emit(row):
        out["rows"].append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "recall"}), flush=True)
        dst.write_text(json.dumps(out, indent=2))

    scenes = rooms(args.work, args.pairs_per_bin)
    studies = {"kabsch": lambda: kabsch(args.fr3, scenes, args.work, emit)}
    studies["object_cut"] = lambda: object_cut(scenes, args.work, emit)
    studies["widening"] = lambda: widening(scenes, args.work, emit)
    for name in args.only.split(","):
        studies[name]()


if __name__ == "__main__":
    main()
