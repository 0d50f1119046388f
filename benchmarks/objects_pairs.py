"""The paper's central claim on synthetic pairs: pose recall by overlap bin for keypoints only,
keypoints + objects and objects only, with ground-truth and with perturbed object observations.

    python3 benchmarks/objects_pairs.py --scenes 4 --pairs-per-bin 10 --matcher aliked
    python3 benchmarks/objects_pairs.py --furniture furnished --seed 200 --label -furnished ...

Scenes are rendered with ``omslam synth`` (walk, 2 fps, noise on; rooms ``--seed`` onwards, 100 by
default, the rooms every setting was chosen on) into --work; results go to
benchmarks/results/objects_pairs-<matcher>[-init-zero]<label>.json. Per overlap bin, each variant
also counts the pairs whose registration used an object: for "objects only" that is the number of
pairs that share a usable object (seen by both frames, not rotationally symmetric, enough points).
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import date
from pathlib import Path

from omslam.config import preset
from omslam.pipeline.pairs import PairSpec, recall, run_pairs
from omslam.synth.generate import SynthConfig, generate

PERTURBED = {"noc_noise": 0.03, "scale_error": 0.1, "wrong_id_rate": 0.1}
VARIANTS = {
    "keypoints": dict(objects="none", keypoints=True),
    "keypoints+objects (gt)": dict(objects="gt", keypoints=True),
    "objects only (gt)": dict(objects="gt", keypoints=False),
    "keypoints+objects (perturbed)": dict(objects="gt", keypoints=True, perturb=PERTURBED),
    "objects only (perturbed)": dict(objects="gt", keypoints=False, perturb=PERTURBED),
}


def read_pairs(root: Path) -> list[PairSpec]:
    """The pairs ``omslam synth`` listed in ROOT/pairs.txt: i, j and their overlap."""
    specs = []
    for line in (root / "pairs.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            i, j, o = line.split()
            specs.append(PairSpec(None, int(i), int(j), float(o)))
    return specs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--pairs-per-bin", type=int, default=10)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--matcher", default="aliked")
    ap.add_argument("--work", type=Path, default=Path("/tmp/omslam-objects-bench"))
    ap.add_argument("--init", default="procrustes", help="registration.object_init: procrustes or zero")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma list of the variants to run")
    ap.add_argument("--furniture", default="scattered", help="synth furniture: scattered or furnished")
    ap.add_argument("--seed", type=int, default=100, help="scene seed of the first room")
    ap.add_argument("--label", default="", help="suffix of the results file")
    ap.add_argument(
        "--joint-only", action="store_true", help="registration.object_alone_alternative off (the joint solution only)"
    )
    args = ap.parse_args()
    scenes = []
    t0 = time.perf_counter()
    for s in range(args.scenes):
        root = args.work / f"{args.furniture}-{args.seed + s}"
        if not (root / "pairs.txt").is_file():
            conf = SynthConfig(
                scene_seed=args.seed + s,
                frames=args.frames,
                fps=2.0,
                speed=0.4,
                pairs=args.pairs_per_bin,
                furniture=args.furniture,
            )
            generate(conf, root)
        specs = read_pairs(root)
        scenes.append((root, specs))
    render_s = time.perf_counter() - t0
    out = {
        "date": str(date.today()),
        "matcher": args.matcher,
        "scenes": args.scenes,
        "render_s": render_s,
        "perturbation": PERTURBED,
        "furniture": args.furniture,
        "seeds": [args.seed + s for s in range(args.scenes)],
        "variants": {},
    }
    out["object_init"] = args.init
    out["object_alone_alternative"] = not args.joint_only
    for name in args.variants.split(","):
        v = VARIANTS[name]
        conf = preset("tum")
        conf.registration.object_init = args.init
        conf.registration.object_alone_alternative = not args.joint_only
        conf.features.extractor = args.matcher
        conf.objects.source = v["objects"]
        conf.registration.use_keypoints = v["keypoints"]
        for k, val in v.get("perturb", {}).items():
            setattr(conf.objects, k, val)
        records, t1 = [], time.perf_counter()
        for root, specs in scenes:
            res = run_pairs(conf, root, specs, args.work / "cache" / root.name)
            records += res.records
        out["variants"][name] = {
            "recall": recall(records),
            "seconds": time.perf_counter() - t1,
            "used_objects": sum(r["used_objects"] for r in records),
            "used_objects_by_bin": {
                b: sum(r["used_objects"] for r in records if r.get("overlap_bin") == b)
                for b in sorted({r.get("overlap_bin") for r in records} - {None})
            },
            "pairs": len(records),
        }
        print(name, json.dumps(out["variants"][name]["recall"]), flush=True)
    suffix = ("" if args.init == "procrustes" else f"-init-{args.init}") + args.label
    dst = Path(__file__).parent / "results" / f"objects_pairs-{args.matcher}{suffix}.json"
    dst.write_text(json.dumps(out, indent=2))
    print("wrote", dst)


if __name__ == "__main__":
    main()
