"""Edge decisions against ground truth: for a finished run folder, every registered pair is correct
(within 15 deg / 30 cm of the true relative pose, the issue's criterion) or wrong, and accepted or
rejected by some rule, or kept in a segment apart from the trajectory (wrong there counts as wrong
accepted). Reads run.json, config.yaml, edges.csv and the pair cache, so it also reads
run folders of older omslam versions (their rule is recovered from the decided_by text).

    python3 benchmarks/edge_decisions.py RUN_DIR [RUN_DIR ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import yaml

from omslam.data.frame import groundtruth
from omslam.fusion.interpolate import interpolate_poses
from omslam.geometry import pose_error, relative
from omslam.graph.filters import Rule
from omslam.pipeline.folder import reopen

MAX_T_CM, MAX_R_DEG = 30.0, 15.0


def pair_pose(cache: Path, a: str, b: str, context: str) -> np.ndarray | None:
    for f in cache.glob(f"pairs/*/{a}-{b}-{context}.json"):
        return np.array(json.loads(f.read_text())["T_ij"])
    return None


def rule_of(row: dict) -> str:
    if row.get("rule"):
        return row["rule"]
    text = row["decided_by"]  # older run folders: the rule is the message's head
    return text.split(":")[0].split(" (")[0].split(" <")[0].split(";")[0]


def table(run: Path) -> dict:
    conf = yaml.safe_load((run / "config.yaml").read_text())
    full = reopen(run)  # as the run read it: intrinsics, depth unit, frame rate, poses file
    seq = full.subsample(conf["stride"], conf["start"], conf["end"], conf["max_frames"])
    gt = groundtruth(full)
    G, ok = interpolate_poses(gt, seq.timestamps, 0.1)
    rows = list(csv.DictReader((run / "edges.csv").open()))
    confusion: dict[str, dict[str, int]] = {}
    registered = correct_total = 0
    for r in rows:
        if r["success"] != "1":
            continue
        i, j = int(r["i"]), int(r["j"])
        T = pair_pose(run / "cache", r["frame_i"], r["frame_j"], r["context"])
        if T is None or not (ok[i] and ok[j]):
            continue
        dt, dr = pose_error(T, relative(G[i], G[j]))
        correct = dt <= MAX_T_CM and dr <= MAX_R_DEG
        registered += 1
        correct_total += correct
        rule = rule_of(r)
        if rule == Rule.SEGMENT:  # the poses of a segment apart from the trajectory rest on it
            key = "kept in a segment"
        else:
            key = ("accepted" if r["accepted"] == "1" else "rejected") + f" by {rule}"
        cell = confusion.setdefault(key, {"correct": 0, "wrong": 0})
        cell["correct" if correct else "wrong"] += 1
    rejected_correct = sum(v["correct"] for k, v in confusion.items() if k.startswith("rejected"))
    accepted_wrong = sum(v["wrong"] for k, v in confusion.items() if k.startswith(("accepted", "kept")))
    report = json.loads((run / "report.json").read_text())
    s = report["summary"]
    return {
        "run": str(run),
        "keyframes": len(seq),
        "registered_keyframes": s.get("registered", len(seq)),
        "segments": [
            {"keyframes": len(g["keyframes"]), "ate_rmse_m": g.get("ate_rmse_m")} for g in s.get("segments", [])
        ],
        "ate_rmse_m": s.get("ate_rmse_m"),
        "pairs_registered": registered,
        "correct": correct_total,
        "correct_rejected": rejected_correct,
        "correct_rejected_share": rejected_correct / max(correct_total, 1),
        "wrong_accepted": accepted_wrong,
        "confusion": dict(sorted(confusion.items())),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    out = []
    for run in args.runs:
        t = table(run)
        out.append(t)
        ate = "n/a" if t["ate_rmse_m"] is None else f"{t['ate_rmse_m'] * 100:.2f} cm"
        print(
            f"{run}: ATE {ate}, {t['registered_keyframes']}/{t['keyframes']} keyframes registered, "
            f"{t['pairs_registered']} pairs registered, {t['correct']} correct; correct rejected "
            f"{t['correct_rejected']} ({100 * t['correct_rejected_share']:.0f} %), wrong accepted {t['wrong_accepted']}"
        )
        for k, v in t["confusion"].items():
            print(f"    {k:60s} correct {v['correct']:4d}  wrong {v['wrong']:4d}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
