"""A run as a Rerun recording (``run.rrd``): keyframe cameras with their images and point clouds,
the estimated and ground-truth trajectories, the pose-graph edges by kind and decision, the mesh.

Open it with ``rerun run.rrd`` (the viewer ships with ``rerun-sdk``, the ``viewer`` extra). Built
from the run folder's own files (run.json, trajectory.txt, edges.csv, report.json, mesh.ply), so
``omslam view`` on an old run and ``omslam run --rerun`` write the same recording.

Entities (world frame of the estimate; cameras in OpenCV axes):
- ``world/cameras/<frame>``: Transform3D (camera-to-world), Pinhole, Image (colour, downsampled)
- ``world/points/<frame>``: Points3D of the keyframe's depth (every ``stride``-th pixel), coloured
- ``world/trajectory/estimate``, ``world/trajectory/groundtruth`` (se3-aligned to the estimate)
- ``world/edges/odometry``, ``world/edges/loop_kept``, ``world/edges/rejected``: LineStrips3D
  between camera centres, one label per edge (``i-j rule``)
- ``world/mesh``: Mesh3D of mesh.ply when the run fused one
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ..data.frame import Sequence, groundtruth
from ..errors import InputError
from ..evaluation.alignment import align
from ..geometry import depth_to_points
from ..io import atomic_path
from ..trajectory import associate_tum, read_tum
from .folder import add_output, reopen

RECORDING = "run.rrd"
EDGE_COLOURS = {"odometry": (90, 160, 255), "loop_kept": (40, 200, 80), "rejected": (230, 60, 50)}
TRAJECTORY_COLOURS = {"estimate": (255, 160, 0), "groundtruth": (160, 160, 160)}


def viewer_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("rerun") is not None


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise InputError(None, "the viewer needs rerun-sdk: pip install 'omslam[viewer]'") from None
    return rr


def _record(out: Path) -> dict:
    try:
        record = json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        raise InputError(out, "not a complete omslam run folder (run.json missing or unreadable)") from None
    if record.get("status") != "complete":
        raise InputError(out, f"the run is {record.get('status', 'unknown')}, not complete; rerun it first")
    return record


def edge_kind(row: dict) -> str | None:
    """odometry or loop_kept for an accepted edge, rejected for a registered pair the decisions or
    the back end turned down (odometry or loop closure), None for a pair that failed to register."""
    if row["success"] != "1":
        return None
    if row["accepted"] != "1":
        return "rejected"
    return "odometry" if row["context"] == "odometry" else "loop_kept"


def registered_keyframes(out: Path, record: dict, seq: Sequence, traj) -> list:
    """The records of the trajectory's rows: the run's keyframes less those it left unregistered."""
    report = json.loads((out / "report.json").read_text())
    unregistered = set(report.get("summary", {}).get("unregistered", []))
    by_name = {r.name: r for r in seq.records}
    names = [n for n in record.get("keyframe_names", []) if n not in unregistered]
    registered = [by_name[n] for n in names if n in by_name]
    if len(registered) != len(names) or len(registered) != len(traj):
        raise InputError(
            out / "trajectory.txt", "does not match the run's keyframes in its data (was the data changed?)"
        )
    return registered


def _log_keyframe(rr, rec, frame, name: str, P: np.ndarray, stride: int, image_scale: int) -> None:
    """Camera (pose, pinhole), a downsampled image and the coloured cloud of one keyframe."""
    cam = f"world/cameras/{name}"
    h, w = frame.depth.shape
    rec.log(cam, rr.Transform3D(translation=P[:3, 3], mat3x3=P[:3, :3]), static=True)
    rec.log(cam, rr.Pinhole(image_from_camera=frame.K, resolution=[w, h]), static=True)
    small = frame.color[::image_scale, ::image_scale]
    K_small = frame.K.copy()
    K_small[:2] /= image_scale
    pinhole = rr.Pinhole(image_from_camera=K_small, resolution=[small.shape[1], small.shape[0]])
    rec.log(f"{cam}/image", pinhole, static=True)
    rec.log(f"{cam}/image", rr.Image(small), static=True)
    pts = depth_to_points(frame.depth, frame.K, stride)
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    colours = frame.color[v, u][frame.depth[::stride, ::stride] > 0]
    points = rr.Points3D(pts @ P[:3, :3].T + P[:3, 3], colors=colours, radii=0.004)
    rec.log(f"world/points/{name}", points, static=True)


def _log_trajectories(rr, rec, traj, seq: Sequence) -> None:
    rec.log(
        "world/trajectory/estimate",
        rr.LineStrips3D([traj.positions], colors=[TRAJECTORY_COLOURS["estimate"]]),
        static=True,
    )
    gt = groundtruth(seq)
    if gt is None:
        return
    ia, ib = associate_tum(traj.stamps, gt.stamps, 0.02)
    if len(ia) < 3:
        return
    A = align(traj.poses()[ia], gt.poses()[ib], "se3")
    # The ground truth brought into the estimate's frame: the inverse of the ATE alignment.
    gt_in_est = (gt.positions - A.t) @ A.R / A.scale
    strip = rr.LineStrips3D([gt_in_est], colors=[TRAJECTORY_COLOURS["groundtruth"]])
    rec.log("world/trajectory/groundtruth", strip, static=True)


def _log_edges(rr, rec, edges: list[dict], centre: dict) -> None:
    for kind, colour in EDGE_COLOURS.items():
        rows = [e for e in edges if edge_kind(e) == kind and e["frame_i"] in centre and e["frame_j"] in centre]
        if rows:
            strips = rr.LineStrips3D(
                [[centre[e["frame_i"]], centre[e["frame_j"]]] for e in rows],
                colors=[colour],
                labels=[f"{e['i']}-{e['j']} {e['rule']}" for e in rows],
            )
            rec.log(f"world/edges/{kind}", strips, static=True)


def _log_mesh(rr, rec, path: Path) -> None:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    if not len(mesh.triangles):
        return
    colours = (np.asarray(mesh.vertex_colors) * 255).astype(np.uint8) if mesh.has_vertex_colors() else None
    rec.log(
        "world/mesh",
        rr.Mesh3D(
            vertex_positions=np.asarray(mesh.vertices),
            triangle_indices=np.asarray(mesh.triangles),
            vertex_colors=colours,
        ),
        static=True,
    )


def write_recording(out: Path, seq: Sequence | None = None, stride: int = 8, image_scale: int = 4) -> Path:
    """``out/run.rrd`` for the complete run in ``out``; ``seq`` saves reopening its data."""
    rr = _rerun()
    out = Path(out)
    record = _record(out)
    seq = seq if seq is not None else reopen(out)
    traj = read_tum(out / "trajectory.txt")
    registered = registered_keyframes(out, record, seq, traj)
    with (out / "edges.csv").open() as fh:
        edges = list(csv.DictReader(fh))
    poses = traj.poses()
    position = {r.index: k for k, r in enumerate(seq.records)}
    rec = rr.RecordingStream("omslam", recording_id=str(out.resolve()))
    with atomic_path(out / RECORDING) as tmp:
        rec.save(str(tmp))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for r, P in zip(registered, poses):
            _log_keyframe(rr, rec, seq[position[r.index]], r.name, P, stride, image_scale)
        _log_trajectories(rr, rec, traj, seq)
        _log_edges(rr, rec, edges, {r.name: P[:3, 3] for r, P in zip(registered, poses)})
        if (out / "mesh.ply").is_file():
            _log_mesh(rr, rec, out / "mesh.ply")
        rec.flush()
        rec.disconnect()
    add_output(out, RECORDING)
    return out / RECORDING
