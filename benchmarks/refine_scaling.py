"""How the global refinement's time and memory grow with the number of keyframes (100 to 1000), the
stage alone (``omslam.graph.refine.refine``) on synthetic keypoint tracks: a full run at 1000
keyframes does not register past keyframe ~455 (BENCHMARKS.md, #14), so the stage is fed here what
a long walk would give it.

    python3 benchmarks/refine_scaling.py [--lengths 100,200,500,1000] [--per-frame 800] [--no-dense] [--label NAME]

The camera walks along a wall of points 1.5-3.5 m away (0.15 m and a few degrees of yaw a keyframe,
as the 1 Hz walks); each keyframe keeps ``--per-frame`` of the points it sees as keypoints (1 px
pixel noise, 1 % depth noise); the matches are those of the accepted edges a walk has, each
keyframe to the next three and, every fifth, a loop closure to one 6-8 keyframes on; each of
those edges is a between factor at its true relative pose off by 1 cm / 0.3 degrees, and the
pose graph's answer (where the refinement starts) is the truth with a drift of 5 mm and 0.1
degrees a keyframe. The dense term (on by default, ``--no-dense`` turns it off) sees the room's
surfaces: a floor and a back wall folded every metre (so its normals vary), 1000 points of them a
keyframe (within the image, exact). Each length runs in a process of its own (peak RSS its own, by ``os.wait4``);
the default ``GraphConfig`` (so ``refine_max_observations`` bounds the observations). Results:
benchmarks/results/refine-scaling.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
STEP_M, LOOP_EVERY = 0.15, 5


def _pose(yaw_deg: float, position) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    P = np.eye(4)
    P[:3, :3] = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    P[:3, 3] = position
    return P


def problem(n: int, per_frame: int, seed: int = 0):
    """The refine() inputs of an n-keyframe walk, and its true poses."""
    from omslam.geometry import relative
    from omslam.graph.posegraph import Edge, GraphResult
    from omslam.graph.refine import build_tracks

    rng = np.random.default_rng(seed)
    truth = np.stack([_pose(8 * np.sin(k / 7), [STEP_M * k, 0.05 * np.sin(k / 11), 0.0]) for k in range(n)])
    length = STEP_M * n + 4.0
    points = 40 * n + 4000
    x, y, z = rng.uniform(-2, length, points), rng.uniform(-1, 1, points), rng.uniform(1.5, 3.5, points)
    world = np.column_stack([x, y, z])
    seen: list[dict[int, int]] = []  # keyframe -> {point: keypoint index}
    pixels, depths = {}, {}
    for k, P in enumerate(truth):
        cam = (world - P[:3, 3]) @ P[:3, :3]
        uv = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
        in_image = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        inside = np.flatnonzero((cam[:, 2] > 0.5) & in_image)
        chosen = np.sort(rng.choice(inside, min(per_frame, len(inside)), replace=False))
        seen.append({int(p): i for i, p in enumerate(chosen)})
        pixels[k] = uv[chosen] + rng.normal(0, 1.0, (len(chosen), 2))
        depths[k] = cam[chosen, 2] * (1 + rng.normal(0, 0.01, len(chosen)))
    pairs = [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 4))]
    pairs += [(i, i + int(rng.integers(6, 9))) for i in range(0, n - 8, LOOP_EVERY)]
    matches, edges = {}, []
    for i, j in sorted(set(pairs)):
        common = sorted(set(seen[i]) & set(seen[j]))
        if len(common) < 20:
            continue
        matches[(i, j)] = np.array([[seen[i][p], seen[j][p]] for p in common], int)
        off = _pose(rng.normal(0, 0.3), rng.normal(0, 0.01, 3))
        edges.append(Edge(i, j, off @ relative(truth[i], truth[j]), np.diag([1e4] * 3 + [1e4] * 3), False, "odometry"))
    start = [np.eye(4)]
    for k in range(1, n):
        drift = _pose(rng.normal(0, 0.1), rng.normal(0, 0.005, 3))
        start.append(start[-1] @ drift @ relative(truth[k - 1], truth[k]))
    graph = GraphResult(np.stack(start), list(range(n)))
    clouds = {k: surfaces_seen(P, rng) for k, P in enumerate(truth)}
    return truth, dict(
        graph=graph,
        tracks=build_tracks(matches),
        pixels=pixels,
        depths=depths,
        K=K,
        edges=edges,
        matched=set(matches),
        clouds=clouds,
    )


def surfaces_seen(P: np.ndarray, rng, count: int = 1000):
    """The dense term's cloud of a keyframe at camera-to-world P: points of the floor (y = 1) and
    of the back wall (z = 4, folded: 0.3 m deep every metre of x) within the image, with normals."""
    from omslam.graph.dense import DenseCloud

    x = rng.uniform(P[0, 3] - 4, P[0, 3] + 4, 8 * count)
    fold = np.abs((x % 1.0) - 0.5) * 0.6  # a triangle wave: slopes of +-0.6
    wall = np.column_stack([x, rng.uniform(-1, 1, len(x)), 4.0 - fold])
    wall_n = np.column_stack([np.where((x % 1.0) < 0.5, -0.6, 0.6), np.zeros(len(x)), np.ones(len(x))])
    floor = np.column_stack([x, np.ones(len(x)), rng.uniform(0.5, 4.0, len(x))])
    world = np.vstack([wall, floor])
    normals = np.vstack([wall_n / np.linalg.norm(wall_n, axis=1)[:, None], np.tile([0.0, 1.0, 0.0], (len(x), 1))])
    cam, n = (world - P[:3, 3]) @ P[:3, :3], normals @ P[:3, :3]
    uv = cam[:, :2] / np.maximum(cam[:, 2:], 1e-6) * K[[0, 1], [0, 1]] + K[:2, 2]
    seen = np.flatnonzero((cam[:, 2] > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480))
    keep = np.sort(rng.choice(seen, min(count, len(seen)), replace=False))
    n = np.where(np.einsum("ij,ij->i", n[keep], cam[keep])[:, None] > 0, -n[keep], n[keep])
    return DenseCloud(cam[keep], n)


def one(n: int, per_frame: int, dense: bool) -> dict:
    from omslam.config import GraphConfig
    from omslam.graph.refine import refine

    truth, inputs = problem(n, per_frame)
    conf = GraphConfig() if dense else GraphConfig(refine_dense_points=0)
    t = time.perf_counter()
    out, stats = refine(**inputs, conf=conf)
    seconds = time.perf_counter() - t
    err = np.linalg.norm(out.poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    start = np.linalg.norm(inputs["graph"].poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    return {
        "keyframes": n,
        "edges": len(inputs["edges"]),
        "tracks": stats.tracks,
        "observations": stats.observations,
        "over_budget": stats.over_budget,
        "iterations": stats.iterations,
        "edge_weight": round(stats.edge_weight, 1),
        "dense_pairs": stats.dense_pairs,
        "refine_s": round(seconds, 2),
        "s_per_keyframe": round(seconds / n, 3),
        "start_error_cm": round(100 * float(np.sqrt(np.mean(start**2))), 2),
        "error_cm": round(100 * float(np.sqrt(np.mean(err**2))), 3),
        "failed": stats.failed,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--lengths", default="100,200,500,1000")
    ap.add_argument("--per-frame", type=int, default=800, help="keypoints a keyframe (the 1 Hz walks: about 800)")
    ap.add_argument("--no-dense", action="store_true", help="without the dense term (graph.refine_dense_points 0)")
    ap.add_argument("--label", default="", help="results/refine-scaling-LABEL.json (none: refine-scaling.json)")
    ap.add_argument("--one", type=int, default=0, help=argparse.SUPPRESS)  # the child process
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.per_frame, not args.no_dense)))
        return
    rows = []
    for n in map(int, args.lengths.split(",")):
        cmd = [sys.executable, __file__, "--one", str(n), "--per-frame", str(args.per_frame)]
        cmd += ["--no-dense"] if args.no_dense else []
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        out = child.stdout.read() if child.stdout else ""
        _, status, usage = os.wait4(child.pid, 0)
        if status != 0:
            raise SystemExit(f"refine_scaling: the {n}-keyframe run failed (status {status})")
        rows.append({**json.loads(out.strip().splitlines()[-1]), "peak_rss_mb": round(usage.ru_maxrss / 1024)})
        print(json.dumps(rows[-1]), flush=True)
    dst = Path(__file__).parent / "results" / f"refine-scaling{'-' + args.label if args.label else ''}.json"
    dst.write_text(json.dumps({"date": str(date.today()), "cpus": os.cpu_count(), "rows": rows}, indent=2))
    print("wrote", dst)


if __name__ == "__main__":
    main()
