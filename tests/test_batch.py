import csv

import pytest
from conftest import FR1
from typer.testing import CliRunner

from omslam.cli import app
from omslam.errors import OmslamError
from omslam.pipeline.batch import JobResult, expand_grid, job_line, read_manifest, shard_from_env, shard_jobs
from omslam.synth.generate import SynthConfig, generate

runner = CliRunner()


@pytest.fixture(scope="session")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    syn = root / "synth_walk"
    generate(SynthConfig(scene_seed=2, frames=4, fps=3.0, width=320, height=240, fx=262.5, fy=262.5), syn)
    m = root / "jobs.csv"
    # The jobs that run skip the refinement, and fr1_desk9's is 3 keyframes (stride 4): batch runs
    # any options, and these tests are of batch (a run without it: 6.5 s instead of 8.2 s, most of
    # it the process's start).
    m.write_text(
        "name,data,stride,options\n"
        f"desk,{FR1},4,--matcher sift --no-mesh --no-refine\n"
        f"synth,{syn},1,--matcher sift --no-mesh --no-refine\n"
        f"broken,{root / 'no_such_sequence'},1,--no-mesh\n"
        # rows that cannot run: each is a failed job in the summary and the others still run
        f'quote,{FR1},2,"--matcher \'sift --no-mesh"\n'
        f"summary.csv,{FR1},2,--no-mesh\n"
        "nodata,,1,\n"
        f"badstride,{FR1},x,\n"
        f"desk,{FR1},3,--no-mesh\n"
    )
    return m


BAD_ROWS = {
    "quote": "options cannot be parsed (No closing quotation)",
    "summary.csv": "is taken by batch's summary files",
    "nodata": "missing data",
    "badstride": "stride 'x' is not a whole number",
}


def rows(path):
    return {r["name"]: r for r in csv.DictReader(path.open())}


@pytest.mark.heavy
def test_batch_runs_skips_and_reports(manifest, tmp_path):
    out = tmp_path / "out"
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(out), "--jobs", "2"])
    assert res.exit_code == 1, res.output
    s = rows(out / "summary.csv")
    assert s["desk"]["status"] == "ok" and float(s["desk"]["ate_rmse_m"]) < 0.02
    assert s["synth"]["status"] == "ok" and int(s["synth"]["frames"]) == 4
    # the ATE's coverage beside it: the keyframes in the trajectory, and the segments kept apart
    assert (s["desk"]["frames"], s["desk"]["registered"], s["desk"]["segments"]) == ("3", "3", "0")
    assert s["broken"]["registered"] == s["broken"]["segments"] == ""
    assert s["broken"]["status"] == "failed" and "does not exist" in s["broken"]["error"]
    for name, problem in BAD_ROWS.items():
        assert s[name]["status"] == "failed" and problem in s[name]["error"], s[name]
    assert not (out / "quote").exists() and (out / "summary.csv").is_file()
    assert f"ok       desk  ATE {float(s['desk']['ate_rmse_m']) * 100:.2f} cm\n" in res.output  # as each job ends
    assert s["row-8"]["status"] == "failed" and "name 'desk' is already job 1's" in s["row-8"]["error"]
    md = (out / "summary.md").read_text().splitlines()
    desk_row = next(line for line in md if line.startswith("| desk |"))
    assert f"| {float(s['desk']['ate_rmse_m']) * 100:.2f} | 3 | 3 | 0 |" in desk_row and "| ok |" in desk_row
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
    assert set(merged) == {"desk", "synth", "broken", "row-8", *BAD_ROWS}
    for name in merged:
        assert merged[name]["ate_rmse_m"] == s[name]["ate_rmse_m"]
        assert merged[name]["status"] == ("skipped" if name in ("desk", "synth") else "failed")
    # Run again, not skipped: a finished job whose report.json was damaged (not reported from the
    # damage), and a job whose row changed (its data: the rerun fails at once, where another stride
    # would spend 8 s on a run to show the same thing, that the finished run is not reported).
    (out / "synth" / "report.json").write_text('{"summary": {"ate_rmse_m": ')
    changed = manifest.parent / "changed.csv"
    moved = manifest.parent / "moved_desk"
    changed.write_text(manifest.read_text().replace(f"desk,{FR1},4,", f"desk,{moved},4,", 1))
    res = runner.invoke(app, ["batch", str(changed), "--out", str(out), "--jobs", "2"])
    s3 = rows(out / "summary.csv")
    assert s3["synth"]["status"] == "ok" and s3["synth"]["ate_rmse_m"] == s["synth"]["ate_rmse_m"], res.output
    assert s3["desk"]["status"] == "failed" and f"{moved}: does not exist" in s3["desk"]["error"], res.output
    # The failed rerun left the previous row's finished results in desk/; once more, they still
    # do not pass for this row's (they did: "skipped", with the old row's ATE).
    runner.invoke(app, ["batch", str(changed), "--out", str(out)])
    s4 = rows(out / "summary.csv")
    assert s4["desk"]["status"] == "failed" and s4["desk"]["ate_rmse_m"] == "", s4["desk"]


