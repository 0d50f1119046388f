"""Wide gaps between keyframes: ATE, registered keyframes and the edge-decision confusion table
(benchmarks/edge_decisions.py) on fr3_cabinet58 at several strides, fr1_desk9, and synthetic
fast-rotation (sweep) and walking sequences at 1 Hz and 0.5 Hz; ``--only heldout`` runs four more
synthetic sequences not used to tune the decisions; ``--only walk-1hz-100,walk-1hz-200`` a longer walk.

    python3 benchmarks/wide_gaps.py --work /tmp/omslam-gaps [--code DIR] [--label after]
        [--matcher aliked] [--only cab58-s2,sweep-1hz | heldout]

``--code DIR`` runs the omslam found in DIR (e.g. a worktree of an older commit) instead of the
installed one, so before and after come from the same script on the same machine. ``--reuse
LABEL[,LABEL]`` starts each run from a copy of that label's run folder (the first that has it):
its pairs come from the cache and only the decisions after them are made again, so two versions
of the edge decisions are compared on exactly the same registrations (unless the data changed on
disk since, new file times included: the run then empties the caches and registers everything
again, and the row says ``reuse_emptied``). Runs one at a time;
results go to benchmarks/results/wide-gaps-<label>.json (a second call with the same label and
settings adds its rows to the first call's there; ``merged_rows``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from edge_decisions import table  # noqa: E402

from omslam.data import open_sequence  # noqa: E402
from omslam.data.frame import groundtruth  # noqa: E402
from omslam.data.stamps import REWRITTEN  # noqa: E402
from omslam.evaluation.pipeline import evaluate  # noqa: E402
from omslam.trajectory import Trajectory  # noqa: E402

TUM = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tum"
# name -> (omslam synth options, or the name of a sequence in --tum, stride). fr1_desk9 (9 frames
# of fast hand-held motion) was not used to tune the edge decisions.
SEQUENCES = {
    "cab58-s1": ("fr3_cabinet58", 1),
    "cab58-s2": ("fr3_cabinet58", 2),
    "cab58-s3": ("fr3_cabinet58", 3),
    "cab58-s4": ("fr3_cabinet58", 4),
    "cab58-s5": ("fr3_cabinet58", 5),
    "desk9-s1": ("fr1_desk9", 1),
    "desk9-s2": ("fr1_desk9", 2),
    "sweep-1hz": (["--path", "sweep", "--speed", "2.0", "--fps", "1", "--frames", "30", "--scene-seed", "3"], 1),
    "sweep-0.5hz": (["--path", "sweep", "--speed", "1.0", "--fps", "0.5", "--frames", "30", "--scene-seed", "4"], 1),
    "walk-1hz": (["--path", "walk", "--speed", "0.5", "--fps", "1", "--frames", "40", "--scene-seed", "5"], 1),
    "walk-0.5hz": (["--path", "walk", "--speed", "0.5", "--fps", "0.5", "--frames", "30", "--scene-seed", "6"], 1),
}
# Rooms and paths not used to tune the edge decisions, small (320 x 240 at the 640 x 480 focal
# length: a narrow view, so wider gaps) and quick enough to register from scratch with SIFT.
_SMALL = ["--width", "320", "--height", "240"]
HELD_OUT = {
    "sweep-1hz-h": (
        ["--path", "sweep", "--speed", "2.0", "--fps", "1", "--frames", "20", "--scene-seed", "21", *_SMALL],
        1,
    ),
    "sweep-0.5hz-h": (
        ["--path", "sweep", "--speed", "1.0", "--fps", "0.5", "--frames", "20", "--scene-seed", "22", *_SMALL],
        1,
    ),
    "walk-1hz-h": (
        ["--path", "walk", "--speed", "0.5", "--fps", "1", "--frames", "25", "--scene-seed", "23", *_SMALL],
        1,
    ),
    "walk-0.5hz-h": (
        ["--path", "walk", "--speed", "0.5", "--fps", "0.5", "--frames", "25", "--scene-seed", "24", *_SMALL],
        1,
    ),
}
# The first 100 and 200 keyframes of benchmarks/scaling.py's walk (0.3 m/s, 1 Hz, 640 x 480), where ALIKED
# was 3 times less accurate than SIFT (BENCHMARKS.md, 2026-12-14); 8 minutes from scratch for 100
# keyframes, 34 for 200 (the latter beside other jobs).
LONG = {
    "walk-1hz-100": (["--path", "walk", "--speed", "0.3", "--fps", "1", "--frames", "100", "--scene-seed", "7"], 1),
    "walk-1hz-200": (["--path", "walk", "--speed", "0.3", "--fps", "1", "--frames", "200", "--scene-seed", "7"], 1),
}
# fr3_cabinet58 from other first frames (name -> sequence, stride, first frame): the same
# camera and cabinet, keyframes the decisions were not tuned on.
OFFSETS = {
    f"cab58-s{stride}-o{start}": ("fr3_cabinet58", stride, start)
    for stride, start in ((2, 1), (3, 1), (3, 2), (4, 1), (4, 2), (4, 3))
}
SEQUENCES.update(HELD_OUT)
SEQUENCES.update(LONG)
SEQUENCES.update(OFFSETS)


def stride_start(name: str) -> tuple[int, int]:
    """The row's stride and first frame (0 where the row names none)."""
    stride, start = (*SEQUENCES[name][1:], 0)[:2]
    return stride, start


