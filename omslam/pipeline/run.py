"""``omslam run``: register a sequence at a low frame rate and optimize a pose graph.

Stages: features (cached) -> odometry pairs -> bridges for failed odometry -> loop-closure
candidates -> edge decisions (filters, restructuring) -> GTSAM (GNC) -> trajectory and reports.
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ..config import RunConfig, dump_config
from ..data import open_sequence
from ..data.frame import Sequence
from ..errors import OmslamError
from ..geometry import relative, rotation_angle_deg
from ..graph.filters import EdgeDecision, decide
from ..graph.information import edge_information
from ..graph.pairs import loop_candidates, odometry_pairs
from ..graph.posegraph import Edge, chain_poses, optimize, write_g2o
from ..io import ensure_writable_dir, write_json, write_text
from ..registration.pairwise import PairResult
from ..trajectory import Trajectory, read_tum, write_tum
from .cache import (FeatureStore, FrameProvider, PairStore, object_source_key, predict_objects, registered,
                    registration_key)

CONSTANT_VELOCITY_SIGMA = (np.radians(20.0), 0.5)  # (rad, m): a guess, weak enough to be overruled
EDGE_SIGMA_T = 0.05  # m, translation tolerance of a registered edge (sets the information scale)


@dataclass
class RunSummary:
    out: Path
    frames: int
    pairs_tried: int = 0
    pairs_cached: int = 0
    odometry_failed: int = 0
    bridged: int = 0
    constant_velocity: int = 0
    loop_candidates: int = 0
    loops_kept: int = 0
    loops_rejected: dict = field(default_factory=dict)
    ate_rmse_m: float | None = None
    ate_count: int = 0
    timings: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["out"] = str(self.out)
        return d


def _progress(console: Console) -> Progress:
    return Progress(TextColumn("{task.description:<22}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), console=console, transient=False, disable=not console.is_terminal)


def load_sequence(data: Path, conf: RunConfig, K=None) -> Sequence:
    if conf.stride < 1:
        raise OmslamError("--stride", "must be at least 1")
    if conf.start < 0 or (conf.max_frames is not None and conf.max_frames < 2):
        raise OmslamError("--start/--max-frames", "start must be >= 0 and max-frames >= 2")
    seq = open_sequence(data, K)
    if len(seq) == 0:
        raise OmslamError(data, "sequence has no frames")
    sub = seq.subsample(conf.stride, conf.start, conf.end, conf.max_frames)
    if len(sub) < 2:
        raise OmslamError(data, f"stride {conf.stride} (start {conf.start}) leaves {len(sub)} of {len(seq)} frames; "
                          "at least 2 are needed")
    return sub


def groundtruth_of(seq: Sequence) -> Trajectory | None:
    """The full ground truth: TUM's groundtruth.txt, else the frames' own valid poses."""
    if seq.dataset == "tum" and seq.groundtruth_path and Path(seq.groundtruth_path).is_file():
        return read_tum(seq.groundtruth_path)
    recs = [r for r in seq.records if r.pose is not None]
    if len(recs) < 3:
        return None
    return Trajectory.from_poses([r.timestamp for r in recs], [r.pose for r in recs])


def _weak_edge(i: int, j: int, T: np.ndarray) -> Edge:
    sr, st = CONSTANT_VELOCITY_SIGMA
    return Edge(i, j, T, np.diag([1 / sr**2] * 3 + [1 / st**2] * 3), True, "constant-velocity")


def run(conf: RunConfig, data: Path, out: Path, K=None, console: Console | None = None,
        full_sequence: Sequence | None = None) -> RunSummary:
    console = console or Console(stderr=True)
    t_start = time.perf_counter()
    seq = load_sequence(Path(data), conf, K)
    out = ensure_writable_dir(out)
    write_text(out / "config.yaml", dump_config(conf))
    write_json(out / "run.json", {"data": str(Path(data).resolve()), "intrinsics": None if K is None else K.tolist()})
    n = len(seq)
    summary = RunSummary(out, n)
    cache = out / "cache"
    feats = FeatureStore(cache, conf.features)
    from ..objects.sources import source_for

    objects = source_for(conf.objects, seq, out / "objects")
    pairs = PairStore(cache, registration_key(conf.features, conf.registration, object_source_key(conf, objects)))
    frames = FrameProvider(seq, feats, conf.registration, objects=objects)
    results: dict[tuple[int, int], PairResult] = {}

    def reg(i, j, context, progress=None, task=None):
        r, was_cached = registered(frames, pairs, i, j, context, conf.features, conf.registration)
        summary.pairs_tried += 1
        summary.pairs_cached += was_cached
        results[(i, j)] = r
        if progress is not None:
            progress.advance(task)
        return r

    with _progress(console) as progress:
        t0 = time.perf_counter()
        task = progress.add_task("features", total=n)
        for k in range(n):
            frames.features_of(k)
            progress.advance(task)
        summary.timings["features"] = time.perf_counter() - t0
        if hasattr(objects, "records"):  # a network: predict every keyframe once, in batches, into the cache
            t0 = time.perf_counter()
            predict_objects(objects, seq, progress)
            summary.timings["objects"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        task = progress.add_task("odometry pairs", total=n - 1)
        for i, j in odometry_pairs(n):
            reg(i, j, "odometry", progress, task)
        failed = [i for i in range(n - 1) if not results[(i, i + 1)].success]
        summary.odometry_failed = len(failed)
        bridges = sorted({(a, b) for i in failed for a in range(max(0, i - conf.graph.bridge_gap + 1), i + 1)
                          for b in range(i + 1, min(n, i + conf.graph.bridge_gap + 1)) if b - a >= 2})
        if bridges:
            task = progress.add_task("bridging failed pairs", total=len(bridges))
            for i, j in bridges:
                reg(i, j, "odometry", progress, task)
        summary.timings["odometry"] = time.perf_counter() - t0

        decisions: dict[tuple[int, int], EdgeDecision] = {}
        edges: list[Edge] = []

        def add(i, j, kind=None, chain=None):
            r = results[(i, j)]
            if chain is not None and j > i + 1:
                path_m, turn_deg = cum_travel[j] - cum_travel[i]
                d = decide(i, j, r, conf.graph, relative(chain[i], chain[j]), float(path_m), float(turn_deg))
            else:
                d = decide(i, j, r, conf.graph)
            if kind:
                d.kind = kind
            decisions[(i, j)] = d
            if d.accepted:
                info = edge_information(r.information, r.T_ij, EDGE_SIGMA_T) * conf.graph.information_scale
                edges.append(Edge(i, j, r.T_ij, info, d.certain, d.kind))

        for i, j in odometry_pairs(n):
            add(i, j)
        for i, j in bridges:
            add(i, j, "bridge")
        summary.bridged = sum(1 for (i, j), d in decisions.items() if d.kind == "bridge" and d.accepted)
        # A frame no edge reaches gets a weak constant-velocity edge, so the graph stays connected.
        reached = {e.j for e in edges if e.i < e.j}
        for k in range(1, n):
            if k not in reached:
                prev = next((e.T_ij for e in edges if e.j == k - 1 and e.i == k - 2), np.eye(4))
                edges.append(_weak_edge(k - 1, k, prev))
                summary.constant_velocity += 1
                d = decisions.setdefault((k - 1, k), EdgeDecision(k - 1, k, "odometry", False, False, "failed"))
                d.decided_by += "; frame bridged by a weak constant-velocity edge"
        initial = chain_poses(n, edges)
        cum_travel = chain_travel(initial)

        t0 = time.perf_counter()
        descriptors = [frames.features_of(k).descriptors for k in range(n)]
        cands = [p for p in loop_candidates(n, descriptors, initial[:, :3, 3], conf.graph.max_all_pairs,
                                            conf.graph.candidates_per_frame) if p not in results]
        summary.loop_candidates = len(cands)
        if cands:
            task = progress.add_task("loop-closure pairs", total=len(cands))
            for i, j in cands:
                reg(i, j, "loop", progress, task)
                add(i, j, chain=initial)
        summary.timings["loops"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    graph = optimize(n, edges, conf.graph.robust, initial)
    summary.timings["graph"] = time.perf_counter() - t0
    for (i, j), w in graph.weights.items():
        d = decisions.get((i, j))
        if d is not None and w < 0.5:
            d.accepted, d.decided_by = False, f"GNC rejected (weight {w:.2f})"
    for d in decisions.values():
        if d.kind == "loop":
            if d.accepted:
                summary.loops_kept += 1
            else:
                rule = d.decided_by.split(":")[0].split(" (")[0].split(" <")[0]
                summary.loops_rejected[rule] = summary.loops_rejected.get(rule, 0) + 1

    t0 = time.perf_counter()
    stamps = seq.timestamps
    est = Trajectory.from_poses(stamps, graph.poses)
    write_tum(out / "trajectory.txt", est)
    write_g2o(out / "pose_graph.g2o", graph)
    write_text(out / "edges.csv", edges_csv(seq, results, decisions, graph.weights))
    report = {"sequence": str(data), "frames": n, "summary": None}
    gt = full_sequence_groundtruth(full_sequence, seq)
    if gt is not None:
        from ..evaluation.pipeline import evaluate
        from ..evaluation.report import markdown_report, plot_ate

        try:
            d, ate_res, _ = evaluate(est, gt, est_name="trajectory.txt", gt_name="ground truth")
        except OmslamError as exc:
            console.print(f"[yellow]no ATE:[/] {exc}")
        else:
            summary.ate_rmse_m, summary.ate_count = d["ate_m"]["rmse"], d["ate_m"]["count"]
            report["evaluation"] = d
            plot_ate(out / "trajectory.png", ate_res, title=f"{seq.name}, stride {conf.stride}")
            write_text(out / "report.md", markdown_report(d) + "\n" + summary_markdown(summary))
    summary.timings["outputs"] = time.perf_counter() - t0
    if conf.mesh:
        from ..fusion.tsdf import FuseConfig
        from .fuse import main as fuse_main

        t0 = time.perf_counter()
        fuse_conf = FuseConfig(depth_max=4.0 if seq.dataset == "scannet" else 3.0)
        fuse_main(Path(data), out / "trajectory.txt", out / "mesh.ply", fuse_conf, K=K)
        summary.timings["mesh"] = time.perf_counter() - t0
    summary.timings["total"] = time.perf_counter() - t_start
    report["summary"] = summary.as_dict()
    write_json(out / "report.json", report)
    if gt is None:
        write_text(out / "report.md", summary_markdown(summary))
    return summary


def chain_travel(chain: np.ndarray) -> np.ndarray:
    """[N x 2] cumulative path length (m) and turn (deg) along the chain, so the travel between any
    two keyframes is one subtraction (loop candidates ask for it thousands of times)."""
    steps = [relative(chain[k], chain[k + 1]) for k in range(len(chain) - 1)]
    per_step = np.array([[np.linalg.norm(T[:3, 3]), rotation_angle_deg(T[:3, :3])] for T in steps]).reshape(-1, 2)
    return np.vstack([np.zeros((1, 2)), np.cumsum(per_step, axis=0)])


def full_sequence_groundtruth(full: Sequence | None, seq: Sequence) -> Trajectory | None:
    return groundtruth_of(full if full is not None else seq)


EDGE_COLUMNS = ["i", "j", "frame_i", "frame_j", "kind", "context", "success", "reason", "matches", "inliers",
                "object_points", "used_objects", "icp_fitness", "icp_rmse", "icp_used", "translation_m", "accepted",
                "certain", "decided_by", "gnc_weight"]


def edges_csv(seq: Sequence, results: dict, decisions: dict, weights: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(EDGE_COLUMNS)
    for (i, j), r in sorted(results.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        d = decisions.get((i, j))
        w.writerow([i, j, seq.records[i].name, seq.records[j].name, d.kind if d else "", r.context, int(r.success),
                    r.reason, r.n_matches, r.inliers.get("keypoints", 0), r.inliers.get("objects", 0),
                    int(r.used_objects), f"{r.icp_fitness:.4f}",
                    "" if not np.isfinite(r.icp_rmse) else f"{r.icp_rmse:.5f}", int(r.icp_used),
                    f"{r.translation:.4f}", int(bool(d and d.accepted)), int(bool(d and d.certain)),
                    d.decided_by if d else "", "" if (i, j) not in weights else f"{weights[(i, j)]:.3f}"])
    return buf.getvalue()


def summary_markdown(s: RunSummary) -> str:
    rows = summary_rows(s)
    return "## Run summary\n\n| | |\n| --- | --- |\n" + "\n".join(f"| {k} | {v} |" for k, v in rows) + "\n"


def summary_rows(s: RunSummary) -> list[tuple[str, str]]:
    rej = ", ".join(f"{k}: {v}" for k, v in sorted(s.loops_rejected.items())) or "none"
    rows = [("frames", str(s.frames)),
            ("pairs registered", f"{s.pairs_tried} ({s.pairs_cached} from cache)"),
            ("odometry failed", f"{s.odometry_failed} (bridged {s.bridged}, constant-velocity {s.constant_velocity})"),
            ("loop candidates", str(s.loop_candidates)),
            ("loop closures kept", str(s.loops_kept)),
            ("loop closures rejected", rej),
            ("ATE rmse", "n/a (no ground truth)" if s.ate_rmse_m is None else
             f"{s.ate_rmse_m * 100:.2f} cm over {s.ate_count} poses (se3 alignment)")]
    rows += [(f"time {k}", f"{v:.1f} s") for k, v in s.timings.items()]
    return rows


def summary_table(s: RunSummary) -> Table:
    t = Table(title=f"omslam run -> {s.out}", title_justify="left", show_header=False)
    t.add_column(style="bold")
    t.add_column()
    for k, v in summary_rows(s):
        t.add_row(k, v)
    return t
