"""A run folder as a unit: ``run.json`` says what made it and whether it finished.

``run.json``: omslam's version, the input (path, intrinsics, a digest of the keyframes' names and
stamps), the resolved configuration's digest, ``status`` (``running``, ``complete`` or ``failed``
with the error) and the outputs of a complete run. A run starts by removing the outputs an earlier
run left (caches stay: they are keyed by what they depend on) and the temporary files of a killed
one, so a failed or changed rerun never leaves old results beside new ones. A folder that is not
empty and holds no ``run.json`` is not omslam's: it is refused unless ``force``. A run holds the
folder's lock (``io.lock_folder``) from ``start`` to ``finish``: a second run into it is refused.
(A library caller of ``pipeline.run.run`` that never writes the run folder keeps the lock until
its process ends; ``outputs.write_run_folder`` ends with ``finish``.)
"""

from __future__ import annotations

import hashlib
import json
import shutil
import warnings
from pathlib import Path

import numpy as np

from .. import __version__
from ..config import RunConfig, dump_config
from ..data import open_sequence
from ..data.frame import Sequence
from ..data.open import detect_layout
from ..data.stamps import empty_if_rewritten
from ..errors import CacheWarning, InputError
from ..io import (
    ensure_writable_dir,
    holds_lock,
    lock_folder,
    remove_temporaries,
    unlock_folder,
    write_json,
    write_text,
)

RUN_OUTPUTS = (
    "trajectory.txt",
    "pose_graph.g2o",
    "edges.csv",
    "report.json",
    "report.md",
    "report.html",
    "trajectory.png",
    "mesh.ply",
    "mesh.png",
    "mesh_report.json",
    "run.rrd",  # the viewer's recording, written after the run completes (omslam view, --rerun)
    "segments",  # a folder: segment-K.txt, the verified chains apart from the trajectory
)
# Files a batch job writes beside a run (omslam.log before it starts, job.json once it finished): a
# folder with only these is still a fresh one.
BATCH_FILES = ("omslam.log", "job.json")


def digest(text: str) -> str:
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def identity(conf: RunConfig, keyframes: Sequence, K: np.ndarray | None) -> dict:
    """What a run's results depend on, as run.json records it."""
    frames = "\n".join(f"{r.name} {r.timestamp:.6f}" for r in keyframes.records)
    return {
        "omslam": __version__,
        "data": str(Path(keyframes.root).resolve()),
        "intrinsics": np.asarray(keyframes.K if K is None else K).tolist(),
        "depth_units_per_metre": float(keyframes.depth_scale),
        "fps": keyframes.source.fps,
        # absolute, as the data: `omslam fuse/view RUN` reopen it from wherever they are started
        "poses": None if keyframes.source.poses_file is None else str(Path(keyframes.source.poses_file).resolve()),
        "keyframes": len(keyframes),
        "keyframes_digest": digest(frames),
        "keyframe_names": [r.name for r in keyframes.records],
        "config_digest": digest(dump_config(conf)),
    }


def read_record(out: Path) -> dict | None:
    path = out / "run.json"
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {}
    return record if isinstance(record, dict) else {}


def start(conf: RunConfig, keyframes: Sequence, out: Path, K: np.ndarray | None, force: bool = False) -> Path:
    """Claim ``out`` for this run: refuse a folder omslam did not make, remove earlier outputs,
    write config.yaml and run.json (``running``)."""
    out = Path(out)
    if out.is_dir() and read_record(out) is None and not force:
        # omslam objects --out DIR caches its predictions for the run that follows in DIR
        foreign = [p.name for p in out.iterdir() if p.name not in (*BATCH_FILES, *CACHES)]
        if foreign:
            raise InputError(
                out,
                f"is not empty and not an omslam run folder (it holds {foreign[0]!r}); "
                "choose another --out, or pass --force to write into it",
            )
    out = ensure_writable_dir(out)
    lock_folder(out)
    for name in RUN_OUTPUTS:
        if (out / name).is_dir() and not (out / name).is_symlink():
            shutil.rmtree(out / name)
        else:
            (out / name).unlink(missing_ok=True)
    record, ident = read_record(out), identity(conf, keyframes, K)
    if record is not None:  # omslam's folder: what a killed run was writing goes too
        remove_temporaries(out)
        _drop_caches_of_other_data(out, record, ident)
    empty_if_rewritten(out / "cache", keyframes)  # the same data exported again: the same names
    write_text(out / "config.yaml", dump_config(conf))
    write_json(out / "run.json", {**ident, "status": "running", "error": None, "outputs": []})
    return out


# Folders of what a run caches: features, pair results, network predictions.
CACHES = ("cache", "objects")


def _drop_caches_of_other_data(out: Path, record: dict, ident: dict) -> None:
    """The caches name entries by frame (their keys hold the settings and the calibration, not the
    images), and frames of other data can have the same names (a colour + depth folder's
    000000.png): a run of other data in this folder starts without them (it was given the earlier
    data's features and pairs, and their poses)."""
    present = [out / name for name in CACHES if (out / name).exists()]
    if record.get("data") == ident["data"] or not present:
        return
    message = f"{out}: its cache was made from data {record.get('data')}; this run starts without it"
    warnings.warn(message, CacheWarning, stacklevel=3)
    for path in present:
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()


def finish(out: Path, error: str | None = None) -> None:
    """Mark the run ``complete`` with the outputs it wrote, or ``failed`` with ``error``, and let
    the folder go. Nothing happens where this process did not start a run in ``out``: a rerun
    refused before it began (a bad stride) marked the earlier complete run failed, its results
    left in place; one refused by the lock would mark the run that holds it."""
    record = read_record(out)
    if record is None or not holds_lock(out):
        return
    record["status"] = "failed" if error else "complete"
    record["error"] = error
    record["outputs"] = [] if error else [name for name in RUN_OUTPUTS if (out / name).exists()]
    write_json(out / "run.json", record)
    unlock_folder(out)


def add_output(out: Path, name: str) -> None:
    """List ``name`` among the outputs of the complete run in ``out`` (written after it finished)."""
    record = read_record(out) or {}
    if record.get("status") == "complete" and name not in record.get("outputs", []):
        record["outputs"] = [n for n in RUN_OUTPUTS if n == name or n in record.get("outputs", [])]
        write_json(out / "run.json", record)


def reopen(out: Path, K: np.ndarray | None = None) -> Sequence:
    """The run's data, read as the run read it (intrinsics, depth unit, frame rate and poses file
    from run.json); ``K`` overrides the intrinsics."""
    record = read_record(out)
    if not record or "data" not in record:
        raise InputError(out, "not an omslam run folder (run.json missing or unreadable)")
    data = Path(record["data"])
    if not data.exists():
        raise InputError(data, "the run's data is not here any more (its run.json names it)")
    if K is None and record.get("intrinsics"):
        K = np.asarray(record["intrinsics"], float)
    layout = detect_layout(data)
    units = None if layout in ("scannet", "sens") else record.get("depth_units_per_metre")
    fps = None if layout in ("tum", "scannet", "sens", "realsense") else record.get("fps")  # own stamps
    poses = None if layout in ("tum", "scannet", "sens") else record.get("poses")  # own poses
    return open_sequence(data, K, units, fps, poses)


def is_complete(out: Path) -> bool:
    record = read_record(out) or {}
    return record.get("status") == "complete" and (out / "trajectory.txt").is_file()
