import os
from pathlib import Path

# Under pytest-xdist (the default: pyproject's addopts) two workers share the 2 cores; one OpenMP
# thread each keeps them from oversubscribing (measured: 149 s for the suite, 205 s serial).
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
FR1 = REPO / "data" / "tum" / "fr1_desk9"
FR3 = REPO / "data" / "tum" / "fr3_cabinet6"


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """One ``omslam demo`` (ALIKED + LightGlue on the shipped fr1/desk frames, stride 2, with the
    mesh), shared by the tests that read a complete run folder. Returns (folder, CLI output)."""
    from omslam.cli import app

    out = tmp_path_factory.mktemp("demo") / "demo"
    res = CliRunner().invoke(app, ["demo", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out, res.output
