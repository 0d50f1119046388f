"""Pose graph alone vs + global refinement (`--refine`) vs the Open3D back end, on exactly the same
registered pairs and edge decisions (issue #17's table).

    python3 benchmarks/refinement.py --work /tmp/omslam-refine [--reuse DIR] [--only cab58-s1,...]
        [--modes graph,refine] [--code DIR] [--label NAME]

Per sequence the pose-graph run (``--no-refine``) goes first into a fresh folder (or a copy of ``--reuse``/<name>, a
finished run of the same sequence with the defaults, whose pairs are then cached); the refined and
the Open3D runs go into copies of it, so all three see the same pairs. Results:
benchmarks/results/refinement.json (ATE, the back end's own time, keypoint tracks). ``--code DIR`` runs
the omslam found in DIR (a worktree of an older commit), so before and after are timed by the same
script on the same machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from datetime import date
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import wide_gaps  # noqa: E402

# name -> (omslam synth options or the name of a TUM sequence, stride, extra run options)
ALL = {
    **{k: (synth, stride, []) for k, (synth, stride) in wide_gaps.SEQUENCES.items()},
    "orbit-gt": (
        [
            "--path",
            "orbit",
            "--speed",
            "0.3",
            "--fps",
            "1",
            "--frames",
            "30",
            "--scene-seed",
            "7",
            "--furniture",
            "furnished",
        ],
        1,
        ["--objects", "gt"],
    ),
}
# The orbit with keypoints alone, and the 1 Hz walk with ground-truth objects (session 19).
ALL["orbit-kp"] = (ALL["orbit-gt"][0], 1, [])
ALL["walk-1hz-gt"] = (wide_gaps.SEQUENCES["walk-1hz"][0], 1, ["--objects", "gt"])
# The refinement is the default since session 14: "graph" turns it off, and the Open3D back end is
# compared without it (pose graph beside pose graph). "refine-fixed-weight": the kept edges' weight
# as set (graph.refine_weight_rounds 0, the default before session 16); its YAML is written into --work.
FIXED_WEIGHT = "fixed-weight.yaml"
# "refine-no-dense": without the dense term (graph.refine_dense_points 0, the default before session 19).
NO_DENSE = "no-dense.yaml"
YAMLS = {FIXED_WEIGHT: "graph:\n  refine_weight_rounds: 0\n", NO_DENSE: "graph:\n  refine_dense_points: 0\n"}
MODES = {
    "graph": ["--no-refine"],
    "refine": ["--refine"],
    "refine-fixed-weight": ["--refine", "--config", FIXED_WEIGHT],
    "refine-no-dense": ["--refine", "--config", NO_DENSE],
    "open3d": ["--backend", "open3d", "--no-refine"],
}


def data_for(name: str, work: Path) -> Path:
    if name in wide_gaps.SEQUENCES:
        return wide_gaps.data_for(name, work, wide_gaps.TUM)
    synth = ALL[name][0]
    out = work / "data" / name
    if not (out / "rgb.txt").is_file():
        subprocess.run([sys.executable, "-m", "omslam", "synth", str(out), *synth], check=True, capture_output=True)
    return out


def run(data: Path, stride: int, out: Path, options: list[str], code: Path | None = None) -> dict:
    cmd = [sys.executable, "-m", "omslam", "run", str(data), "--stride", str(stride), "--no-mesh", "--out", str(out)]
    env = dict(os.environ, **({"PYTHONPATH": str(code)} if code is not None else {}))
    out.parent.mkdir(parents=True, exist_ok=True)
    # Run from out's parent: the working directory comes first on the path, ahead of PYTHONPATH.
    subprocess.run([*cmd, *options], check=True, capture_output=True, text=True, env=env, cwd=out.parent)
    s = json.loads((out / "report.json").read_text())["summary"]
    return {
        "ate_cm": None if s["ate_rmse_m"] is None else round(100 * s["ate_rmse_m"], 3),
        "registered": s["registered"],
        "keyframes": s["frames"],
        "loops_kept": s["loops_kept"],
        "graph_s": round(s["timings"]["graph"], 2),
        "refine_s": round(s["timings"].get("refine", 0.0), 2),
        "tracks": (s.get("refinement") or {}).get("tracks"),
        "observations": (s.get("refinement") or {}).get("observations"),
        "edge_weight": (s.get("refinement") or {}).get("edge_weight"),
        "dense_pairs": (s.get("refinement") or {}).get("dense_pairs"),
        "dense_sigma_mm": None if not s.get("refinement") else round(1000 * s["refinement"].get("dense_sigma", 0.0), 2),
        "noise": None
        if not s.get("refinement")
        else [round(s["refinement"]["pixel_sigma"], 2), round(1000 * s["refinement"]["depth_sigma"], 1)],
        "total_s": round(s["timings"]["total"], 1),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, default=Path("/tmp/omslam-refine"))
    ap.add_argument("--reuse", type=Path, default=None)
    ap.add_argument("--only", default="cab58-s1,cab58-s2,cab58-s3,desk9-s1,walk-1hz,sweep-1hz,orbit-gt")
    ap.add_argument("--label", default="", help="results/refinement-LABEL.json (none: refinement.json)")
    ap.add_argument("--modes", default=",".join(MODES), help="which of " + ", ".join(MODES))
    ap.add_argument("--code", type=Path, default=None, help="run the omslam in DIR (a worktree of an older commit)")
    args = ap.parse_args()
    rows = []
    args.work.mkdir(parents=True, exist_ok=True)
    for name, text in YAMLS.items():
        (args.work / name).write_text(text)
    for name in args.only.split(","):
        synth, stride, extra = ALL[name]
        data = data_for(name, args.work)
        first = args.work / name / "graph"
        shutil.rmtree(first, ignore_errors=True)
        if args.reuse is not None and (args.reuse / name / "cache").is_dir():
            shutil.copytree(args.reuse / name, first)
        for mode in args.modes.split(","):
            options, out = MODES[mode], args.work / name / mode
            if mode != "graph":
                shutil.rmtree(out, ignore_errors=True)
                shutil.copytree(first, out)
            options = [str(args.work / o) if o in YAMLS else o for o in options]
            rows.append({"sequence": name, "mode": mode, **run(data, stride, out, [*extra, *options], args.code)})
            print(json.dumps(rows[-1]), flush=True)
    dst = Path(__file__).parent / "results" / f"refinement{'-' + args.label if args.label else ''}.json"
    dst.write_text(json.dumps({"date": str(date.today()), "cpus": os.cpu_count(), "rows": rows}, indent=2))
    print("wrote", dst)


if __name__ == "__main__":
    main()