def test_one_bad_row_in_the_environment_or_a_shard_summary_is_one_line(manifest, tmp_path, monkeypatch):
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(tmp_path / "o"), "--jobs", "0"])
    assert res.exit_code == 2 and "--jobs: must be at least 1, got 0" in res.output, res.output
    assert not (tmp_path / "o").exists()  # it ran one job at a time instead
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "x")
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "SLURM_ARRAY_TASK_ID: is 'x' in the environment" in res.output, res.output
    monkeypatch.delenv("SLURM_ARRAY_TASK_ID")
    (tmp_path / "o" / "summary-shard-0-of-2.csv").write_text("name,status\nx\n")
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(tmp_path / "o"), "--merge"])
    assert res.exit_code == 2 and "summary-shard-0-of-2.csv: not a batch summary" in res.output, res.output


def test_merge_takes_only_this_manifests_rows_from_the_shards(tmp_path):
    """Shard summaries of an earlier manifest stay in DIR when the shard count changes; --merge
    must not report them as this manifest's jobs (it did: the earlier data's rows, as the file
    names of three shards sort after those of two). The jobs fail without running (a bad stride)."""
    out = tmp_path / "out"
    for tag, shards in (("old", 3), ("new", 2)):
        lines = "".join(f"{name},{tmp_path / tag},bad,\n" for name in ("x", "y"))
        (tmp_path / f"{tag}.csv").write_text("name,data,stride,options\n" + lines)
        for i in range(shards):
            runner.invoke(app, ["batch", str(tmp_path / f"{tag}.csv"), "--out", str(out), "--shard", f"{i}/{shards}"])
    res = runner.invoke(app, ["batch", str(tmp_path / "new.csv"), "--out", str(out), "--merge"])
    merged = rows(out / "summary.csv")
    assert {r["data"] for r in merged.values()} == {str(tmp_path / "new")}, res.output
    (out / "summary-shard-1-of-2.csv").unlink()
    res = runner.invoke(app, ["batch", str(tmp_path / "new.csv"), "--out", str(out), "--merge"])
    assert res.exit_code == 2 and "as another manifest had them): y" in res.output, res.output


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


def test_an_ate_over_part_of_a_sequence_says_so_and_an_earlier_summary_is_still_ours(tmp_path):
    """Per setting, an ATE over 14 of 30 keyframes is not shown as if it covered them all; and a
    summary.csv that batch wrote before the registered and segments columns is rewritten and
    merged, not refused as a user's own file."""
    from omslam.pipeline.batch import EARLIER_COLUMNS, JobResult, merge, summary_markdown

    common = {"status": "ok", "frames": 30, "stride": 1, "options": ""}
    results = [
        JobResult("a", ate_rmse_m=0.0181, data="d/walk", setting="x", registered=14, segments=3, **common),
        JobResult("b", ate_rmse_m=0.0102, data="d/walk", setting="y", registered=30, segments=0, **common),
    ]
    md = summary_markdown(results)
    assert "| x | 1.81 (14 of 30) | 1.81 |" in md and "| y | 1.02 | 1.02 |" in md, md
    assert "| a | ok | 1.81 | 30 | 14 | 3 |" in md
    out = tmp_path / "out"
    out.mkdir()
    earlier = ",".join(EARLIER_COLUMNS) + "\n" + "a,ok,0.018100,30,25,4.0,,d/walk,1,,\n"
    (out / "summary.csv").write_text(earlier)
    (out / "summary-shard-0-of-1.csv").write_text(earlier)
    merged = merge(out)
    assert [(r.name, r.ate_rmse_m, r.registered) for r in merged] == [("a", 0.0181, None)]
    assert rows(out / "summary.csv")["a"]["registered"] == ""


def test_grid_and_yaml(tmp_path):
    jobs = expand_grid({"data": ["a/fr1_desk", "b/fr2_xyz"], "stride": [10, 20], "matcher": ["aliked", "sift"]}, "m")
    assert len(jobs) == 8 and len({j.name for j in jobs}) == 8
    assert any(j.stride == 20 and "--matcher sift" in j.options for j in jobs)
    y = tmp_path / "m.yaml"
    y.write_text("jobs:\n  - {name: one, data: x, stride: 3}\ngrid:\n  data: [y]\n  robust: [gnc, cauchy]\n")
    names = [j.name for j in read_manifest(y)]
    assert names == ["one", "y-robustgnc", "y-robustcauchy"]
    for text, problem in (("jobs: {name: one, data: x}\n", "'jobs:' must be a list"), ("grid: [1]\n", "mapping")):
        y.write_text(text)
        with pytest.raises(OmslamError, match=problem):
            read_manifest(y)
    y.write_text("jobs:\n  - just a string\n  - {name: two, data: x}\n")
    first, second = read_manifest(y)
    assert "expected a mapping" in first.problem and not second.problem