def data_for(name: str, work: Path, tum: Path) -> Path:
    synth = SEQUENCES[name][0]
    if isinstance(synth, str):
        return tum / synth
    out = work / "data" / name
    if not (out / "rgb.txt").is_file():
        cmd = [sys.executable, "-m", "omslam", "synth", str(out), *synth]
        subprocess.run(cmd, check=True, capture_output=True, cwd=work)
    return out


def motionless_ate(data: Path, stride: int, start: int = 0) -> float:
    seq = open_sequence(data).subsample(stride, start)
    still = Trajectory.from_poses(seq.timestamps, np.tile(np.eye(4), (len(seq), 1, 1)))
    return evaluate(still, groundtruth(open_sequence(data)))[0]["ate_m"]["rmse"]


def merged_rows(earlier: dict | None, settings: dict, rows: list[dict]) -> tuple[list[dict], list[str]]:
    """This call's rows, after the rows of the sequences it did not run from an earlier call with
    the same label and settings (``earlier``, its results file), so that ``--only`` with one label
    adds rows instead of dropping the others; and the names of those kept. An earlier file of other
    settings is replaced. ``--code`` is compared as a folder: a worktree moved to another commit
    between the two calls needs another label."""
    if earlier is None or any(earlier.get(k) != v for k, v in settings.items()):
        return rows, []
    ran = {r["sequence"] for r in rows}
    kept = [r for r in earlier.get("rows", []) if r["sequence"] not in ran]
    return kept + rows, [r["sequence"] for r in kept]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, default=Path("/tmp/omslam-gaps"))
    ap.add_argument("--code", type=Path, default=None)
    ap.add_argument("--label", default="after")
    ap.add_argument("--matcher", default="aliked")
    default = ",".join(k for k in SEQUENCES if k not in HELD_OUT and k not in LONG and k not in OFFSETS)
    ap.add_argument("--only", default=default, help="names, heldout or offsets (walk-1hz-100, -200 only when named)")
    ap.add_argument("--tum", type=Path, default=TUM, help="the folder of the TUM sequences")
    ap.add_argument("--reuse", default="", help="labels whose run folders to copy (pairs cached)")
    ap.add_argument("--config", type=Path, default=None, help="a YAML of settings for every run")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)  # the synthetic rooms are rendered into it, the runs run in it
    env = dict(os.environ)
    if args.code is not None:
        env["PYTHONPATH"] = str(args.code)
    rows = []
    groups = {"heldout": list(HELD_OUT), "offsets": list(OFFSETS)}
    names = groups.get(args.only) or args.only.split(",")
    for name in names:
        data = data_for(name, args.work, args.tum)
        stride, start = stride_start(name)
        out = args.work / args.label / name
        sources = [args.work / label / name for label in args.reuse.split(",") if label]
        source = next((d for d in sources if (d / "run.json").is_file()), None)
        if source is not None and not out.exists():
            shutil.copytree(source, out)
        t0 = time.perf_counter()
        cmd = [
            sys.executable,
            "-m",
            "omslam",
            "run",
            str(data),
            "--stride",
            str(stride),
            "--start",
            str(start),
            "--no-mesh",
            "--matcher",
            args.matcher,
            "--out",
            str(out),
            *(["--config", str(args.config.resolve())] if args.config else []),
        ]
        # Not from this checkout: ``python -m`` puts the working directory first on sys.path, ahead
        # of PYTHONPATH, and ran the checkout's omslam instead of --code's.
        cp = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=args.work)
        if cp.returncode != 0:
            rows.append({"sequence": name, "error": cp.stderr.strip().splitlines()[-1:]})
            print(json.dumps(rows[-1]), flush=True)
            continue
        row = {
            "sequence": name,
            "wall_s": time.perf_counter() - t0,
            "motionless_ate_m": motionless_ate(data, stride, start),
            **table(out),
        }
        # A reused folder whose data were restored or copied again since (new file times) has its
        # caches emptied by the run, which then registers everything again: say so beside the row.
        if source is not None and REWRITTEN in cp.stderr:
            row["reuse_emptied"] = True
            print(f"{name}: the cache copied from {source} was emptied (its data changed on disk)", flush=True)
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "confusion"}), flush=True)
    dst = Path(__file__).parent / "results" / f"wide-gaps-{args.label}.json"
    settings = {
        "matcher": args.matcher,
        "code": str(args.code or "installed"),
        "reused": args.reuse,
        "config": str(args.config or ""),
    }
    earlier = json.loads(dst.read_text()) if dst.is_file() else None
    rows, kept = merged_rows(earlier, settings, rows)
    if kept:
        print(f"kept the rows of {', '.join(kept)} from an earlier call with the same label and settings")
    dst.write_text(
        json.dumps(
            {
                "date": str(date.today()),
                "cpus": os.cpu_count(),
                **settings,
                "rows": rows,
                "rows_from_earlier_calls": kept,
            },
            indent=2,
        )
    )
    print("wrote", dst)


if __name__ == "__main__":
    main()
