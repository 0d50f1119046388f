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


def write_recording(out: Path, seq: Sequence | None = None, stride: int = 8, image_scale: int = 4) -> Path:
    """``out/run.rrd`` for the complete run in ``out``; ``seq`` saves reopening its data."""
    rr = _rerun()
    out = Path(out)
    record = _record(out)
    seq = seq if seq is not None else reopen(out)
    traj = read_tum(out / "trajectory.txt")
    report = json.loads((out / "report.json").read_text())
    unregistered = set(report.get("summary", {}).get("unregistered", []))
    with (out / "edges.csv").open() as fh:
        edges = list(csv.DictReader(fh))
    by_name = {r.name: r for r in seq.records}
    names = [n for n in record.get("keyframe_names", []) if n not in unregistered]
    registered = [by_name[n] for n in names if n in by_name]
    if len(registered) != len(names) or len(registered) != len(traj):
        raise InputError(
            out / "trajectory.txt", "does not match the run's keyframes in its data (was the data changed?)"
        )
    poses = traj.poses()
    centre = {r.name: P[:3, 3] for r, P in zip(registered, poses)}

    rec = rr.RecordingStream("omslam", recording_id=str(out.resolve()))
    with atomic_path(out / RECORDING) as tmp:
        rec.save(str(tmp))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        position = {r.index: k for k, r in enumerate(seq.records)}
        for rec_k, P in zip(registered, poses):
            frame = seq[position[rec_k.index]]
            cam = f"world/cameras/{rec_k.name}"
            h, w = frame.depth.shape
            rec.log(cam, rr.Transform3D(translation=P[:3, 3], mat3x3=P[:3, :3]), static=True)
            rec.log(cam, rr.Pinhole(image_from_camera=frame.K, resolution=[w, h]), static=True)
            small = frame.color[::image_scale, ::image_scale]
            K_small = frame.K.copy()
            K_small[:2] /= image_scale
            rec.log(
                f"{cam}/image",
                rr.Pinhole(image_from_camera=K_small, resolution=[small.shape[1], small.shape[0]]),
                static=True,
            )
            rec.log(f"{cam}/image", rr.Image(small), static=True)
            pts = depth_to_points(frame.depth, frame.K, stride)
            v, u = np.mgrid[0:h:stride, 0:w:stride]
            colours = frame.color[v, u][frame.depth[::stride, ::stride] > 0]
            rec.log(
                f"world/points/{rec_k.name}",
                rr.Points3D(pts @ P[:3, :3].T + P[:3, 3], colors=colours, radii=0.004),
                static=True,
            )
        rec.log(
            "world/trajectory/estimate",
            rr.LineStrips3D([traj.positions], colors=[TRAJECTORY_COLOURS["estimate"]]),
            static=True,
        )
        gt = groundtruth(seq)
        if gt is not None:
            ia, ib = associate_tum(traj.stamps, gt.stamps, 0.02)
            if len(ia) >= 3:
                A = align(poses[ia], gt.poses()[ib], "se3")
                # The ground truth brought into the estimate's frame: the inverse of the ATE alignment.
                gt_in_est = (gt.positions - A.t) @ A.R / A.scale
                rec.log(
                    "world/trajectory/groundtruth",
                    rr.LineStrips3D([gt_in_est], colors=[TRAJECTORY_COLOURS["groundtruth"]]),
                    static=True,
                )
        for kind, colour in EDGE_COLOURS.items():
            rows = [e for e in edges if edge_kind(e) == kind and e["frame_i"] in centre and e["frame_j"] in centre]
            if rows:
                rec.log(
                    f"world/edges/{kind}",
                    rr.LineStrips3D(
                        [[centre[e["frame_i"]], centre[e["frame_j"]]] for e in rows],
                        colors=[colour],
                        labels=[f"{e['i']}-{e['j']} {e['rule']}" for e in rows],
                    ),
                    static=True,
                )
        if (out / "mesh.ply").is_file():
            import open3d as o3d

            mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
            if len(mesh.triangles):
                rec.log(
                    "world/mesh",
                    rr.Mesh3D(
                        vertex_positions=np.asarray(mesh.vertices),
                        triangle_indices=np.asarray(mesh.triangles),
                        vertex_colors=(np.asarray(mesh.vertex_colors) * 255).astype(np.uint8)
                        if mesh.has_vertex_colors()
                        else None,
                    ),
                    static=True,
                )
        rec.flush()
        rec.disconnect()
    add_output(out, RECORDING)
    return out / RECORDING
