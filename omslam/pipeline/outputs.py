"""The run folder from a ``RunResult``: trajectory, pose graph, edge table, evaluation, mesh, reports.

Each step takes the result and writes its own files; ``write_run_folder`` calls them in order.
"""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..data.frame import Sequence, groundtruth
from ..errors import OmslamError
from ..evaluation.metrics import AteResult
from ..graph.posegraph import write_g2o
from ..io import write_json, write_text
from ..trajectory import Trajectory, write_tum
from . import folder
from .html import read_images, render_report
from .progress import NO_PROGRESS, ProgressLike
from .run import RunResult, RunSummary

EDGE_COLUMNS = [
    "i",
    "j",
    "frame_i",
    "frame_j",
    "kind",
    "context",
    "success",
    "reason",
    "matches",
    "inliers",
    "object_points",
    "used_objects",
    "icp_fitness",
    "icp_rmse",
    "icp_used",
    "overlap",
    "translation_m",
    "accepted",
    "certain",
    "rule",
    "decided_by",
    "gnc_weight",
]


def edges_csv(seq: Sequence, result: RunResult) -> str:
    """One row per pair tried, ordered by (j, i)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(EDGE_COLUMNS)
    weights = result.graph.weights
    for (i, j), r in sorted(result.results.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        d = result.decisions.get((i, j))
        w.writerow(
            [
                i,
                j,
                seq.records[i].name,
                seq.records[j].name,
                d.kind if d else "",
                r.context,
                int(r.success),
                r.reason,
                r.n_matches,
                r.inliers.get("keypoints", 0),
                r.inliers.get("objects", 0),
                int(r.used_objects),
                f"{r.icp_fitness:.4f}",
                "" if not np.isfinite(r.icp_rmse) else f"{r.icp_rmse:.5f}",
                int(r.icp_used),
                f"{r.overlap:.3f}",
                f"{r.translation:.4f}",
                int(bool(d and d.accepted)),
                int(bool(d and d.certain)),
                d.rule.value if d else "",
                d.message if d else "",
                "" if (i, j) not in weights else f"{weights[(i, j)]:.3f}",
            ]
        )
    return buf.getvalue()


def write_results(result: RunResult, out: Path) -> None:
    """trajectory.txt, pose_graph.g2o, edges.csv and segments/segment-K.txt (one per segment)."""
    written = {f"segment-{number}.txt" for number in range(1, len(result.segments) + 1)}
    for stale in (out / "segments").glob("segment-*.txt"):  # written here before, by other results
        if stale.name not in written:
            stale.unlink()
    if not written and (out / "segments").is_dir() and not any((out / "segments").iterdir()):
        (out / "segments").rmdir()
    for number, segment in enumerate(result.segments, 1):
        (out / "segments").mkdir(exist_ok=True)
        write_tum(out / "segments" / f"segment-{number}.txt", segment.trajectory)
    write_tum(out / "trajectory.txt", result.trajectory)
    write_g2o(out / "pose_graph.g2o", result.graph)
    write_text(out / "edges.csv", edges_csv(result.sequence, result))


@dataclass
class RunEvaluation:
    report: dict  # what ``omslam eval`` writes as JSON
    ate: AteResult
    segments: list[AteResult] = field(default_factory=list)  # each segment's, aligned on its own


def evaluate_result(result: RunResult, gt: Trajectory) -> RunEvaluation:
    """ATE/RPE of the run's trajectory against ``gt``, as ``omslam eval`` computes them."""
    from ..evaluation.pipeline import evaluate

    segments = []
    for number, (segment, record) in enumerate(zip(result.segments, result.summary.segments), 1):
        try:  # each in its own frame: aligned to the ground truth on its own
            e, a, _ = evaluate(segment.trajectory, gt, est_name=f"segment-{number}.txt", gt_name="ground truth")
            record["ate_rmse_m"], record["ate_count"] = e["ate_m"]["rmse"], e["ate_m"]["count"]
            segments.append(a)
        except OmslamError as exc:
            record["ate_missing"] = exc.problem
    d, ate_res, _ = evaluate(result.trajectory, gt, est_name="trajectory.txt", gt_name="ground truth")
    result.summary.ate_rmse_m, result.summary.ate_count = d["ate_m"]["rmse"], d["ate_m"]["count"]
    return RunEvaluation(d, ate_res, segments)


def fuse_result(result: RunResult, out: Path, progress: ProgressLike = NO_PROGRESS) -> dict:
    """mesh.ply and mesh.png: every frame of the full sequence fused along the run's trajectory."""
    from ..fusion.tsdf import FuseConfig
    from .fuse import fuse_to_files

    conf = FuseConfig(depth_max=result.conf.mesh_depth_max)
    return fuse_to_files(
        result.full_sequence,
        result.trajectory,
        out / "mesh.ply",
        conf,
        progress=progress,
        where=str(out / "trajectory.txt"),
    )


