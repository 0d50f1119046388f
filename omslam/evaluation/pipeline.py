"""Evaluating trajectory files end to end: read, match, align, measure, write outputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console
from rich.text import Text

from ..errors import ConfigError
from ..io import check_file_target, write_json
from ..trajectory import ASSOCIATIONS, Trajectory, read_tum
from .alignment import ALIGNMENTS
from .metrics import AteResult, ate, match, rpe
from .report import plot_ate, plot_format, result_dict, stats_table, write_evo_zip


def check_options(align: str, association: str, max_diff: float) -> None:
    if align not in ALIGNMENTS:
        raise ConfigError("align", f"unknown alignment {align!r}; choose from {', '.join(ALIGNMENTS)}")
    if association not in ASSOCIATIONS:
        raise ConfigError("association", f"unknown rule {association!r}; choose tum or evo")
    if not max_diff > 0:
        raise ConfigError("max_diff", "must be positive")


def evaluate(
    est: Trajectory,
    gt: Trajectory,
    *,
    align="se3",
    max_diff=0.02,
    offset=0.0,
    association="tum",
    delta=1.0,
    delta_unit="frames",
    all_pairs=False,
    est_name="estimate",
    gt_name="ground truth",
):
    check_options(align, association, max_diff)
    if not np.isfinite(offset):  # nan matched no pose, and the error blamed the files
        raise ConfigError("offset", f"must be a finite number of seconds, got {offset}")
    m = match(gt, est, max_diff, offset, association, gt_name=gt_name, est_name=est_name)
    a = ate(m, align)
    r = rpe(m, delta, delta_unit, all_pairs) if len(m.gt) > 1 else None
    d = result_dict(a, r, gt_name, est_name)
    d["notes"] = [f"{est_name}: {n}" for n in est.notes] + [f"{gt_name}: {n}" for n in gt.notes]
    return d, a, r


def evaluate_files(est_path: Path, gt_path: Path, *, json_path=None, plot=None, evo_zip=None, **kw):
    # Before anything is written: a bad name must not leave the JSON without its plot.
    for target in (json_path, plot, evo_zip):
        if target:
            check_file_target(target)
    if plot:
        plot_format(plot)
    est, gt = read_tum(est_path), read_tum(gt_path)
    d, a, r = evaluate(est, gt, est_name=str(est_path), gt_name=str(gt_path), **kw)
    if json_path:
        write_json(json_path, d)
    if plot:
        plot_ate(plot, a, title=f"{Path(est_path).name} vs {Path(gt_path).name}")
    if evo_zip:
        write_evo_zip(evo_zip, a, str(gt_path), str(est_path))
    return d, a, r


def print_evaluation(console: Console, d: dict, a: AteResult) -> None:
    s = d["settings"]
    settings = (
        f" {s['align']} alignment, {s['association']} association, max diff {s['max_diff']} s, offset {s['offset']} s"
    )
    console.print(Text.assemble(("ATE", "bold"), settings), highlight=False)
    console.print(stats_table("", {"ATE (m)": a.stats}))
    if "rpe" in d:
        from .metrics import Stats

        r = d["rpe"]
        console.print(Text.assemble(("RPE", "bold"), f" delta {r['delta']:g} {r['delta_unit']}"), highlight=False)
        console.print(stats_table("", {"trans (m)": Stats(**r["trans_m"]), "rot (deg)": Stats(**r["rot_deg"])}))
    for note in d.get("notes", []):
        console.print(Text.assemble(("note:", "yellow"), f" {note}"))
