"""The ``omslam`` command line: thin parsers over the package's functions."""

from __future__ import annotations

import functools
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from .errors import ConfigError, OmslamError, UntrustedCheckpoint
from .pipeline.configure import build_config

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="RGB-D SLAM with object correspondences (ObjectMatch) for low-frame-rate video.",
)
# markup=False: paths, names and trajectory lines the user gave are printed literally, brackets included.
console = Console(markup=False)
err_console = Console(stderr=True, markup=False)


def _print_version(value: bool) -> None:
    if value:
        from . import __version__

        console.print(f"omslam {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", is_eager=True, callback=_print_version, help="Print the version and exit."
    ),
):
    """RGB-D SLAM with object correspondences (ObjectMatch) for low-frame-rate video."""


# Where the CLI sets a configuration field, errors about that field name the flag.
FLAGS = {
    "stride": "--stride",
    "start": "--start",
    "end": "--end",
    "max_frames": "--max-frames",
    "preset": "--preset",
    "features.extractor": "--matcher",
    "features.max_keypoints": "--max-keypoints",
    "graph.robust": "--robust",
    "graph.loop_enough": "--loop-enough",
    "graph.backend": "--backend",
    "graph.refine": "--refine",
    "objects.source": "--objects",
    "objects.device": "--device",
    "objects.noc_weights": "--noc-weights",
    "objects.id_weights": "--id-weights",
    "objects.scan2cad": "--scan2cad",
    "align": "--align",
    "association": "--association",
    "max_diff": "--max-diff",
    "delta": "--delta",
    "delta_unit": "--delta-unit",
    "integrator": "--integrator",
    "trunc": "--trunc",
    "depth_max": "--depth-max",
    "voxel": "--voxel",
    "every": "--every",
    "max_gap": "--max-gap",
    "offset": "--offset",
    "lr": "--lr",
    "iterations": "--iterations",
    "batch": "--batch",
    "seed": "--seed",
    "threads": "--threads",
    "min_gap": "--min-gap",
    "scene_seed": "--scene-seed",
    "frames": "--frames",
    "fps": "--fps",
    "layout": "--layout",
    "path": "--path",
    "furniture": "--furniture",
    "size": "--width/--height",
    "speed": "--speed",
    "depth_units": "--depth-units",
    "pairs": "--pairs",
    "optimizer": "--optimizer",
    "network_preset": "--preset",
    "shard": "--shard",
    "shards": "--shards",
    "compare": "--compare",
    "backbone": "--backbone",
    "crop_size": "--crop-size",
    "modalities": "--modalities",
}


def error_line(exc: OmslamError) -> str:
    """One line for the user: a configuration field shows as the flag that sets it."""
    if isinstance(exc, ConfigError):
        where = FLAGS.get(exc.field, f"setting {exc.field}")
        return f"{where}: {exc.problem}"
    if isinstance(exc, UntrustedCheckpoint):
        # Every command that loads a user's checkpoint has this flag; train converts the error.
        return f"{exc}. Pass --trust-checkpoint only if you trust where it came from"
    return str(exc)


