"""``omslam fuse``: a TSDF mesh from a sequence and any TUM trajectory, its picture and accuracy."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from ..data import open_sequence
from ..data.frame import Sequence, groundtruth
from ..errors import ConfigError, OmslamError
from ..evaluation.alignment import umeyama_poses
from ..fusion.accuracy import compare_points
from ..fusion.interpolate import interpolate_poses
from ..fusion.picture import mesh_picture
from ..fusion.tsdf import FuseConfig, Integrator
from ..io import atomic_path, ensure_writable_dir, write_json
from ..trajectory import Trajectory, associate_tum, read_tum
from .folder import reopen


def fuse(seq: Sequence, traj: Trajectory, conf: FuseConfig, progress=None, where: str = "--trajectory"):
    """Mesh of every frame of ``seq`` that the trajectory covers. Returns (mesh, poses used [M x 4 x 4])."""
    conf.check()
    poses, ok = interpolate_poses(traj, seq.timestamps, conf.max_gap)
    idx = np.flatnonzero(ok)[:: conf.every]
    if len(idx) == 0:
        raise OmslamError(
            where,
            f"no frame of {seq.root} lies within the trajectory's stamps "
            f"({traj.stamps[0]:.3f}..{traj.stamps[-1]:.3f} s): a trajectory of another sequence?",
        )
    first = seq[int(idx[0])]
    integ = Integrator(conf, seq.K, first.depth.shape[1], first.depth.shape[0])
    task = progress.add_task("fusing frames", total=len(idx)) if progress is not None else None
    for k in idx:
        f = seq[int(k)]
        integ.integrate(f.color, f.depth, poses[k])
        if progress is not None:
            progress.advance(task)
    mesh = integ.mesh()
    if len(mesh.triangles) == 0:
        raise OmslamError(where, "the fused volume is empty (no valid depth within depth_max along this trajectory?)")
    return mesh, poses[idx]


def write_mesh(path: Path, mesh: o3d.geometry.TriangleMesh) -> None:
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise OmslamError(path, "cannot write mesh")


def write_picture(path: Path, mesh, camera_poses: np.ndarray) -> None:
    img = mesh_picture(mesh, camera_poses)
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(".png", img)
        tmp.write_bytes(buf.tobytes())


def aligned(mesh, est: Trajectory, gt: Trajectory):
    """The mesh moved into the ground-truth frame: stamps associated as omslam eval does, then an
    se3 fit of the whole poses (centres and orientations), which stays determined on short paths."""
    ia, ib = associate_tum(gt.stamps, est.stamps, 0.02)
    if len(ia) < 1:
        raise ConfigError("compare", "no trajectory pose matches the ground truth in time; cannot align")
    al = umeyama_poses(est.subset(ib).poses(), gt.subset(ia).poses())
    out = o3d.geometry.TriangleMesh(mesh)
    out.transform(al.matrix)
    return out, al


def fuse_to_files(
    seq: Sequence,
    traj: Trajectory,
    out_mesh: Path,
    conf: FuseConfig,
    compare: Path | None = None,
    compare_gt: bool = False,
    picture: bool = True,
    progress=None,
    where: str = "--trajectory",
) -> dict:
    """Fuse ``seq`` along ``traj`` into ``out_mesh`` (PLY), its picture and ``*_report.json``;
    optionally compare with a reference mesh or with the mesh fused along the ground truth."""
    t0 = time.perf_counter()
    if out_mesh.suffix.lower() != ".ply":
        raise OmslamError(out_mesh, "the mesh is written as PLY: give a path ending in .ply")
    ensure_writable_dir(out_mesh.parent)
    mesh, used = fuse(seq, traj, conf, progress, where)
    write_mesh(out_mesh, mesh)
    report: dict = {
        "mesh": str(out_mesh),
        "frames_fused": int(len(used)),
        "frames_in_sequence": len(seq),
        "vertices": len(mesh.vertices),
        "triangles": len(mesh.triangles),
        "config": conf.__dict__,
    }
    if picture:
        write_picture(out_mesh.with_suffix(".png"), mesh, used)
        report["picture"] = str(out_mesh.with_suffix(".png"))
    if compare is not None or compare_gt:
        gt = groundtruth(seq)
        if compare is not None:
            if not Path(compare).is_file():
                raise OmslamError(compare, "reference mesh is missing")
            ref = o3d.io.read_triangle_mesh(str(compare))
            if len(ref.vertices) == 0:
                raise OmslamError(compare, "reference mesh has no vertices")
            report["reference"] = str(compare)
        else:
            if gt is None:
                raise OmslamError(seq.root, "comparing with the ground-truth mesh needs ground truth poses")
            ref, _ = fuse(seq, gt, conf, progress, "ground truth")
            write_mesh(out_mesh.with_name(out_mesh.stem + "_gt.ply"), ref)
            report["reference"] = "mesh fused along the ground truth"
        est_mesh = aligned(mesh, traj, gt)[0] if gt is not None else mesh
        report["accuracy"] = compare_points(np.asarray(est_mesh.vertices), np.asarray(ref.vertices))
        report["accuracy"]["aligned"] = gt is not None
    report["seconds"] = time.perf_counter() - t0
    write_json(out_mesh.with_name(out_mesh.stem + "_report.json"), report)
    return report


def main(
    data: Path,
    traj_path: Path,
    out_mesh: Path,
    conf: FuseConfig,
    K=None,
    compare: Path | None = None,
    compare_gt: bool = False,
    picture: bool = True,
    progress=None,
) -> dict:
    """``omslam fuse``: the same, from a sequence path and a TUM trajectory file."""
    return fuse_to_files(
        open_sequence(data, K),
        read_tum(traj_path),
        out_mesh,
        conf,
        compare,
        compare_gt,
        picture,
        progress,
        str(traj_path),
    )


def main_run_folder(
    run_dir: Path,
    out_mesh: Path,
    conf: FuseConfig,
    K=None,
    compare: Path | None = None,
    compare_gt: bool = False,
    progress=None,
) -> dict:
    """``omslam fuse RUN``: the run's data, read as the run read it, along its trajectory."""
    seq = reopen(run_dir, K)
    traj = run_dir / "trajectory.txt"
    return fuse_to_files(seq, read_tum(traj), out_mesh, conf, compare, compare_gt, True, progress, str(traj))
