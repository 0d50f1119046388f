"""Presenting ATE/RPE results: dictionaries for JSON, rich tables, plots, evo result zips."""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from rich.table import Table

from ..errors import InputError
from ..io import atomic_path
from .metrics import AteResult, RpeResult, Stats

STAT_ORDER = ("rmse", "mean", "median", "std", "min", "max", "sse")


def result_dict(ate: AteResult, rpe: RpeResult | None = None, gt_path: str = "", est_path: str = "") -> dict:
    out = {
        "ground_truth": str(gt_path),
        "estimate": str(est_path),
        "settings": ate.settings,
        "ate_m": ate.stats.as_dict(),
        "alignment": {
            "method": ate.align_method,
            "scale": ate.alignment.scale,
            "matrix_sim3": ate.alignment.matrix.tolist(),
        },
    }
    if rpe is not None:
        out["rpe"] = {
            "delta": rpe.delta,
            "delta_unit": rpe.delta_unit,
            "all_pairs": rpe.all_pairs,
            "trans_m": rpe.trans.as_dict(),
            "rot_deg": rpe.rot.as_dict(),
        }
    return out


def stats_table(title: str, columns: dict[str, Stats], unit_hint: str = "") -> Table:
    table = Table(title=title, title_justify="left")
    table.add_column("statistic")
    for name in columns:
        table.add_column(name, justify="right")
    for key in STAT_ORDER:
        table.add_row(key, *[f"{getattr(s, key):.6f}" for s in columns.values()])
    table.add_row("pairs", *[str(s.count) for s in columns.values()])
    if unit_hint:
        table.caption = unit_hint
    return table


def write_evo_zip(path: str | Path, ate: AteResult, gt_name: str, est_name: str) -> None:
    """A result zip in evo's layout, so ``evo_res`` can merge it with evo's own results."""
    info = {
        "title": f"APE w.r.t. translation part (m), {ate.align_method} alignment (omslam)",
        "ref_name": gt_name,
        "est_name": est_name,
        "label": "APE (m)",
    }
    stats = {k: getattr(ate.stats, k) for k in STAT_ORDER}
    arrays = {
        "error_array": ate.errors,
        "timestamps": ate.stamps,
        "seconds_from_start": ate.stamps - ate.stamps[0],
        "alignment_transformation_sim3": ate.alignment.matrix,
    }
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w") as zf:
            zf.writestr("info.json", json.dumps(info))
            zf.writestr("stats.json", json.dumps(stats))
            for name, arr in arrays.items():
                buf = io.BytesIO()
                np.save(buf, np.asarray(arr))
                zf.writestr(f"{name}.npy", buf.getvalue())


PLOT_FORMATS = ("png", "pdf", "svg")
PLOT_MARGINS = {"left": 0.075, "right": 0.985, "bottom": 0.11, "top": 0.86, "wspace": 0.24}


def plot_format(path: str | Path) -> str:
    """The format a plot at ``path`` is written in, from its suffix (a .pdf got PNG bytes)."""
    fmt = Path(path).suffix.lower().lstrip(".")
    if fmt not in PLOT_FORMATS:
        raise InputError(path, "a plot is written as PNG, PDF or SVG: end its name in .png, .pdf or .svg")
    return fmt


def plot_ate(path: str | Path, ate: AteResult, title: str = "", segments: Sequence[AteResult] = ()) -> None:
    """Top view (x-y of the ground-truth frame) of estimate vs ground truth, and error along the
    path; ``segments`` (trajectories apart from the estimate, each aligned on its own) are drawn
    beside it, dashed."""
    fmt = plot_format(path)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    gt, est = ate.gt_positions, ate.est_positions_aligned
    # Top view: drop the axis along which ground truth varies least (the vertical one indoors).
    drop = int(np.argmin(gt.std(0) if len(gt) > 1 else np.ones(3)))
    ax_ids = [a for a in range(3) if a != drop]
    names = "xyz"
    # Fixed margins, wide enough for tick labels such as -1200 (checked): tight_layout measured every
    # text to place them and was half of the plot's time (0.31 -> 0.17 s on fr1_desk9's demo run).
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw=PLOT_MARGINS)
    a1.plot(gt[:, ax_ids[0]], gt[:, ax_ids[1]], "k-", lw=1.5, label="ground truth")
    a1.plot(est[:, ax_ids[0]], est[:, ax_ids[1]], "-", color="tab:blue", lw=1.2, label="estimate (aligned)")
    # Each pose's error as one segment from its ground truth: one collection (a line per pose drew
    # 0.4 s more at 600 keyframes).
    ties = np.stack([gt[:, ax_ids], est[:, ax_ids]], axis=1)
    a1.add_collection(LineCollection(list(ties), colors="tab:red", linewidths=0.5, alpha=0.6))
    colours = ("tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
    for number, seg in enumerate(segments, 1):
        p, g = seg.est_positions_aligned, seg.gt_positions
        a1.plot(g[:, ax_ids[0]], g[:, ax_ids[1]], "k:", lw=1.0)
        label = f"segment {number} (aligned alone, rmse {seg.stats.rmse * 100:.2f} cm)"
        colour = colours[(number - 1) % len(colours)]
        a1.plot(p[:, ax_ids[0]], p[:, ax_ids[1]], "--", marker=".", color=colour, lw=1.2, label=label)
    a1.set_xlabel(f"{names[ax_ids[0]]} [m]")
    a1.set_ylabel(f"{names[ax_ids[1]]} [m]")
    a1.set_aspect("equal", adjustable="datalim")
    a1.legend(loc="best", fontsize=8)
    a1.set_title("top view")
    t = ate.stamps - ate.stamps[0]
    a2.plot(t, ate.errors * 100, "-", color="tab:red")
    a2.axhline(ate.stats.rmse * 100, color="k", ls="--", lw=1, label=f"rmse {ate.stats.rmse * 100:.2f} cm")
    a2.set_xlabel("time [s]")
    a2.set_ylabel("position error [cm]")
    a2.legend(loc="best", fontsize=8)
    a2.set_title("error along the path")
    fig.suptitle(title or f"ATE ({ate.align_method} alignment)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format=fmt)
    plt.close(fig)


def markdown_report(d: dict) -> str:
    a = d["ate_m"]
    lines = [
        f"# ATE ({d['settings']['align']} alignment, {a['count']} matched poses)",
        "",
        "| statistic | ATE (m) |",
        "| --- | ---: |",
    ]
    lines += [f"| {k} | {a[k]:.6f} |" for k in STAT_ORDER]
    if "rpe" in d:
        r = d["rpe"]
        lines += [
            "",
            f"## RPE (delta {r['delta']:g} {r['delta_unit']})",
            "",
            "| statistic | translation (m) | rotation (deg) |",
            "| --- | ---: | ---: |",
        ]
        lines += [f"| {k} | {r['trans_m'][k]:.6f} | {r['rot_deg'][k]:.6f} |" for k in STAT_ORDER]
    return "\n".join(lines) + "\n"
