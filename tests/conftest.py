import fcntl
import gc
import hashlib
import os
import shutil
from collections.abc import Callable
from pathlib import Path

# Under pytest-xdist (the default: pyproject's addopts) two workers share the 2 cores; one OpenMP
# thread each keeps them from oversubscribing (measured: 149 s for the suite, 205 s serial), and
# one OpenCV thread each (its own pthreads pool, which OMP_NUM_THREADS does not reach: SIFT on a
# 640 x 480 frame took 0.153 s of CPU on 2 threads, 0.136 s on 1).
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENCV_FOR_THREADS_NUM", "1")

import pytest

REPO = Path(__file__).resolve().parents[1]
FR1 = REPO / "data" / "tum" / "fr1_desk9"
FR3 = REPO / "data" / "tum" / "fr3_cabinet6"


def pytest_configure(config):
    """Open3D's extras deferred, as the omslam command does, where the tests are collected next (a
    worker, or a run without workers). pytest-xdist's controller collects nothing: it imports
    neither omslam nor numpy, and the workers start 0.5 s sooner."""
    if "PYTEST_XDIST_WORKER" in os.environ or not getattr(config.option, "numprocesses", None):
        from omslam.cli import defer_open3d_extras

        defer_open3d_extras()


@pytest.fixture(scope="session", autouse=True)
def cli_built_once():
    """``CliRunner.invoke`` builds the whole click command from omslam's Typer app at every call:
    every option of every command, its type hints evaluated again (14 ms a call; the suite makes
    about 180 calls). The command it builds is the same each time: nothing in ``omslam.cli`` reads
    the environment or the working folder before a command runs. So each worker builds it once.
    ``_get_command`` is Typer's own name; a Typer without it runs the suite as before, slower."""
    import functools

    import typer.testing

    built = getattr(typer.testing, "_get_command", None)
    if built is None:
        yield
        return
    typer.testing._get_command = functools.cache(built)
    yield
    typer.testing._get_command = built


def _digest(*arrays) -> str:
    import numpy as np

    h = hashlib.sha1()
    for a in arrays:
        a = np.asarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


@pytest.fixture(scope="session", autouse=True)
def pure_kernels_once_per_input():
    """Three of the pipeline's kernels are computed once per worker for each input they are given:
    SIFT on an image, the ratio test on two frames' descriptors, and ICP on two clouds from one
    start. Each test's run folder has its own caches, so the suite asked OpenCV and Open3D the same
    questions again and again: fr1_desk9's 9 frames were extracted 112 times (11.5 s of CPU, 20
    different images and settings), and its pairs matched and aligned as often. Each is a pure
    function of what the key holds (the pixels, the descriptors, the clouds' points and normals,
    the start and the settings; one OpenCV and one OpenMP thread), and each caller gets copies of
    the arrays. Everything around them runs as before: every run still reads and writes its
    folder's caches, and a test that changes a frame changes the key."""
    import copy
    import importlib
    import json

    # The packages' names are their functions (omslam.features.extract is extract()).
    extract_mod = importlib.import_module("omslam.features.extract")
    match_mod = importlib.import_module("omslam.features.match")
    pairwise = importlib.import_module("omslam.registration.pairwise")

    def once(call, key_of):
        found: dict = {}

        def cached(*args, **kwargs):
            key = key_of(*args, **kwargs)
            if key not in found:
                found[key] = call(*args, **kwargs)
            return copy.deepcopy(found[key])

        return cached

    def cloud(pc):
        return _digest(pc.points, pc.normals)

    real = (extract_mod._EXTRACT["sift"], match_mod._match_ratio, pairwise.icp)
    extract_mod._EXTRACT["sift"] = once(real[0], lambda color, conf: (_digest(color), json.dumps(conf, sort_keys=True)))
    match_mod._match_ratio = once(
        real[1], lambda f0, f1, conf: (_digest(f0.descriptors, f1.descriptors), json.dumps(conf, sort_keys=True))
    )
    pairwise.icp = once(
        real[2],
        lambda src, dst, init, *rest, **kw: (cloud(src), cloud(dst), _digest(init), rest, tuple(sorted(kw.items()))),
    )
    yield
    extract_mod._EXTRACT["sift"], match_mod._match_ratio, pairwise.icp = real


def made_once(tmp_path_factory, name: str, make: Callable[[Path], object]) -> Path:
    """The folder ``name`` that ``make(folder)`` fills, made once per run of the suite and shared by
    the pytest-xdist workers. A session fixture is made once per worker, and the synthetic rooms
    and test networks that both workers' tests read were made twice: the second copies took 3.9 s
    in one run (a timer on fixture setup). The first worker to need the folder makes it under a
    lock, the other waits for it; the tests read it and copy it before they change anything."""
    base = tmp_path_factory.getbasetemp()
    if "PYTEST_XDIST_WORKER" in os.environ:
        base = base.parent  # the run's folder, above each worker's own
    folder, done = base / f"shared-{name}", base / f"shared-{name}.done"
    with open(base / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)  # a worker that failed while making it
            folder.mkdir()
            make(folder)
            done.touch()
    return folder


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """One ``omslam demo`` (ALIKED + LightGlue on the shipped fr1/desk frames, stride 2, with the
    mesh), shared by the tests that read a complete run folder. Returns (folder, CLI output)."""
    from typer.testing import CliRunner

    from omslam.cli import app

    out = tmp_path_factory.mktemp("demo") / "demo"
    res = CliRunner().invoke(app, ["demo", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out, res.output


def pytest_collection_modifyitems(config, items):
    """Spread the suite over pytest-xdist's workers well: the tests that read the shared ``omslam
    demo`` run all go to one worker (``--dist loadgroup``), so it runs once, not once per worker;
    and the heaviest tests (``@pytest.mark.heavy``) start first, so that no worker is left running
    a long one alone at the end. That splits a module's tests, and pytest builds a module-scoped
    fixture again each time the module's tests resume: the fixtures a module's tests share are
    session-scoped (the synthetic rooms were rendered 3 times a worker instead of 2, the test
    networks' 370 MB written twice)."""
    for item in items:
        if "demo_run" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("demo"))
    items.sort(key=lambda item: item.get_closest_marker("heavy") is None)  # stable: otherwise as collected


def pytest_collection_finish(session):
    """What collection imported (torch, Open3D, ...: about 520 thousand objects) lives as long as
    the process: frozen, no full garbage collection walks it again (0.26 s each; measured 11-12 of
    them per worker in a whole run, and 5 more at pytest's exit). Then a full collection waits for
    100 collections of the middle generation, not 10: what the tests leave grows the heap, and
    the two younger generations free their garbage. Over a whole run of the suite (a gc callback)
    full collections took 4.9 s of the two workers' CPU (40 of them), and 3.9 s (25) with this;
    nearly all of those 25 happen while collecting, before this."""
    gc.collect()
    gc.freeze()
    young, middle, _ = gc.get_threshold()
    gc.set_threshold(young, middle, 100)
