import json

import numpy as np
import open3d as o3d
import pytest
from conftest import FR1, made_once
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from omslam.cli import app
from omslam.fusion.interpolate import interpolate_poses
from omslam.fusion.tsdf import FuseConfig
from omslam.geometry import make_pose
from omslam.pipeline.fuse import main as fuse_main
from omslam.synth.generate import SynthConfig, generate
from omslam.synth.scene import make_room, room_meshes
from omslam.trajectory import Trajectory, write_tum

runner = CliRunner()


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory):
    conf = SynthConfig(scene_seed=11, frames=12, fps=4.0, width=320, height=240, fx=262.5, fy=262.5, clean=True)
    return made_once(tmp_path_factory, "fuse_room", lambda d: generate(conf, d / "room")) / "room", conf


@pytest.mark.parametrize("integrator", ["scalable", "vbg"])
def test_fused_mesh_reproduces_the_room(synthetic, tmp_path, integrator):
    out, conf = synthetic
    voxel = 0.02
    rep = fuse_main(
        out,
        out / "groundtruth.txt",
        tmp_path / "m.ply",
        FuseConfig(voxel=voxel, trunc=0.08, depth_max=6.0, integrator=integrator),
        compare_gt=False,
    )
    assert rep["frames_fused"] == 12 and (tmp_path / "m.png").is_file()
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    assert len(mesh.vertices) > 5000 and mesh.has_vertex_colors()
    # Distance of every vertex to the true surfaces of the synthetic room.
    room = make_room(conf.scene_seed)
    scene = o3d.t.geometry.RaycastingScene()
    for _, m in room_meshes(room):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    for obj in room.objects:
        for part in obj.parts:
            m = part.mesh()
            m.rotate(obj.rotation, center=(0, 0, 0))
            m.translate(obj.translation)
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32))).numpy()
    assert np.percentile(d, 95) < 2 * voxel, np.percentile(d, 95)
    assert np.median(d) < voxel / 2


def test_interpolation_is_exact_on_constant_velocity():
    w = np.array([0.1, -0.3, 0.2])
    v = np.array([0.4, 0.1, -0.2])
    P0 = make_pose(Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), [1.0, 2.0, 0.5])

    def pose(t):
        return make_pose(P0[:3, :3] @ Rotation.from_rotvec(w * t).as_matrix(), P0[:3, 3] + v * t)

    key = np.arange(0, 5.0, 1.0)
    traj = Trajectory.from_poses(key, [pose(t) for t in key])
    query = np.array([0.25, 1.5, 3.9, 4.5, -0.5])
    poses, ok = interpolate_poses(traj, query, max_gap=1.5)
    assert ok.tolist() == [True, True, True, False, False]
    for t, P in zip(query[:3], poses[:3]):
        np.testing.assert_allclose(P, pose(t), atol=1e-9)
    _, ok = interpolate_poses(traj, query, max_gap=0.5)
    assert not ok[:3].any()


def test_trajectory_of_another_sequence_fails_clearly(tmp_path):
    t = Trajectory.from_poses([1.0, 2.0, 3.0], np.tile(np.eye(4), (3, 1, 1)))
    write_tum(tmp_path / "other.txt", t)
    res = runner.invoke(
        app, ["fuse", str(FR1), "--trajectory", str(tmp_path / "other.txt"), "--out", str(tmp_path / "m.ply")]
    )
    assert res.exit_code == 2 and "another sequence" in res.output
    assert not (tmp_path / "m.ply").exists()
    assert not list(tmp_path.glob(".m.ply*"))  # no partial file left behind


def test_unwritable_and_wrong_suffix(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    res = runner.invoke(
        app, ["fuse", str(FR1), "--trajectory", str(FR1 / "groundtruth.txt"), "--out", str(f / "m.ply")]
    )
    assert res.exit_code == 2 and "is a file, not a folder" in res.output
    res = runner.invoke(
        app, ["fuse", str(FR1), "--trajectory", str(FR1 / "groundtruth.txt"), "--out", str(tmp_path / "m.obj")]
    )
    assert res.exit_code == 2 and ".ply" in res.output


def test_fuse_run_folder_and_compare_gt(demo_run, tmp_path):
    run_dir, _ = demo_run
    mesh = tmp_path / "again.ply"
    res = runner.invoke(app, ["fuse", str(run_dir), "--compare-gt", "--voxel", "0.02", "--out", str(mesh)])
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "again_report.json").read_text())
    assert rep["frames_fused"] == 9  # every frame, not only the 5 keyframes
    a = rep["accuracy"]
    assert a["aligned"] and a["fscore"] > 0.9 and a["chamfer_m"] < 0.03
    res = runner.invoke(app, ["fuse", str(tmp_path)])
    assert res.exit_code == 2 and "run.json" in res.output


@pytest.mark.parametrize(
    "flag, value, message",
    [
        ("--voxel", "-0.01", "must be a positive number"),
        ("--trunc", "0", "must be a positive number"),
        ("--depth-max", "nan", "must be a positive number"),
        ("--every", "0", "must be at least 1, got 0"),  # these two fused every frame
        ("--max-gap", "nan", "must be a number of seconds >= 0, got nan"),
    ],
)
def test_nonpositive_fusion_sizes_are_refused(tmp_path, flag, value, message):
    res = runner.invoke(
        app,
        ["fuse", str(FR1), "--trajectory", str(FR1 / "groundtruth.txt"), "--out", str(tmp_path / "m.ply"), flag, value],
    )
    assert res.exit_code == 2 and f"{flag}: {message}" in res.output, res.output
    assert not (tmp_path / "m.ply").exists()
