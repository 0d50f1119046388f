"""The pair solve (``registration.energy.Problem.solve_robust``) alone, on the problems real runs solve.

``record`` runs the pipeline on sequences and writes every pair problem it solved (variables,
residual blocks, the solve's settings, and the poses, active sets and iterations it ended with)
as plain NumPy arrays, readable by any version of the code. ``time`` builds each problem again
with the ``omslam`` it imports and solves it (best of ``--repeats`` passes over all problems), and
compares the results with the recorded ones. To compare two versions, record once and time with
each (``PYTHONPATH=WORKTREE`` for the other), on the same machine, one after the other.

    python3 benchmarks/pair_solve.py record problems.pkl --sequence data/tum/fr1_desk9 --synth-walk --synth-orbit
    python3 benchmarks/pair_solve.py time problems.pkl [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import pickle
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def _array(x) -> np.ndarray:
    return np.array(x.numpy() if hasattr(x, "numpy") else x, copy=True)


def record(out: Path, sequences: list[Path], walk: bool, orbit: bool) -> int:
    """Run SIFT on each sequence (and the synthetic rooms asked for, the orbit with ground-truth
    objects) and write the problems their pairs solved to ``out``; returns how many."""
    import omslam.registration.energy as energy
    from omslam.config import preset
    from omslam.data import open_sequence
    from omslam.pipeline.run import run
    from omslam.synth.generate import SynthConfig, generate

    problems = []
    solve_robust = energy.Problem.solve_robust

    def recording(self, *args, **kwargs):
        variables = [
            (name, "object", v.pose.matrix, v.scale, v.pose.rotation)
            if isinstance(v, energy.ObjectVariable)
            else (name, "pose", v.matrix, None, v.rotation)
            for name, v in self.variables.items()
        ]
        blocks = []
        for b in self.blocks:
            if isinstance(b, energy.KeypointBlock):
                blocks.append(("keypoints", _array(b.p_i), _array(b.p_j), b.weight, b.camera))
            else:
                x, d, n_i = _array(b.x), _array(b.d), int((~_array(b.in_j)).sum())
                blocks.append(
                    ("object", x[:n_i], d[:n_i], x[n_i:], d[n_i:], b.variable, b.weight, b.camera, b.reject_floor)
                )
        report = solve_robust(self, *args, **kwargs)
        problems.append(
            {
                "variables": variables,
                "blocks": blocks,
                "args": args,
                "kwargs": kwargs,
                "poses": {name: v.matrix for name, v in self.variables.items()},
                "active": [_array(b.active) for b in self.blocks],
                "iterations": report.iterations,
                "rejected": report.rejected,
            }
        )
        return report

    def sift(objects: str = "none"):
        conf = preset("tum")
        conf.stride, conf.mesh = 1, False
        conf.features.extractor = "sift"
        conf.objects.source = objects
        return conf

    energy.Problem.solve_robust = recording
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for k, seq in enumerate(sequences):
            run(sift(), open_sequence(seq), work / f"run{k}")
        if walk:  # the wide-gap test's room, about two rounds of it at 1 Hz
            room = SynthConfig(scene_seed=7, frames=30, fps=1.0, speed=0.4, width=320, height=240, fx=262.5, fy=262.5)
            generate(room, work / "walk")
            run(sift(), open_sequence(work / "walk"), work / "walk-run")
        if orbit:  # furniture with ground-truth objects: the object blocks and variables
            furnished = SynthConfig(scene_seed=6, frames=5, fps=1.0, speed=1.1, path="orbit", width=320, height=240)
            generate(furnished, work / "orbit")
            run(sift("gt"), open_sequence(work / "orbit"), work / "orbit-run")
    energy.Problem.solve_robust = solve_robust
    with open(out, "wb") as f:
        pickle.dump(problems, f)
    return len(problems)


def _build(problem: dict):
    from omslam.registration import energy

    p = energy.Problem()
    for name, kind, T, scale, rotation in problem["variables"]:
        p.add_variable(
            name, energy.ObjectVariable(T, scale, rotation) if kind == "object" else energy.PoseVariable(T, rotation)
        )
    for b in problem["blocks"]:
        p.add_block(energy.KeypointBlock(*b[1:]) if b[0] == "keypoints" else energy.ObjectBlock(*b[1:]))
    return p


def time_solves(path: Path, repeats: int) -> dict:
    problems = pickle.loads(path.read_bytes())
    passes, solved = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        solved = []
        for problem in problems:
            p = _build(problem)
            solved.append((p, p.solve_robust(*problem["args"], **problem["kwargs"])))
        passes.append(time.perf_counter() - t0)
    deviation, same_active, same_iterations = 0.0, 0, 0
    for problem, (p, report) in zip(problems, solved):
        for name, T in problem["poses"].items():
            deviation = max(deviation, float(np.abs(p.variables[name].matrix - T).max()))
        same_active += all(np.array_equal(_array(b.active), a) for b, a in zip(p.blocks, problem["active"]))
        same_iterations += (report.iterations, report.rejected) == (problem["iterations"], problem["rejected"])
    return {
        "problems": len(problems),
        "with_objects": sum(any(b[0] == "object" for b in pr["blocks"]) for pr in problems),
        "passes_s": passes,
        "per_problem_ms": 1000 * min(passes) / len(problems),
        "max_pose_deviation": deviation,
        "same_active_sets": same_active,
        "same_iterations_and_rejections": same_iterations,
        "machine": f"{platform.processor() or platform.machine()}",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("out", type=Path)
    rec.add_argument("--sequence", type=Path, action="append", default=[])
    rec.add_argument("--synth-walk", action="store_true")
    rec.add_argument("--synth-orbit", action="store_true")
    tim = sub.add_parser("time")
    tim.add_argument("problems", type=Path)
    tim.add_argument("--repeats", type=int, default=3)
    tim.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.command == "record":
        print(f"{record(args.out, args.sequence, args.synth_walk, args.synth_orbit)} problems -> {args.out}")
        return
    res = time_solves(args.problems, args.repeats)
    print(json.dumps(res, indent=1))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