def cli_errors(fn):
    """Turn omslam's errors into one line on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except OmslamError as exc:
            err_console.print(Text.assemble(("error:", "bold red"), " ", error_line(exc)), soft_wrap=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            err_console.print("interrupted; rerun the same command to resume")
            raise typer.Exit(130) from None

    return wrapper


def _progress() -> Progress:
    """Progress bars on stderr (nothing when stderr is not a terminal)."""
    return Progress(
        TextColumn("{task.description:<22}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=False,
        disable=not err_console.is_terminal,
    )


def _warn(message: str) -> None:
    err_console.print(Text.assemble(("warning:", "yellow"), " ", message), soft_wrap=True)


@app.command("eval")
@cli_errors
def eval_cmd(
    estimate: Path = typer.Argument(..., help="Estimated trajectory (TUM format)."),
    groundtruth: Path = typer.Argument(..., help="Ground-truth trajectory (TUM format)."),
    align: str = typer.Option(
        "se3",
        help="Alignment before ATE: se3 (as evaluate_ate.py, evo -a), "
        "sim3 (evo -as), origin (evo --align_origin) or none.",
    ),
    max_diff: float = typer.Option(0.02, help="Largest stamp difference (s) for matching poses."),
    offset: float = typer.Option(0.0, help="Time offset (s) added to the estimate's stamps."),
    association: str = typer.Option(
        "tum", help="tum: one-to-one greedy (associate.py); evo: nearest stamp (evo's sync)."
    ),
    delta: float = typer.Option(1.0, help="RPE distance between compared poses."),
    delta_unit: str = typer.Option("frames", help="RPE delta unit: frames, seconds or meters."),
    all_pairs: bool = typer.Option(
        False, help="RPE from every pose (TUM evaluate_rpe.py) instead of a chain of poses delta apart (evo's default)."
    ),
    json_path: Path | None = typer.Option(None, "--json", help="Write all numbers and settings as JSON."),
    plot: Path | None = typer.Option(
        None, help="Write a plot (.png, .pdf or .svg): top view and error along the path."
    ),
    evo_zip: Path | None = typer.Option(None, help="Write an evo result zip (for evo_res)."),
):
    """ATE and RPE of a trajectory against ground truth, with the numbers evo and the TUM tools give.

    Example: omslam eval runs/fr1_desk-30/trajectory.txt data/tum/fr1_desk9/groundtruth.txt --plot ate.png
    """
    from .evaluation.pipeline import evaluate_files, print_evaluation

    d, ate, _ = evaluate_files(
        estimate,
        groundtruth,
        align=align,
        max_diff=max_diff,
        offset=offset,
        association=association,
        delta=delta,
        delta_unit=delta_unit,
        all_pairs=all_pairs,
        json_path=json_path,
        plot=plot,
        evo_zip=evo_zip,
    )
    print_evaluation(console, d, ate)


def _run_options(
    stride=None,
    start=None,
    end=None,
    max_frames=None,
    matcher=None,
    max_keypoints=None,
    robust=None,
    loop_filters=None,
    objects=None,
    mesh=None,
    scan2cad=None,
) -> dict:
    return {
        "stride": stride,
        "start": start,
        "end": end,
        "max_frames": max_frames,
        "features.extractor": matcher,
        "features.max_keypoints": max_keypoints,
        "graph.robust": robust,
        "graph.loop_filters": loop_filters,
        "objects.source": objects,
        "mesh": mesh,
        "objects.scan2cad": None if scan2cad is None else str(scan2cad),
    }


def _network_settings(
    noc_weights=None, id_weights=None, device=None, trust_checkpoint=False, partial_load=False
) -> dict:
    """The network flags as configuration fields (None: not given)."""
    return {
        "objects.noc_weights": None if noc_weights is None else str(noc_weights),
        "objects.id_weights": None if id_weights is None else str(id_weights),
        "objects.device": device,
        "objects.trust_checkpoint": True if trust_checkpoint else None,
        "objects.partial_load": True if partial_load else None,
    }


def _intrinsics(value: str | None):
    if value is None:
        return None
    from .data.intrinsics import parse_intrinsics_option

    return parse_intrinsics_option(value)


def _depth_units(metres_per_unit: float | None) -> float | None:
    """--depth-scale is metres per depth unit (RealSense's convention); readers use units per metre."""
    import math

    if metres_per_unit is None:
        return None
    if not (math.isfinite(metres_per_unit) and metres_per_unit > 0):
        raise OmslamError("--depth-scale", f"must be a positive number of metres per depth unit, got {metres_per_unit}")
    if metres_per_unit > 1:
        raise OmslamError(
            "--depth-scale",
            f"is metres per depth unit; {metres_per_unit:g} looks like units per metre: pass {1 / metres_per_unit:g}",
        )
    return 1.0 / metres_per_unit


def _open_data(data: Path, intrinsics=None, depth_scale=None, fps=None, poses=None):
    """The sequence at ``data`` with the user's overrides; K is returned too (run.json records it)."""
    import math

    from .data import open_sequence

    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise OmslamError("--fps", f"must be a positive frame rate, got {fps}")
    K = _intrinsics(intrinsics)
    return open_sequence(data, K, _depth_units(depth_scale), fps, poses), K


DepthScaleOpt = typer.Option(
    None, "--depth-scale", help="Metres per depth unit (0.001 for millimetres), overriding the data's."
)
FpsOpt = typer.Option(None, "--fps", help="Frame rate, for layouts without timestamps (default 30).")
PosesOpt = typer.Option(None, "--poses", help="Ground-truth TUM trajectory, for layouts without poses.")
StrideOpt = typer.Option(None, help="Use every N-th frame (preset: 30 for TUM, 20 for ScanNet).")
MatcherOpt = typer.Option(None, "--matcher", help="Keypoints: aliked (default), disk (both + LightGlue) or sift.")
NocWeightsOpt = typer.Option(
    None, "--noc-weights", help="NOC network: the release's model_sym.pth or an omslam checkpoint (omslam train noc)."
)
IdWeightsOpt = typer.Option(
    None,
    "--id-weights",
    help="Identification network: the release's all_5/ folder or an omslam checkpoint (omslam train objectid).",
)
DeviceOpt = typer.Option(None, "--device", help="auto (CUDA when present), cpu or cuda.")
TrustOpt = typer.Option(
    False,
    "--trust-checkpoint",
    help="Allow checkpoints that need arbitrary code to unpickle (only for files from a source you trust).",
)
PartialOpt = typer.Option(
    False, "--partial-load", help="Load checkpoints with missing, unexpected or mis-shaped tensors (they are listed)."
)


@app.command("run")
@cli_errors
def run_cmd(
    data: Path = typer.Argument(
        ...,
        help="A sequence: TUM, ScanNet export or .sens, Open3D recorder, RealSense .bag, 7-Scenes, "
        "or a colour + depth folder.",
    ),
    out: Path | None = typer.Option(None, help="Run folder (default runs/<sequence>-<stride>)."),
    preset_name: str | None = typer.Option(None, "--preset", help="tum or scannet (default: from the data)."),
    config: Path | None = typer.Option(None, help="YAML file overriding preset settings (e.g. a config.yaml)."),
    stride: int | None = StrideOpt,
    start: int | None = typer.Option(None, help="First frame index."),
    end: int | None = typer.Option(None, help="Stop before this frame index."),
    max_frames: int | None = typer.Option(None, help="Use at most this many keyframes."),
    matcher: str | None = MatcherOpt,
    max_keypoints: int | None = typer.Option(None, help="Keypoints per frame (default 1024)."),
    robust: str | None = typer.Option(None, help="Loop-closure robustness: gnc (default), cauchy, huber, dcs, none."),
    backend: str | None = typer.Option(
        None, help="Pose graph: gtsam (default) or open3d (the paper's global_optimization, line process)."
    ),
    refine: bool | None = typer.Option(
        None,
        "--refine/--no-refine",
        help="After the pose graph, refine every pose over the keypoint tracks of the accepted edges, "
        "the edges kept beside them (on by default; BENCHMARKS.md says where it helps and where not).",
    ),
    loop_enough: int | None = typer.Option(
        None,
        "--loop-enough",
        help="A keyframe stops trying loop candidates (most similar first) once this many passed (0: try all).",
    ),
    loop_filters: bool | None = typer.Option(
        None,
        "--loop-filters/--no-loop-filters",
        help="The paper's loop-closure translation filters (ScanNet preset: on).",
    ),
    objects: str | None = typer.Option(
        None,
        help="Object correspondences: none (default), gt (omslam synth "
        "truth, or Scan2CAD with --scan2cad) or network (--noc-weights, --id-weights).",
    ),
    scan2cad: Path | None = typer.Option(None, help="Scan2CAD full_annotations.json (with --objects gt on ScanNet)."),
    noc_weights: Path | None = NocWeightsOpt,
    id_weights: Path | None = IdWeightsOpt,
    device: str | None = DeviceOpt,
    trust_checkpoint: bool = TrustOpt,
    partial_load: bool = PartialOpt,
    mesh: bool | None = typer.Option(None, "--mesh/--no-mesh", help="Fuse mesh.ply (and mesh.png) after the run."),
    intrinsics: str | None = typer.Option(None, help="fx,fy,cx,cy or an intrinsics file, overriding the data's."),
    depth_scale: float | None = DepthScaleOpt,
    fps: float | None = FpsOpt,
    poses: Path | None = PosesOpt,
    force: bool = typer.Option(False, "--force", help="Write into --out even if it is a folder omslam did not make."),
    rerun: bool = typer.Option(
        False, "--rerun", help="Also write run.rrd for the Rerun viewer (the viewer extra: omslam\\[viewer])."
    ),
):
    # Long only by its options (one typer parameter each); the body builds the config, opens the
    # data, prints the warnings it gives before a long run and runs.
    """Register a sequence at a low frame rate: trajectory, pose graph, edges, ATE report (and
    segments/: verified keyframes that nothing links to the trajectory, each on its own).

    Example: omslam run rgbd_dataset_freiburg1_desk --stride 30
    A rerun with the same --out reuses cached features, pair results and refined poses (resume after a kill).
    """

    conf = build_config(
        data,
        preset_name,
        config,
        **_run_options(
            stride, start, end, max_frames, matcher, max_keypoints, robust, loop_filters, objects, mesh, scan2cad
        ),
        **_network_settings(noc_weights, id_weights, device, trust_checkpoint, partial_load),
        **{"graph.loop_enough": loop_enough, "graph.backend": backend, "graph.refine": refine},
    )
    full, K = _open_data(data, intrinsics, depth_scale, fps, poses)
    from .data.inspect import describe
    from .pipeline.run import keyframe_spacing_warning

    for warning in describe(full, depth_frames=4).warnings:  # the ones omslam info gives, before a long run
        _warn(f"{data}: {warning}")
    if spacing := keyframe_spacing_warning(full, conf):
        _warn(f"{data}: {spacing}")
    _run_and_write(conf, full, out or Path("runs") / f"{full.name}-{conf.stride}", K, force, "yes" if rerun else "no")


def _run_and_write(conf, full, out: Path, K=None, force: bool = False, recording: str = "no") -> None:
    """Run, write the run folder, print the summary; ``recording``: no, yes (the viewer's run.rrd,
    rerun-sdk required up front) or if-installed (the demo)."""
    from .pipeline import folder
    from .pipeline.outputs import write_run_folder
    from .pipeline.run import run
    from .pipeline.view import viewer_available, write_recording

    if recording == "yes" and not viewer_available():
        raise OmslamError("--rerun", "the viewer needs rerun-sdk: pip install 'omslam[viewer]'")
    try:
        with _progress() as progress:
            result = run(conf, full, out, K, progress, force)
            summary = write_run_folder(result, out, progress, _warn)
    except OmslamError as exc:
        folder.finish(out, error_line(exc))
        raise
    except KeyboardInterrupt:
        folder.finish(out, "interrupted")
        raise
    console.print(summary_table(summary))
    if recording == "yes" or (recording == "if-installed" and viewer_available()):
        console.print(f"viewer recording: {write_recording(out, full)} (open it with: rerun {out / 'run.rrd'})")
    elif recording == "if-installed":
        _warn("no viewer recording: pip install 'omslam[viewer]' for run.rrd (omslam view)")


def summary_table(s) -> Table:
    from .pipeline.outputs import summary_rows

    t = Table(title=f"omslam run -> {s.out}", title_justify="left", show_header=False)
    t.add_column(style="bold")
    t.add_column()
    for k, v in summary_rows(s):
        t.add_row(k, v)
    return t


@app.command("info")
@cli_errors
def info_cmd(
    data: Path = typer.Argument(..., help="A sequence, in any layout omslam run reads."),
    intrinsics: str | None = typer.Option(None, help="fx,fy,cx,cy or an intrinsics file, overriding the data's."),
    depth_scale: float | None = DepthScaleOpt,
    fps: float | None = FpsOpt,
    poses: Path | None = PosesOpt,
    depth_frames: int = typer.Option(8, help="Frames decoded for the depth figures."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON (for scripts)."),
):
    """What omslam detects in a capture and will use, with warnings for what looks wrong.

    Example: omslam info my_capture --depth-scale 0.001 --fps 15
    """
    import json

    from .data.inspect import describe

    if depth_frames < 1:
        raise OmslamError("--depth-frames", "must be at least 1")
    info = describe(_open_data(data, intrinsics, depth_scale, fps, poses)[0], depth_frames)
    if as_json:
        console.print_json(json.dumps(info.to_dict()))
    else:
        console.print(info_table(info))
        for warning in info.warnings:
            _warn(warning)


def info_table(info) -> Table:
    def size(s):
        return "?" if s is None else f"{s[0]}x{s[1]}"

    k = info.intrinsics
    pct = info.depth_percentiles_m
    rate = "" if info.frame_rate_hz is None else f"{info.frame_rate_hz:.3g} Hz, "
    rows = [
        ("layout", info.layout),
        ("frames", f"{info.frames} ({rate}{info.duration_s:.1f} s; stamps: {info.stamps_from})"),
        ("colour / depth size", f"{size(info.color_size)} / {size(info.depth_size)}"),
        ("intrinsics", f"fx {k['fx']:.2f} fy {k['fy']:.2f} cx {k['cx']:.2f} cy {k['cy']:.2f} ({info.intrinsics_from})"),
        ("depth unit", f"{1 / info.depth_units_per_metre:.6g} m ({info.depth_scale_from})"),
        (
            "depth (m)",
            " / ".join(f"{name} {v:.2f}" for name, v in pct.items()) + f" over {info.depth_frames} frames"
            if pct
            else "no valid depth",
        ),
        ("valid depth", f"{100 * info.valid_depth_share:.1f} %"),
        ("ground truth", f"{info.groundtruth_frames} of {info.frames} frames"),
    ]
    t = Table(title=f"omslam info {info.path}", title_justify="left", show_header=False)
    t.add_column(style="bold")
    t.add_column()
    for name, value in rows:
        t.add_row(name, value)
    return t


@app.command("demo")
@cli_errors
def demo_cmd(out: Path = typer.Option(Path("runs/demo"), help="Run folder.")):
    """Run the whole pipeline on the TUM fr1/desk frames that ship with omslam and print the ATE."""
    import os

    from .data import open_sequence

    data = Path(os.environ.get("OMSLAM_DEMO_DATA", Path(__file__).resolve().parents[1] / "data" / "tum" / "fr1_desk9"))
    if not (data / "rgb.txt").is_file():
        raise OmslamError(data, "the demo data is missing (run omslam demo from a checkout of the repository)")
    conf = build_config(data, "tum", None, stride=2)
    _run_and_write(conf, open_sequence(data), out, recording="if-installed")


@app.command("view")
@cli_errors
def view_cmd(run_dir: Path = typer.Argument(..., help="A complete run folder.")):
    """Write RUN_DIR/run.rrd: cameras, images, point clouds, trajectories, edges and mesh for the Rerun
    viewer (pip install 'omslam\\[viewer]'; open it with: rerun RUN_DIR/run.rrd)."""
    from .pipeline.view import write_recording

    path = write_recording(run_dir)
    console.print(f"wrote {path} (open it with: rerun {path})")


@app.command("pairs")
@cli_errors
def pairs_cmd(
    data: Path = typer.Argument(..., help="A sequence, or a folder of ScanNet scenes for 'scene id0 id1' lines."),
    pairs: Path = typer.Option(..., "--pairs", help="Pairs file: 'i j [overlap]' or 'scene id0 id1 [overlap]'."),
    matcher: str | None = MatcherOpt,
    max_keypoints: int | None = typer.Option(None, help="Keypoints per frame (default 1024)."),
    json_path: Path | None = typer.Option(None, "--json", help="Per-pair records and recall tables as JSON."),
    cache: Path | None = typer.Option(
        None, help="Cache folder for features and results, a folder per sequence in it (default: none)."
    ),
    intrinsics: str | None = typer.Option(None, help="fx,fy,cx,cy or an intrinsics file."),
    objects: str | None = typer.Option(None, help="Object correspondences: none (default), gt or network."),
    scan2cad: Path | None = typer.Option(None, help="Scan2CAD full_annotations.json (with --objects gt)."),
    noc_weights: Path | None = NocWeightsOpt,
    id_weights: Path | None = IdWeightsOpt,
    device: str | None = DeviceOpt,
    trust_checkpoint: bool = TrustOpt,
    partial_load: bool = PartialOpt,
    noc_noise: float = typer.Option(0.0, help="Perturb ground-truth NOCs by this Gaussian sigma (NOC units)."),
    scale_error: float = typer.Option(0.0, help="Perturb object scales by this relative sigma."),
    wrong_id_rate: float = typer.Option(0.0, help="Give this fraction of observations a wrong identity."),
):
    """Register frame pairs and report pose recall at 5/10, 10/20 and 15/30 (deg/cm), by overlap."""
    from .io import check_file_target, write_json
    from .pipeline.pairs import json_ready, parse_pairs, recall_table, run_pairs

    if not pairs.is_file():
        raise OmslamError(pairs, "pairs file is missing")
    if json_path is not None:  # refused before the work, not after it
        check_file_target(json_path)
    specs = parse_pairs(pairs.read_text(), pairs)
    layout_probe = data if specs[0].scene is None else data / specs[0].scene
    conf = build_config(
        layout_probe,
        None,
        None,
        **_run_options(matcher=matcher, max_keypoints=max_keypoints, objects=objects, scan2cad=scan2cad),
        **_network_settings(noc_weights, id_weights, device, trust_checkpoint, partial_load),
        **{"objects.noc_noise": noc_noise, "objects.scale_error": scale_error, "objects.wrong_id_rate": wrong_id_rate},
    )
    with _progress() as progress:
        res = run_pairs(conf, data, specs, cache, K=_intrinsics(intrinsics), progress=progress, pairs_path=str(pairs))
    console.print(recall_table(res, f"pose recall, {conf.features.extractor}, {len(specs)} pairs, {res.seconds:.1f} s"))
    if json_path:
        write_json(json_path, json_ready(res))


@app.command("objects")
@cli_errors
def objects_cmd(
    data: Path = typer.Argument(
        ..., help="A sequence, in any layout omslam run reads (TUM, ScanNet, a colour + depth folder...)."
    ),
    out: Path = typer.Option(..., help="Run folder; observations are cached in <out>/objects/."),
    noc_weights: Path | None = NocWeightsOpt,
    id_weights: Path | None = IdWeightsOpt,
    vis: bool = typer.Option(False, "--vis", help="Write <out>/objects/vis/<frame>.png: masks, classes, NOC colours."),
    stride: int = typer.Option(1, help="Use every N-th frame."),
    start: int = typer.Option(0, help="First frame index."),
    end: int | None = typer.Option(None, help="Stop before this frame index."),
    max_frames: int | None = typer.Option(None, help="At most this many frames."),
    batch: int = typer.Option(4, help="Frames per network batch."),
    device: str | None = DeviceOpt,
    trust_checkpoint: bool = TrustOpt,
    partial_load: bool = PartialOpt,
    intrinsics: str | None = typer.Option(None, help="fx,fy,cx,cy or an intrinsics file."),
    depth_scale: float | None = DepthScaleOpt,
    fps: float | None = FpsOpt,
):
    """Detect objects with the NOC and identification networks and cache them for omslam run.

    Example: omslam objects scans/scene0000_00 --out runs/s0 --noc-weights model_sym.pth --id-weights all_5 --vis
    """
    from .config import RunConfig, apply_overrides
    from .pipeline.objects import main

    if stride < 1 or batch < 1:
        raise OmslamError("--stride/--batch", "must be at least 1")
    conf = apply_overrides(
        RunConfig(),
        {
            "objects.source": "network",
            **{
                k: v
                for k, v in _network_settings(noc_weights, id_weights, device, trust_checkpoint, partial_load).items()
                if v is not None
            },
        },
    ).objects
    seq = _open_data(data, intrinsics, depth_scale, fps)[0].subsample(stride, start, end, max_frames)
    if len(seq) == 0:
        raise OmslamError(data, "no frames selected")
    with _progress() as progress:
        res = main(conf, seq, out, vis, batch, progress)
    console.print(
        f"{res.frames} frames, {res.detections} detections "
        f"({', '.join(f'{c} {n}' for c, n in sorted(res.per_class.items())) or 'none'}); cache {res.cache}"
    )


checkpoints_app = typer.Typer(no_args_is_help=True, help="Inspect network checkpoints.")
app.add_typer(checkpoints_app, name="checkpoints")


@checkpoints_app.command("check")
@cli_errors
def checkpoints_check_cmd(
    path: Path = typer.Argument(..., help="model_sym.pth, the all_5/ folder, or an omslam checkpoint."),
    trust_checkpoint: bool = TrustOpt,
    full: bool = typer.Option(False, "--full", help="List every missing / unexpected / mis-shaped tensor."),
):
    """Print what a checkpoint contains and whether it loads completely into omslam's networks (exit 1 if not)."""
    from .objects.checkpoints import describe

    info = describe(path, trust_checkpoint)
    console.print(f"{info['path']}: {info['kind']}, {info['tensors']} tensors, {info['values']:,} values")
    console.print(f"top-level modules: {', '.join(info['prefixes'])}")
    if info.get("extra_entries"):
        console.print(f"other entries: {', '.join(info['extra_entries'])}")
    if info.get("config"):
        console.print(f"config: {info['config']}")
    lines = info["report"]
    shown = lines if full else lines[:21]
    for line in shown:
        console.print(f"  {line}", highlight=False)
    if len(shown) < len(lines):
        console.print(f"  ... {len(lines) - len(shown)} more (--full)")
    console.print(Text("loads completely") if info["loads"] else Text("does not load completely", style="bold red"))
    if not info["loads"]:
        raise typer.Exit(1)


train_app = typer.Typer(no_args_is_help=True, help="Train the NOC or the identification network.")
app.add_typer(train_app, name="train")


def _train(
    network: str,
    data: list[Path],
    out: Path,
    val: list[Path] | None,
    preset_name: str | None,
    recipe: str | None,
    iterations,
    batch,
    lr,
    optimizer,
    seed,
    threads,
    scan2cad,
    resume,
    min_gap,
    network_overrides: dict,
):
    from dataclasses import replace

    from .objects.dataset import open_dataset
    from .objects.training import TRAIN_PRESETS, train

    recipe = recipe or f"{network}-cpu"
    if recipe not in TRAIN_PRESETS or TRAIN_PRESETS[recipe].network != network:
        names = [k for k, v in TRAIN_PRESETS.items() if v.network == network]
        raise OmslamError("--recipe", f"unknown recipe {recipe!r}; choose {', '.join(names)}")
    changes = {
        "preset": preset_name,
        "iterations": iterations,
        "batch": batch,
        "lr": lr,
        "optimizer": optimizer,
        "seed": seed,
        "threads": threads,
        "min_gap": min_gap,
    }
    conf = replace(
        TRAIN_PRESETS[recipe],
        **{k: v for k, v in changes.items() if v is not None},
        network_overrides={k: v for k, v in network_overrides.items() if v is not None},
    )
    conf.check()
    ds = open_dataset(data, scan2cad)
    val_ds = open_dataset(val, scan2cad) if val else None
    with _progress() as progress:
        res = train(conf, ds, out, val_ds, resume, progress)
    last = [h for h in res["history"] if "loss" in h][-1]
    vals = [h["validation"] for h in res["history"] if "validation" in h]
    console.print(
        f"step {res['step']}: loss {last['loss']:.4f}; checkpoint {out / 'model.pth'}; curves {out / 'loss.png'}"
    )
    if vals:
        console.print(f"validation: {vals[-1]}")


TrainData = typer.Argument(..., help="omslam synth folders (or ScanNet scenes with --scan2cad).")
TrainOut = typer.Option(
    ..., help="Output folder (new, empty or an earlier training's): model.pth, last.pth, train.json, loss.png."
)
ValOpt = typer.Option(None, "--val", help="Held-out folders for periodic validation (repeatable).")
RecipeOpt = typer.Option(None, "--recipe", help="Training recipe: <network>-cpu (default) or <network>-paper.")
PresetOpt = typer.Option(None, "--preset", help="Network size: cpu_small or release.")
Scan2cadTrainOpt = typer.Option(None, "--scan2cad", help="Scan2CAD full_annotations.json for ScanNet scenes.")
ResumeOpt = typer.Option(False, "--resume", help="Continue from <out>/last.pth.")


@train_app.command("noc")
@cli_errors
def train_noc_cmd(
    data: list[Path] = TrainData,
    out: Path = TrainOut,
    val: list[Path] | None = ValOpt,
    recipe: str | None = RecipeOpt,
    preset_name: str | None = PresetOpt,
    iterations: int | None = typer.Option(None),
    batch: int | None = typer.Option(None),
    lr: float | None = typer.Option(None),
    optimizer: str | None = typer.Option(None, help="adam or sgd."),
    seed: int | None = typer.Option(None),
    threads: int | None = typer.Option(None),
    scan2cad: Path | None = Scan2cadTrainOpt,
    resume: bool = ResumeOpt,
    backbone: str | None = typer.Option(None, help="resnet18 or resnet50 (overrides the preset)."),
    input_scale: float | None = typer.Option(None, help="Resize frames by this before the network."),
    modalities: str | None = typer.Option(None, help="Comma list among color,depth,normal."),
):
    """Train the NOC network (Mask R-CNN + NOC, scale, symmetry heads) on frames with object truth.

    Example: omslam train noc runs/synth1 runs/synth2 --val runs/synth9 --out runs/noc --iterations 2000
    """
    _train(
        "noc",
        data,
        out,
        val,
        preset_name,
        recipe,
        iterations,
        batch,
        lr,
        optimizer,
        seed,
        threads,
        scan2cad,
        resume,
        None,
        {
            "backbone": backbone,
            "input_scale": input_scale,
            "modalities": None if modalities is None else modalities.split(","),
        },
    )


@train_app.command("objectid")
@cli_errors
def train_objectid_cmd(
    data: list[Path] = TrainData,
    out: Path = TrainOut,
    val: list[Path] | None = ValOpt,
    recipe: str | None = RecipeOpt,
    preset_name: str | None = PresetOpt,
    iterations: int | None = typer.Option(None),
    batch: int | None = typer.Option(None),
    lr: float | None = typer.Option(None),
    optimizer: str | None = typer.Option(None, help="adam or sgd."),
    seed: int | None = typer.Option(None),
    threads: int | None = typer.Option(None),
    scan2cad: Path | None = Scan2cadTrainOpt,
    resume: bool = ResumeOpt,
    min_gap: int | None = typer.Option(None, help="Positives at least this many frames apart."),
    crop_size: int | None = typer.Option(None, help="Crop size in pixels (release 224, >= 112)."),
    background: bool | None = typer.Option(None, "--background/--no-background", help="The background branches."),
):
    """Train the identification network with a triplet loss on frames with object truth.

    Example: omslam train objectid runs/synth1 runs/synth2 --val runs/synth9 --out runs/objectid
    """
    _train(
        "objectid",
        data,
        out,
        val,
        preset_name,
        recipe,
        iterations,
        batch,
        lr,
        optimizer,
        seed,
        threads,
        scan2cad,
        resume,
        min_gap,
        {"crop_size": crop_size, "background": background},
    )


@app.command("synth")
@cli_errors
def synth_cmd(
    out: Path = typer.Argument(
        ..., help="Output folder: new, empty, or an earlier rendering (replaced once this one is complete)."
    ),
    scene_seed: int = typer.Option(0, help="Seed of the room, furniture, path and noise (same seed, same data)."),
    frames: int = typer.Option(60, help="Number of frames."),
    fps: float = typer.Option(30.0, help="Frame rate of the rendered sequence."),
    speed: float = typer.Option(0.3, help="Camera speed: m/s for walk and orbit, rad/s for look."),
    path: str = typer.Option(
        "walk",
        help="Camera path: walk (around the room), orbit (an object), look (turn in place), "
        "sweep (look left and right; --speed: peak turn rate).",
    ),
    layout: str = typer.Option(
        "tum",
        help="tum (rgb/, depth/ /5000, rgb.txt ...), scannet (color/, depth/ mm, pose/), open3d (color/, "
        "depth/, camera_intrinsic.json, config.json), 7scenes (frame-N.color.png ...) or folder (rgb/, depth/ mm).",
    ),
    width: int = typer.Option(640),
    height: int = typer.Option(480),
    pairs: int = typer.Option(0, help="Pair mode: sample N pairs per overlap bin into pairs.txt."),
    clean: bool = typer.Option(False, help="Turn every noise source off (exact data)."),
    depth_units: float = typer.Option(0.0, help="Depth units per metre in the files (0: the layout's own)."),
    furniture: str = typer.Option(
        "scattered",
        help="scattered (6-10 pieces anywhere) or furnished (as dense as ScanNet rooms: walls lined, "
        "tables with chairs round them).",
    ),
):
    """Render a synthetic RGB-D room with furniture: exact poses, instance masks, NOCs, objects.json.

    Example: omslam synth runs/synth0 --scene-seed 0 --frames 300 --fps 30 --pairs 20
    """
    from .synth.generate import SynthConfig, generate

    conf = SynthConfig(
        scene_seed,
        frames,
        fps,
        speed,
        path,
        layout,
        width,
        height,
        pairs=pairs,
        clean=clean,
        depth_units=depth_units,
        furniture=furniture,
    )
    with _progress() as progress:
        info = generate(conf, out, progress)
    console.print(
        f"wrote {frames} frames ({layout} layout, {info['objects']} objects"
        + (f", {info['pairs']} pairs" if "pairs" in info else "")
        + f") to {out}"
    )


@app.command("fuse")
@cli_errors
def fuse_cmd(
    source: Path = typer.Argument(
        ..., help="A run folder (uses its data and trajectory), or a sequence with --trajectory."
    ),
    trajectory: Path | None = typer.Option(None, help="TUM trajectory to fuse along (e.g. ground truth)."),
    out: Path | None = typer.Option(None, help="Mesh path (.ply); default <run>/mesh.ply or mesh.ply."),
    voxel: float = typer.Option(0.01, help="Voxel size (m)."),
    trunc: float = typer.Option(0.04, help="TSDF truncation (m)."),
    depth_max: float = typer.Option(3.0, help="Ignore depth beyond this (m)."),
    integrator: str = typer.Option("scalable", help="scalable (ScalableTSDFVolume) or vbg (VoxelBlockGrid)."),
    every: int = typer.Option(1, help="Fuse every n-th frame."),
    max_gap: float = typer.Option(1.5, help="Skip frames between trajectory poses further apart than this (s)."),
    compare: Path | None = typer.Option(None, help="Reference mesh (PLY) to score against, after alignment."),
    compare_gt: bool = typer.Option(False, help="Score against a mesh fused along the ground-truth trajectory."),
    intrinsics: str | None = typer.Option(None, help="fx,fy,cx,cy or an intrinsics file."),
):
    """Fuse a coloured TSDF mesh from a sequence and a trajectory, with a picture and optional accuracy.

    Examples: omslam fuse runs/demo    |    omslam fuse data/tum/fr1_desk9 --trajectory gt.txt --out gt.ply
    """
    from .fusion.tsdf import FuseConfig
    from .pipeline.fuse import main as fuse_main
    from .pipeline.fuse import main_run_folder

    K = _intrinsics(intrinsics)
    conf = FuseConfig(voxel, trunc, depth_max, integrator, max_gap=max_gap, every=every)
    with _progress() as progress:
        if trajectory is None:  # a run folder: its data as the run read it, along its trajectory
            out = out or source / "mesh.ply"
            rep = main_run_folder(source, out, conf, K, compare, compare_gt, progress)
        else:
            out = out or Path("mesh.ply")
            rep = fuse_main(source, trajectory, out, conf, K, compare, compare_gt, progress=progress)
    console.print(
        f"mesh {rep['mesh']}: {rep['vertices']} vertices from {rep['frames_fused']} frames in {rep['seconds']:.1f} s"
    )
    if "accuracy" in rep:
        a = rep["accuracy"]
        console.print(
            f"accuracy {a['accuracy_mean_m'] * 100:.2f} cm, completeness {a['completeness_mean_m'] * 100:.2f} cm, "
            f"Chamfer {a['chamfer_m'] * 100:.2f} cm, F-score@5cm {a['fscore']:.3f}"
        )


@app.command("batch")
@cli_errors
def batch_cmd(
    manifest: Path = typer.Argument(..., help="CSV (name,data,stride,options) or YAML (jobs: / grid:) manifest."),
    out: Path = typer.Option(..., help="Folder of the job folders and summary.csv / summary.md."),
    jobs: int = typer.Option(
        1,
        "--jobs",
        help="Jobs run at once; each gets its share of the cores for its threads "
        "(OMP_NUM_THREADS and OPENCV_FOR_THREADS_NUM, unless set).",
    ),
    shard: str | None = typer.Option(
        None,
        help="Run shard I/N of the jobs (I from 0); default from the array-job "
        "environment (JOB_COMPLETION_INDEX, SLURM_ARRAY_TASK_ID, AWS_BATCH_JOB_ARRAY_INDEX).",
    ),
    shards: int | None = typer.Option(None, help="Number of shards, where the environment gives only the index."),
    merge: bool = typer.Option(False, "--merge", help="Combine the shards' summaries into summary.csv."),
):
    """Run omslam over many sequences or settings; skip finished jobs; one summary; exit 1 if a job failed.

    Example: omslam batch jobs.csv --out runs/batch --jobs 2
    """
    from .io import ensure_writable_dir
    from .pipeline import batch

    if jobs < 1:
        raise OmslamError("--jobs", f"must be at least 1, got {jobs}")
    job_list = batch.read_manifest(manifest)
    ensure_writable_dir(out)
    if merge:
        results = batch.merge(out, job_list)
    else:
        index, count = batch.shard_from_env(shard, shards)
        batch.check_summary_is_ours(out, stem := "summary" if count == 1 else f"summary-shard-{index}-of-{count}")
        mine = batch.shard_jobs(job_list, index, count)
        console.print(f"{len(mine)} of {len(job_list)} jobs" + (f" (shard {index}/{count})" if count > 1 else ""))

        results = batch.run_batch(mine, out, jobs, lambda r: console.print(batch.job_line(r), highlight=False))
        batch.write_summary(out, results, stem)
    failed = [r for r in results if r.status == "failed"]
    console.print(f"{len(results) - len(failed)} ok/skipped, {len(failed)} failed; summary in {out}")
    if failed:
        raise typer.Exit(1)


# Open3D's Python subpackages that ``import open3d`` runs and omslam never uses, with what each
# costs every process's start (``python3 -X importtime`` on this CPU): ``open3d.ml`` (its point-cloud
# learning datasets) imports scikit-learn and scipy.stats, 1.4-1.6 s; ``open3d.visualization``
# (omslam's viewer is Rerun) imports Plotly and Dash for its notebook viewer, 0.26 s in a process
# of its own and 0.9 s in the test suite's collection.
OPEN3D_DEFERRED = ("open3d.ml", "open3d.visualization")


def defer_open3d_extras() -> None:
    """Run the code of Open3D's ``OPEN3D_DEFERRED`` subpackages only when something uses them.

    Each module object is the real one, with its ``__file__`` and ``__path__`` (code that walks
    ``sys.modules``, as ``inspect.getmodule`` does, reads those and no more; a compiled submodule
    such as ``open3d.visualization.rendering`` imports as before); its code runs on the first
    access of any other name. Call before anything imports Open3D; a process that already did
    keeps its modules."""
    import importlib.abc
    import importlib.util
    import sys

    if "open3d" in sys.modules or any(name in sys.modules for name in OPEN3D_DEFERRED):
        return

    class _OnFirstUse(importlib.abc.Loader):
        def __init__(self, real: importlib.abc.Loader):
            self.real = real

        def create_module(self, spec):
            return self.real.create_module(spec)

        def exec_module(self, module):
            def first_use(name: str):
                del module.__dict__["__getattr__"]
                module.__loader__ = module.__spec__.loader = self.real
                self.real.exec_module(module)
                return getattr(module, name)

            module.__getattr__ = first_use

    pending = set(OPEN3D_DEFERRED)

    class _Finder:
        @staticmethod
        def find_spec(name, path=None, target=None):
            if name not in pending:
                return None
            pending.discard(name)  # the real spec, found once, by the finders after this one
            if not pending:
                sys.meta_path.remove(_Finder)
            spec = importlib.util.find_spec(name)
            if spec is not None and spec.loader is not None:
                spec.loader = _OnFirstUse(spec.loader)
            return spec

    sys.meta_path.insert(0, _Finder)


def main() -> None:
    import warnings

    defer_open3d_extras()
    warnings.formatwarning = lambda message, *args, **kwargs: f"warning: {message}\n"
    app()


if __name__ == "__main__":
    main()
