"""Why the global refinement loses where the pose graph is already right (#17): the refinement's
own inputs from finished runs, solved again with one thing changed at a time.

    python3 benchmarks/refine_observations.py --work /tmp/omslam-gaps --runs diag15,diag15b
        [--only walk-0.5hz,cab58-s1] [--label session15]

For each sequence of ``benchmarks/wide_gaps.py`` found finished in ``--work``/<run label>/<name>,
a copy of that folder reruns its back end (every pair from the cache) in a subprocess that saves
what ``graph.refine.refine`` is given (poses, tracks, keypoints, depths, edges, the matches per
edge); then each variant below is solved from those inputs and its ATE RMSE against the ground
truth is recorded (results/refine-observations-<label>.json):

- ``default``: the refinement as it runs, and the same started from the ground-truth poses
  (an optimizer that stops early would end elsewhere from there; a biased problem ends in the
  same place);
- ``depth round`` / ``depth bilinear``: keypoint depth at the nearest pixel, or interpolated
  where the four neighbours agree within 2 %, instead of at (int(x), int(y));
- ``edge-consistent 1 px``: only the matches that reproject within 1 px under their own edge's
  registered pose;
- ``split tracks tau px``: each track's observations that reproject more than tau px from the
  track's median point under the pose-graph poses are left out;
- ``pairwise landmarks k``: no tracks, a landmark per match, Tukey width k.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import shutil
import subprocess
import sys
import tempfile
from datetime import date
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import wide_gaps  # noqa: E402

from omslam.data import open_sequence  # noqa: E402
from omslam.evaluation.alignment import align  # noqa: E402
from omslam.geometry import backproject  # noqa: E402
from omslam.graph.refine import Tracks, build_tracks, refine  # noqa: E402
from omslam.registration.lifting import within_range  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def capture(data: str, folder: str, stride: str, out: str) -> None:
    """In a subprocess: rerun the back end of the run in ``folder``, saving refine()'s inputs."""
    import omslam.pipeline.run as pipeline
    from omslam import cli

    matches_of: dict = {}
    build, solve = pipeline.build_tracks, pipeline.refine

    def keep_matches(matches):
        matches_of.update(matches)
        return build(matches)

    def keep_inputs(graph, tracks, pixels, depths, K, edges, matched, conf, on_round=None):
        if not Path(out).exists():  # the trajectory's refinement comes first, then the segments'
            inputs = dict(graph=graph, tracks=tracks, pixels=pixels, depths=depths, K=K, edges=edges)
            inputs.update(matched=matched, conf=conf, matches=dict(matches_of))
            Path(out).write_bytes(pickle.dumps(inputs))
        return solve(graph, tracks, pixels, depths, K, edges, matched, conf, on_round)

    pipeline.build_tracks, pipeline.refine = keep_matches, keep_inputs
    sys.argv = ["omslam", "run", data, "--stride", stride, "--no-mesh", "--out", folder]
    cli.main()


def ate(poses: np.ndarray, gt: np.ndarray) -> float:
    """ATE RMSE (m) after the se3 alignment the run's own report uses."""
    moved = align(poses, gt, "se3").apply_points(poses[:, :3, 3])
    return float(np.sqrt(np.mean(np.sum((moved - gt[:, :3, 3]) ** 2, 1))))


def reprojection(K, pose, X, uv):
    inv = np.linalg.inv(pose)
    Y = X @ inv[:3, :3].T + inv[:3, 3]
    return np.linalg.norm(Y[:, :2] / Y[:, 2:3] * np.diag(K)[:2] + K[:2, 2] - uv, axis=1)


def lift(A, k, n):
    """Keyframe k's keypoints n in its own camera frame."""
    xy = A["pixels"][k][n]
    return backproject(xy[:, 0], xy[:, 1], A["depths"][k][n], A["K"])


def edge_consistent(A, px: float) -> dict:
    """Matches reprojecting within ``px`` from i into j under their edge's pose (T_ij: j in i)."""
    out = {}
    for e in A["edges"]:
        m = A["matches"].get((e.i, e.j))
        if m is None or not len(m):
            continue
        r = reprojection(A["K"], e.T_ij, lift(A, e.i, m[:, 0]), A["pixels"][e.j][m[:, 1]])
        out[(e.i, e.j)] = m[(A["depths"][e.i][m[:, 0]] > 0) & (r < px)]
    return out


def split_tracks(A, tau: float) -> Tracks:
    pose = dict(zip(A["graph"].frames, A["graph"].poses))
    kept = []
    for t in A["tracks"].members:
        obs = [(k, n) for k, n in t if k in pose and A["depths"][k][n] > 0]
        if len(obs) < 2:
            continue
        world = np.array([(pose[k][:3, :3] @ lift(A, k, [n])[0]) + pose[k][:3, 3] for k, n in obs])
        centre = np.median(world, 0)
        near = [o for o in obs if reprojection(A["K"], pose[o[0]], centre[None], A["pixels"][o[0]][[o[1]]])[0] < tau]
        if len(near) >= 2:
            kept.append(near)
    return Tracks(kept)