def test_a_summary_that_is_not_batchs_is_not_overwritten(tmp_path):
    """A user's own summary.csv in --out was replaced by the batch's."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.csv").write_text("my,own\n1,2\n")
    manifest = tmp_path / "jobs.csv"
    manifest.write_text("name,data,stride,options\nx,nowhere,1,\n")
    for extra in ([], ["--merge"]):
        res = runner.invoke(app, ["batch", str(manifest), "--out", str(out), *extra])
        assert res.exit_code == 2 and "summary.csv: is not a batch summary" in res.output, res.output
    assert (out / "summary.csv").read_text() == "my,own\n1,2\n" and not (out / "x").exists()
    (out / "summary.csv").unlink()
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(out)])
    assert res.exit_code == 1 and rows(out / "summary.csv")["x"]["status"] == "failed"
    assert "nowhere: does not exist (a relative path is taken from " in rows(out / "summary.csv")["x"]["error"]
    res = runner.invoke(app, ["batch", str(manifest), "--out", str(out)])  # its own summary is rewritten
    assert res.exit_code == 1 and "not a batch summary" not in res.output


def test_the_line_of_a_job_says_how_many_keyframes_it_registered_where_not_all():
    """A job that registered 1 of its 2 keyframes (no ATE: one pose) printed "ok  cab" alone."""
    whole = JobResult("desk", "ok", ate_rmse_m=0.0015, frames=3, registered=3)
    assert job_line(whole) == "ok       desk  ATE 0.15 cm"
    assert job_line(JobResult("cab", "ok", frames=20, registered=9, ate_rmse_m=0.0059)).endswith(
        "ATE 0.59 cm (9 of 20)"
    )
    assert job_line(JobResult("cab", "ok", frames=2, registered=1)) == "ok       cab  1 of 2 keyframes registered"
    assert job_line(JobResult("own", "ok", frames=5, registered=5)) == "ok       own"  # no ground truth
    assert job_line(JobResult("bad", "failed", error="/x: does not exist")) == "failed   bad: /x: does not exist"


def test_a_setting_run_twice_on_one_sequence_shows_one_jobs_ate_with_its_own_coverage():
    """Two jobs of one setting on one sequence: the cell is the first job's ATE and the first job's
    coverage, not one job's ATE beside the other's coverage; the mean says n/a (one cell, two ATEs)."""
    from omslam.pipeline.batch import JobResult, summary_markdown

    common = {"status": "ok", "frames": 30, "stride": 1, "options": "", "data": "d/walk", "setting": "x"}
    results = [
        JobResult("a", ate_rmse_m=0.0181, registered=14, segments=3, **common),
        JobResult("b", ate_rmse_m=0.0102, registered=30, segments=0, **common),
    ]
    assert "| x | 1.81 (14 of 30) | n/a |" in summary_markdown(results)


def test_jobs_run_at_once_share_the_cores_unless_the_user_set_their_threads(tmp_path, monkeypatch):
    """Each job's process got every core for its thread pools: two at once on 2 cores ran 1.5
    times as long as they needed (BENCHMARKS.md). The processes here are a test double that records
    the environment it was given: what is checked is what batch hands each job."""
    import os
    import subprocess

    from omslam.pipeline import batch

    cores = len(os.sched_getaffinity(0))
    env = batch.job_environment(2, {"PATH": "/bin"})
    assert env == {
        "PATH": "/bin",
        "OMP_NUM_THREADS": str(max(1, cores // 2)),
        "OPENCV_FOR_THREADS_NUM": str(max(1, cores // 2)),
    }
    assert batch.job_environment(2, {"OMP_NUM_THREADS": "3"})["OMP_NUM_THREADS"] == "3"  # the user's
    assert batch.job_environment(1, {}) == {}  # one job at a time: as it was, every core its own
    assert batch.job_environment(cores * 2, {})["OMP_NUM_THREADS"] == "1"
    given = []

    def process(cmd, env=None, **kw):
        given.append(env)
        return subprocess.CompletedProcess(cmd, 1)

    monkeypatch.setattr(batch.subprocess, "run", process)
    for name in batch.THREAD_SETTINGS:  # the suite's workers set them for themselves (conftest.py)
        monkeypatch.delenv(name, raising=False)
    jobs = [batch.Job(name, str(FR1), 4, "--matcher sift") for name in ("a", "b")]
    results = batch.run_batch(jobs, tmp_path / "out", workers=2)
    assert [r.status for r in results] == ["failed", "failed"] and len(given) == 2
    assert all(e["OMP_NUM_THREADS"] == str(max(1, cores // 2)) for e in given)