def write_reports(result: RunResult, evaluation: RunEvaluation | None, out: Path) -> dict:
    """trajectory.png (with ground truth), report.md and report.json."""
    from ..evaluation.report import markdown_report, plot_ate

    s = result.summary
    s.timings["total"] = time.perf_counter() - result.started
    report: dict = {"sequence": result.full_sequence.root, "frames": s.frames, "summary": None}
    if evaluation is not None:
        report["evaluation"] = evaluation.report
        title = f"{result.sequence.name}, stride {result.conf.stride}"
        plot_ate(out / "trajectory.png", evaluation.ate, title=title, segments=evaluation.segments)
        write_text(out / "report.md", markdown_report(evaluation.report) + "\n" + summary_markdown(s))
    else:
        write_text(out / "report.md", summary_markdown(s))
    report["summary"] = s.as_dict()
    write_json(out / "report.json", report)
    return report


def write_run_folder(
    result: RunResult,
    out: Path,
    progress: ProgressLike = NO_PROGRESS,
    warn: Callable[[str], None] = lambda message: None,
) -> RunSummary:
    """Every output of ``omslam run`` into ``out``; a missing ATE (e.g. no matching stamps) is a
    warning, not a failure."""
    t0 = time.perf_counter()
    write_results(result, out)
    gt = groundtruth(result.full_sequence)
    evaluation = None
    if gt is not None:
        try:
            evaluation = evaluate_result(result, gt)
        except OmslamError as exc:
            result.summary.ate_missing = exc.problem
            warn(f"no ATE: {exc}")
    result.summary.timings["outputs"] = time.perf_counter() - t0
    if result.conf.mesh:
        t0 = time.perf_counter()
        try:
            fuse_result(result, out, progress)
        except OmslamError as exc:  # the mesh is optional: the run itself is complete
            warn(f"no mesh: {exc}")
        result.summary.timings["mesh"] = time.perf_counter() - t0
    report = write_reports(result, evaluation, out)
    write_html_report(result, report, out)
    folder.finish(out)
    return result.summary


def write_html_report(result: RunResult, report: dict, out: Path) -> None:
    """report.html from what the run folder now holds (edges.csv, config.yaml, the pictures)."""
    with (out / "edges.csv").open() as fh:
        edges = list(csv.DictReader(fh))
    config = (out / "config.yaml").read_text() if (out / "config.yaml").is_file() else ""
    title = f"omslam run: {result.sequence.name}, stride {result.conf.stride}"
    page = render_report(title, summary_rows(result.summary), report.get("evaluation"), edges, config, read_images(out))
    write_text(out / "report.html", page)


def summary_markdown(s: RunSummary) -> str:
    rows = summary_rows(s)
    return "## Run summary\n\n| | |\n| --- | --- |\n" + "\n".join(f"| {k} | {v} |" for k, v in rows) + "\n"


def ate_text(s: RunSummary) -> str:
    if s.ate_rmse_m is None:
        return f"n/a ({s.ate_missing})"
    coverage = "" if s.registered == s.frames else f", the {s.registered} registered of {s.frames} keyframes"
    return f"{s.ate_rmse_m * 100:.2f} cm over {s.ate_count} poses{coverage} (se3 alignment)"


def segments_text(found: list[dict]) -> str:
    """The segments in one line: keyframes, edges and ATE of each (segments/segment-K.txt)."""
    parts = []
    for number, seg in enumerate(found, 1):
        ate = seg.get("ate_rmse_m")
        ate = f", ATE {ate * 100:.2f} cm over {seg['ate_count']}" if ate is not None else ""
        parts.append(f"segment-{number}.txt: {len(seg['keyframes'])} keyframes, {seg['edges']} edges{ate}")
    return f"{len(found)} in segments/, not linked to the trajectory by any verified edge ({'; '.join(parts)})"


def summary_rows(s: RunSummary) -> list[tuple[str, str]]:
    rej = ", ".join(f"{k}: {v}" for k, v in sorted(s.loops_rejected.items())) or "none"
    unregistered = f" (unregistered: {', '.join(s.unregistered)})" if s.unregistered else ""
    rows = [
        ("frames", str(s.frames)),
        ("registered keyframes", f"{s.registered} of {s.frames}{unregistered}"),
        ("pairs registered", f"{s.pairs_tried} ({s.pairs_cached} from cache)"),
        ("odometry failed", f"{s.odometry_failed} (bridged {s.bridged})"),
        (
            "loop candidates",
            str(s.loop_candidates) + (f" ({s.loops_skipped} skipped: enough per keyframe)" if s.loops_skipped else ""),
        ),
        ("loop closures kept", str(s.loops_kept)),
        ("loop closures rejected", rej),
        ("ATE rmse", ate_text(s)),
    ]
    if s.segments:
        rows.insert(2, ("segments apart", segments_text(s.segments)))
    if s.refinement is not None:
        r = s.refinement
        left = f" ({r['over_budget']} more left out)" if r.get("over_budget") else ""
        weight = f" (weight {r['edge_weight']:.0f})" if r.get("edge_weight") else ""
        text = (
            f"{r['tracks']} keypoint tracks, {r['observations']} observations{left}, {r['between']} edges kept{weight}"
        )
        if r.get("dense_pairs"):
            text += f", {r['dense_pairs']} dense point pairs ({1000 * r['dense_sigma']:.1f} mm noise)"
        if r["failed"]:
            text = f"failed, the pose graph's poses kept: {r['failed']}"
        rows.insert(-1, ("global refinement", text + (" (from cache)" if r.get("from_cache") else "")))
    rows += [(f"time {k}", f"{v:.1f} s") for k, v in s.timings.items()]
    return rows
