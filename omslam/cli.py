"""The ``omslam`` command line: thin parsers over the package's functions."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .errors import OmslamError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="RGB-D SLAM with object correspondences (ObjectMatch) for low-frame-rate video.")
console = Console()
err_console = Console(stderr=True)


@app.callback()
def _root(version: bool = typer.Option(False, "--version", help="Print the version and exit.")):
    if version:
        from . import __version__

        console.print(f"omslam {__version__}")
        raise typer.Exit(0)


def cli_errors(fn):
    """Turn omslam's errors into one line on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except OmslamError as exc:
            err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            err_console.print("interrupted; rerun the same command to resume")
            raise typer.Exit(130) from None

    return wrapper


@app.command("eval")
@cli_errors
def eval_cmd(
    estimate: Path = typer.Argument(..., help="Estimated trajectory (TUM format)."),
    groundtruth: Path = typer.Argument(..., help="Ground-truth trajectory (TUM format)."),
    align: str = typer.Option("se3", help="Alignment before ATE: se3 (as evaluate_ate.py, evo -a), "
                              "sim3 (evo -as), origin (evo --align_origin) or none."),
    max_diff: float = typer.Option(0.02, help="Largest stamp difference (s) for matching poses."),
    offset: float = typer.Option(0.0, help="Time offset (s) added to the estimate's stamps."),
    association: str = typer.Option("tum", help="tum: one-to-one greedy (associate.py); "
                                    "evo: nearest stamp (evo's sync)."),
    delta: float = typer.Option(1.0, help="RPE distance between compared poses."),
    delta_unit: str = typer.Option("frames", help="RPE delta unit: frames, seconds or meters."),
    all_pairs: bool = typer.Option(False, help="RPE from every pose (TUM evaluate_rpe.py) instead of a "
                                   "chain of poses delta apart (evo's default)."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write all numbers and settings as JSON."),
    plot: Optional[Path] = typer.Option(None, help="Write a PNG: top view and error along the path."),
    evo_zip: Optional[Path] = typer.Option(None, help="Write an evo result zip (for evo_res)."),
):
    """ATE and RPE of a trajectory against ground truth, with the numbers evo and the TUM tools give.

    Example: omslam eval runs/fr1_desk-30/trajectory.txt data/tum/fr1_desk9/groundtruth.txt --plot ate.png
    """
    from .evaluation.pipeline import evaluate_files, print_evaluation

    d, ate, _ = evaluate_files(estimate, groundtruth, align=align, max_diff=max_diff, offset=offset,
                               association=association, delta=delta, delta_unit=delta_unit, all_pairs=all_pairs,
                               json_path=json_path, plot=plot, evo_zip=evo_zip)
    print_evaluation(console, d, ate)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
