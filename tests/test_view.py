"""The viewer recording (run.rrd), read back with rerun-sdk's own reader."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from omslam.cli import app
from omslam.trajectory import Trajectory, read_tum, write_tum

rr = pytest.importorskip("rerun", reason="the viewer extra (rerun-sdk) is part of the test install")
from rerun.chunk import RrdReader  # noqa: E402

runner = CliRunner()


def entities(path):
    """entity path -> {column name: [one list of instances per logged row]} over every chunk."""
    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        cols = out.setdefault(str(chunk.entity_path), {})
        for name in batch.schema.names:
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


def test_demo_writes_a_recording_with_cameras_clouds_trajectories_edges_and_mesh(demo_run):
    out, output = demo_run
    assert (out / "run.rrd").is_file() and "rerun " in output
    ent = entities(out / "run.rrd")
    traj = read_tum(out / "trajectory.txt")
    names = json.loads((out / "run.json").read_text())["keyframe_names"]
    cameras = sorted(e for e in ent if e.startswith("/world/cameras/") and e.count("/") == 3)
    assert cameras == sorted(f"/world/cameras/{n}" for n in names) and len(cameras) == len(traj)
    for name, P in zip(names, traj.poses()):
        ((t,),) = ent[f"/world/cameras/{name}"]["Transform3D:translation"]
        np.testing.assert_allclose(t, P[:3, 3], atol=1e-6)
        assert "Image:buffer" in ent[f"/world/cameras/{name}/image"]
        (points,) = ent[f"/world/points/{name}"]["Points3D:positions"]
        assert len(points) > 1000
    ((strip,),) = ent["/world/trajectory/estimate"]["LineStrips3D:strips"]
    np.testing.assert_allclose(np.array(strip), traj.positions, atol=1e-6)
    assert "/world/trajectory/groundtruth" in ent
    rows = list(csv.DictReader((out / "edges.csv").open()))
    kept = [r for r in rows if r["accepted"] == "1" and r["context"] != "odometry"]
    (labels,) = ent["/world/edges/loop_kept"]["LineStrips3D:labels"]
    assert sorted(labels) == sorted(f"{r['i']}-{r['j']} {r['rule']}" for r in kept)
    rejected = [r for r in rows if r["success"] == "1" and r["accepted"] == "0"]
    if rejected:
        (labels,) = ent["/world/edges/rejected"]["LineStrips3D:labels"]
        assert sorted(labels) == sorted(f"{r['i']}-{r['j']} {r['rule']}" for r in rejected)
    else:
        assert "/world/edges/rejected" not in ent
    assert "Mesh3D:vertex_positions" in ent["/world/mesh"]


def test_view_command_and_its_errors(demo_run, tmp_path):
    out, _ = demo_run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    (copy / "run.rrd").unlink()
    res = runner.invoke(app, ["view", str(copy)])
    assert res.exit_code == 0 and (copy / "run.rrd").is_file(), res.output
    record = json.loads((copy / "run.json").read_text())
    record["status"] = "running"
    (copy / "run.json").write_text(json.dumps(record))
    res = runner.invoke(app, ["view", str(copy)])
    assert res.exit_code == 2 and "the run is running, not complete" in res.output
    res = runner.invoke(app, ["view", str(tmp_path / "nothing")])
    assert res.exit_code == 2 and "not a complete omslam run folder" in res.output


@pytest.mark.heavy
def test_view_and_fuse_reopen_a_generic_folder_as_the_run_read_it(tmp_path, monkeypatch):
    from omslam.synth.generate import SynthConfig, generate

    data = tmp_path / "capture"  # a generic folder: no depth unit of its own, only --depth-scale
    generate(
        SynthConfig(scene_seed=2, frames=4, fps=3.0, width=320, height=240, fx=262.5, fy=262.5, layout="folder"), data
    )
    # the poses given as --poses, a TUM file named by a relative path, instead of pose/<frame>.txt
    poses = [np.loadtxt(p) for p in sorted((data / "pose").glob("*.txt"))]
    write_tum(tmp_path / "poses.txt", Trajectory.from_poses(np.arange(len(poses)) / 3.0, poses))
    shutil.rmtree(data / "pose")
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    args = ["run", str(data), "--depth-scale", "0.001", "--fps", "3", "--stride", "1", "--matcher", "sift"]
    res = runner.invoke(app, [*args, "--poses", "poses.txt", "--no-mesh", "--out", str(out)])
    assert res.exit_code == 0, res.output
    monkeypatch.chdir(data)  # view and fuse started elsewhere still find the run's poses file
    res = runner.invoke(app, ["view", str(out)])
    assert res.exit_code == 0, res.output
    ent = entities(out / "run.rrd")
    assert sum(e.startswith("/world/points/") for e in ent) == len(read_tum(out / "trajectory.txt"))
    # fuse finds the frames by the run's stamps (--fps 3, not the default 30) and its depth unit
    res = runner.invoke(app, ["fuse", str(out), "--compare-gt"])
    assert res.exit_code == 0 and "from 4 frames" in res.output, res.output
