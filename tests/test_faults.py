"""Fault injection: a run killed with SIGKILL at any stage resumes to the identical trajectory.

Each killed run is a real ``omslam run`` process that sends itself SIGKILL at a chosen point: no
Python cleanup, no ``finally``, as when a cluster's scheduler or the OOM killer ends a job. Only
the point is chosen, by patching inside that process alone; everything it kills is omslam's real
code writing real files. The processes are forked from multiprocessing's fork server, a fresh
interpreter that has imported omslam (torch, Open3D) once and run nothing else: forking this
test's own process, after OpenMP has run in it, would deadlock the child, and a fresh interpreter
per point spent 5 of each point's 6 s on imports.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
from pathlib import Path

import pytest
from typer.testing import CliRunner

from omslam import io as io_mod
from omslam.cli import app
from omslam.pipeline import cache as cache_mod
from omslam.pipeline import run as run_mod
from omslam.pipeline.folder import read_record

FR1 = Path(__file__).resolve().parents[1] / "data" / "tum" / "fr1_desk9"
ARGS = ["--matcher", "sift", "--stride", "4", "--no-mesh"]  # 3 keyframes: 2 odometry pairs, 1 loop
runner = CliRunner()


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _dying_after_write(real, should_die):
    """atomic_path that is killed after the body wrote its temporary file, before the rename."""

    @contextlib.contextmanager
    def atomic_path(path, durable=True):
        with real(path, durable) as tmp:
            yield tmp
            if should_die(path):
                _die()

    return atomic_path


def _nth_call(n: int):
    calls = {"n": 0}

    def hit(*_):
        calls["n"] += 1
        return calls["n"] == n

    return hit


def _patch_kill(point: str) -> None:
    if point == "features":  # the third feature file, written but not yet renamed
        cache_mod.atomic_path = _dying_after_write(io_mod.atomic_path, _nth_call(3))
    elif point in ("odometry", "loops"):  # pair 2 is the second odometry pair, pair 3 the loop closure
        real, hit = run_mod.registered, _nth_call(2 if point == "odometry" else 3)

        def registered(*a, **kw):
            if hit():
                _die()
            return real(*a, **kw)

        run_mod.registered = registered
    elif point == "outputs":  # trajectory.txt is written; report.json is a temporary file
        io_mod.atomic_path = _dying_after_write(io_mod.atomic_path, lambda p: os.path.basename(p) == "report.json")


def _killed_run(point: str, out: str, log: str) -> None:
    with open(log, "w") as f:  # the child's output, for the assertion message
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
    _patch_kill(point)
    app(["run", str(FR1), "--out", out, *ARGS], standalone_mode=False)
    os._exit(3)  # reached only if the kill point was never hit


FORKS = multiprocessing.get_context("forkserver")
# What this module imports (torch and Open3D with them). Not this module by name: Python 3.11's fork
# server ignores the test's sys.path when it preloads, and skips a module it cannot find in silence.
FORKS.set_forkserver_preload(["omslam.cli", "omslam.pipeline.run", "omslam.pipeline.outputs"])


def temporaries(folder):
    return [p for p in folder.rglob(".*") if p.is_file() and io_mod.is_temporary(p)]


@pytest.fixture(scope="session")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "whole"
    assert runner.invoke(app, ["run", str(FR1), "--out", str(out), *ARGS]).exit_code == 0
    return (out / "trajectory.txt").read_bytes()


@pytest.mark.heavy
@pytest.mark.xdist_group("faults")  # one worker, one fork server for the four
@pytest.mark.parametrize("point", ["features", "odometry", "loops", "outputs"])
def test_sigkill_at_any_stage_resumes_to_the_identical_trajectory(point, uninterrupted, tmp_path, monkeypatch):
    out = tmp_path / "r"
    log = tmp_path / "child.log"
    # Importing Open3D starts OpenMP's thread pool, and a child forked from a process with a pool
    # deadlocks; with one thread there is none (under xdist every worker has one already). The
    # trajectory does not depend on it (measured: the same bytes with 1 and 2 threads).
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # read by the fork server when the first child starts
    child = FORKS.Process(target=_killed_run, args=(point, str(out), str(log)))
    child.start()
    child.join(300)
    if child.is_alive():
        child.kill()
    assert child.exitcode == -signal.SIGKILL, f"not killed at {point}: exit {child.exitcode}\n{log.read_text()}"
    assert read_record(out)["status"] == "running"  # what a killed run leaves: no claim of success
    if point == "outputs":
        assert (out / "trajectory.txt").is_file() and not (out / "report.json").exists()
    if point in ("features", "outputs"):
        assert temporaries(out), "the kill point should have left a temporary file"
    res = runner.invoke(app, ["run", str(FR1), "--out", str(out), *ARGS])
    assert res.exit_code == 0, res.output
    assert (out / "trajectory.txt").read_bytes() == uninterrupted
    assert read_record(out)["status"] == "complete"
    assert temporaries(out) == []
