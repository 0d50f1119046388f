import csv

import pytest
from conftest import FR1
from typer.testing import CliRunner

from omslam.cli import app
from omslam.errors import OmslamError
from omslam.pipeline.batch import expand_grid, read_manifest, shard_from_env, shard_jobs
from omslam.synth.generate import SynthConfig, generate

runner = CliRunner()


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    syn = root / "synth_walk"
    generate(SynthConfig(scene_seed=2, frames=4, fps=3.0, width=320, height=240, fx=262.5, fy=262.5), syn)
    m = root / "jobs.csv"
    m.write_text(
        "name,data,stride,options\n"
        f"desk,{FR1},2,--matcher sift --no-mesh\n"
        f"synth,{syn},1,--matcher sift --no-mesh\n"
        f"broken,{root / 'no_such_sequence'},1,--no-mesh\n"
    )
    return m


def rows(path):
    return {r["name"]: r for r in csv.DictReader(path.open())}


def test_batch_runs_skips_and_reports(manifest, tmp_path):
    out = tmp_path / "out"
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(out), "--jobs", "2"])
    assert res.exit_code == 1, res.output
    s = rows(out / "summary.csv")
    assert s["desk"]["status"] == "ok" and float(s["desk"]["ate_rmse_m"]) < 0.02
    assert s["synth"]["status"] == "ok" and int(s["synth"]["frames"]) == 4
    assert s["broken"]["status"] == "failed" and "does not exist" in s["broken"]["error"]
    md = (out / "summary.md").read_text().splitlines()
    desk_row = next(line for line in md if line.startswith("| desk |"))
    assert f"| {float(s['desk']['ate_rmse_m']) * 100:.2f} |" in desk_row and "| ok |" in desk_row
    assert next(line for line in md if line.startswith("| broken |")).count("does not exist") == 1
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(out), "--jobs", "2"])
    s2 = rows(out / "summary.csv")
    assert s2["desk"]["status"] == "skipped" and s2["synth"]["status"] == "skipped"
    assert s2["desk"]["ate_rmse_m"] == s["desk"]["ate_rmse_m"]
    # shards cover every job exactly once, and their merge equals the unsharded summary
    for i in range(2):
        runner.invoke(app, ["batch", str(manifest), "--out", str(out), "--shard", f"{i}/2"])
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(out), "--merge"])
    merged = rows(out / "summary.csv")
    assert set(merged) == {"desk", "synth", "broken"}
    for name in merged:
        assert merged[name]["ate_rmse_m"] == s[name]["ate_rmse_m"]
        assert merged[name]["status"] == ("failed" if name == "broken" else "skipped")


def test_shards_partition(manifest):
    jobs = read_manifest(manifest) * 1
    names = [j.name for i in range(3) for j in shard_jobs(jobs, i, 3)]
    assert sorted(names) == sorted(j.name for j in jobs)


def test_shard_from_environment(monkeypatch):
    assert shard_from_env(None, None) == (0, 1)
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "3")
    monkeypatch.setenv("SLURM_ARRAY_TASK_COUNT", "4")
    assert shard_from_env(None, None) == (3, 4)
    monkeypatch.delenv("SLURM_ARRAY_TASK_ID")
    monkeypatch.setenv("JOB_COMPLETION_INDEX", "1")
    with pytest.raises(OmslamError, match="--shards"):
        shard_from_env(None, None)
    assert shard_from_env(None, 5) == (1, 5)
    assert shard_from_env("2/3", None) == (2, 3)
    with pytest.raises(OmslamError):
        shard_from_env("3/3", None)


def test_grid_and_yaml(tmp_path):
    jobs = expand_grid({"data": ["a/fr1_desk", "b/fr2_xyz"], "stride": [10, 20], "matcher": ["aliked", "sift"]}, "m")
    assert len(jobs) == 8 and len({j.name for j in jobs}) == 8
    assert any(j.stride == 20 and "--matcher sift" in j.options for j in jobs)
    y = tmp_path / "m.yaml"
    y.write_text("jobs:\n  - {name: one, data: x, stride: 3}\ngrid:\n  data: [y]\n  robust: [gnc, cauchy]\n")
    names = [j.name for j in read_manifest(y)]
    assert names == ["one", "y-robustgnc", "y-robustcauchy"]
    bad = tmp_path / "bad.csv"
    bad.write_text("name,data\none,x\none,y\n")
    with pytest.raises(OmslamError, match="unique"):
        read_manifest(bad)


def test_a_job_whose_options_changed_runs_again(tmp_path):
    m = tmp_path / "jobs.csv"
    m.write_text(f"name,data,stride,options\ndesk,{FR1},2,--matcher sift --no-mesh\n")
    out = tmp_path / "out"
    assert runner.invoke(app, ["batch", str(m), "--out", str(out)]).exit_code == 0
    assert rows(out / "summary.csv")["desk"]["status"] == "ok"
    assert runner.invoke(app, ["batch", str(m), "--out", str(out)]).exit_code == 0
    assert rows(out / "summary.csv")["desk"]["status"] == "skipped"
    m.write_text(f"name,data,stride,options\ndesk,{FR1},4,--matcher sift --no-mesh\n")  # another stride
    assert runner.invoke(app, ["batch", str(m), "--out", str(out)]).exit_code == 0
    s = rows(out / "summary.csv")["desk"]
    assert s["status"] == "ok" and s["frames"] == "3"