def with_matches(A, matches: dict) -> dict:
    return {**A, "tracks": build_tracks(matches), "matched": {p for p, m in matches.items() if len(m)}}


def depth_round(depth, xy):
    u, v = np.floor(xy[:, 0] + 0.5).astype(int), np.floor(xy[:, 1] + 0.5).astype(int)
    ok = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    z = np.zeros(len(xy))
    z[ok] = depth[v[ok], u[ok]]
    return z


def depth_bilinear(depth, xy, agree=0.02):
    x, y = xy[:, 0], xy[:, 1]
    u, v = np.floor(x).astype(int), np.floor(y).astype(int)
    ok = (u >= 0) & (u + 1 < depth.shape[1]) & (v >= 0) & (v + 1 < depth.shape[0])
    z = depth_round(depth, xy)
    u, v, fx, fy = u[ok], v[ok], (x - np.floor(x))[ok], (y - np.floor(y))[ok]
    q = np.stack([depth[v, u], depth[v, u + 1], depth[v + 1, u], depth[v + 1, u + 1]], 1).astype(float)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    smooth = (q.min(1) > 0) & (q.max(1) - q.min(1) < agree * q.min(1))
    zz = z[ok]
    zz[smooth] = (q * w).sum(1)[smooth]
    z[ok] = zz
    return z


def variants(A, seq, stride):
    conf = A["conf"]
    # 4.0 m: registration.max_depth's default, which every run here used (only the graph config is saved)
    raw = {k: within_range(seq[k * stride].depth, 4.0) for k in A["graph"].frames}
    gt = np.stack([seq.records[k * stride].pose for k in A["graph"].frames])
    start = A["graph"].poses[0] @ np.linalg.inv(gt[0]) @ gt
    pairwise = Tracks([[(i, int(a)), (j, int(b))] for (i, j), m in sorted(A["matches"].items()) for a, b in m])
    yield "pose graph", None
    yield "default", A
    yield "default from ground truth", {**A, "graph": dataclasses.replace(A["graph"], poses=start)}
    for name, fn in (("depth round", depth_round), ("depth bilinear", depth_bilinear)):
        yield name, {**A, "depths": {k: fn(raw[k], A["pixels"][k]) for k in raw}}
    yield "edge-consistent 1 px", with_matches(A, edge_consistent(A, 1.0))
    for tau in (2, 4, 8):
        yield f"split tracks {tau} px", {**A, "tracks": split_tracks(A, tau)}
    for k in (3.0, 3.5):
        yield (
            f"pairwise landmarks k {k}",
            {
                **A,
                "tracks": pairwise,
                "conf": dataclasses.replace(conf, refine_kernel_k=k),
            },
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="wide_gaps.py's --work folder")
    ap.add_argument("--runs", required=True, help="run labels in --work to take each sequence's folder from")
    ap.add_argument("--only", default="", help="sequence names (default: every finished one)")
    ap.add_argument("--tum", type=Path, default=wide_gaps.TUM)
    ap.add_argument("--label", default="session15")
    args = ap.parse_args()
    names = [n for n in (args.only.split(",") if args.only else wide_gaps.SEQUENCES) if n]
    rows = []
    for name in names:
        folders = [args.work / r / name for r in args.runs.split(",")]
        folder = next((f for f in folders if (f / "run.json").is_file()), None)
        if folder is None:
            continue
        data, stride = wide_gaps.data_for(name, args.work, args.tum), wide_gaps.SEQUENCES[name][1]
        with tempfile.TemporaryDirectory() as tmp:
            shutil.copytree(folder, Path(tmp) / "run")
            saved = Path(tmp) / "inputs.pkl"
            cmd = [sys.executable, __file__, "--capture", str(data), str(Path(tmp) / "run"), str(stride), str(saved)]
            subprocess.run(cmd, check=True, capture_output=True)
            A = pickle.loads(saved.read_bytes())
        seq = open_sequence(data)
        gt = np.stack([seq.records[k * stride].pose for k in A["graph"].frames])
        row = {"sequence": name, "keyframes": len(A["graph"].frames)}
        for variant, inputs in variants(A, seq, stride):
            if inputs is None:
                row[variant] = ate(A["graph"].poses, gt)
                continue
            graph, stats = refine(**{k: v for k, v in inputs.items() if k != "matches"})
            row[variant] = ate(graph.poses, gt)
            row[variant + " observations"] = stats.observations
            row[variant + " pixel sigma"] = stats.pixel_sigma
        rows.append(row)
        print(json.dumps({k: round(v, 5) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"refine-observations-{args.label}.json"
    out.write_text(json.dumps({"date": date.today().isoformat(), "rows": rows}, indent=1))
    print("wrote", out)


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--capture":
        capture(*sys.argv[2:])
    else:
        main()
