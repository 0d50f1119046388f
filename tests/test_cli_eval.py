import json

import numpy as np
import pytest
from conftest import FR1
from typer.testing import CliRunner

from omslam.cli import app
from omslam.trajectory import Trajectory, read_tum, write_tum

runner = CliRunner()


@pytest.fixture
def est_file(tmp_path):
    gt = read_tum(FR1 / "groundtruth.txt")
    sub = gt.subset(np.arange(0, len(gt), 10))
    rng = np.random.default_rng(0)
    est = Trajectory(sub.stamps, sub.positions + rng.normal(scale=0.01, size=sub.positions.shape), sub.quats)
    path = tmp_path / "est.txt"
    write_tum(path, est)
    return path


def test_eval_outputs(tmp_path, est_file):
    res = runner.invoke(
        app,
        [
            "eval",
            str(est_file),
            str(FR1 / "groundtruth.txt"),
            "--json",
            str(tmp_path / "r.json"),
            "--plot",
            str(tmp_path / "p.png"),
            "--evo-zip",
            str(tmp_path / "r.zip"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "rmse" in res.output
    d = json.loads((tmp_path / "r.json").read_text())
    assert 0.005 < d["ate_m"]["rmse"] < 0.03 and d["ate_m"]["count"] > 200
    assert d["settings"]["align"] == "se3" and len(d["alignment"]["matrix_sim3"]) == 4
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    from evo.tools import file_interface

    r = file_interface.load_res_file(str(tmp_path / "r.zip"))
    assert r.stats["rmse"] == pytest.approx(d["ate_m"]["rmse"])
    assert len(r.np_arrays["error_array"]) == d["ate_m"]["count"]


@pytest.mark.parametrize(
    "make, msg",
    [
        (lambda p: None, "trajectory file is missing"),
        (lambda p: p.write_text(""), "no poses found"),
        (lambda p: p.write_text("garbage here\n"), "expected 8 values"),
        (lambda p: p.write_text("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n3 0 0 0 0 0 0 1\n"), "only 0 poses match"),
    ],
)
def test_eval_bad_input(tmp_path, make, msg):
    p = tmp_path / "bad.txt"
    make(p)
    res = runner.invoke(app, ["eval", str(p), str(FR1 / "groundtruth.txt")])
    assert res.exit_code == 2
    assert msg in res.output and "Traceback" not in res.output
    assert str(p) in res.output


def test_eval_fewer_than_three(tmp_path):
    gt = read_tum(FR1 / "groundtruth.txt")
    p = tmp_path / "two.txt"
    write_tum(p, gt.subset([0, 5]))
    res = runner.invoke(app, ["eval", str(p), str(FR1 / "groundtruth.txt")])
    assert res.exit_code == 2 and "at least 3" in res.output


def test_eval_unknown_alignment(est_file):
    res = runner.invoke(app, ["eval", str(est_file), str(FR1 / "groundtruth.txt"), "--align", "weird"])
    assert res.exit_code == 2 and "unknown alignment" in res.output
    # nan matched no pose, and the error blamed the files ("only 0 poses match")
    res = runner.invoke(app, ["eval", str(est_file), str(FR1 / "groundtruth.txt"), "--offset", "nan"])
    assert res.exit_code == 2 and "--offset: must be a finite number of seconds, got nan" in res.output, res.output


def test_version():
    from omslam import __version__

    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"omslam {__version__}"


def test_sim3_on_a_motionless_estimate_is_refused_not_nan(tmp_path):
    gt = read_tum(FR1 / "groundtruth.txt")
    still = Trajectory.from_poses(gt.stamps[:50], np.tile(np.eye(4), (50, 1, 1)))
    write_tum(tmp_path / "still.txt", still)
    res = runner.invoke(
        app,
        [
            "eval",
            str(tmp_path / "still.txt"),
            str(FR1 / "groundtruth.txt"),
            "--align",
            "sim3",
            "--json",
            str(tmp_path / "out.json"),
        ],
    )
    assert res.exit_code == 2 and "--align: sim3 needs an estimate that moves" in res.output
    assert not (tmp_path / "out.json").exists()


def test_an_output_path_that_is_a_folder_is_an_error_not_a_traceback(est_file, tmp_path):
    (tmp_path / "out.json").mkdir()
    res = runner.invoke(
        app, ["eval", str(est_file), str(FR1 / "groundtruth.txt"), "--json", str(tmp_path / "out.json")]
    )
    assert res.exit_code == 2 and "is a folder" in res.output and "Traceback" not in res.output
    (tmp_path / "ate.png").mkdir()  # the JSON was written, then the plot refused
    argv = ["--json", str(tmp_path / "a.json"), "--plot", str(tmp_path / "ate.png")]
    res = runner.invoke(app, ["eval", str(est_file), str(FR1 / "groundtruth.txt"), *argv])
    assert res.exit_code == 2 and "ate.png: is a folder" in res.output and not (tmp_path / "a.json").exists()


def test_the_plot_is_written_in_the_format_its_name_says(est_file, tmp_path):
    """--plot ate.pdf wrote PNG bytes into a .pdf (no viewer opens it)."""
    gt = str(FR1 / "groundtruth.txt")
    for name, head in (("ate.pdf", b"%PDF"), ("ate.svg", b"<?xml"), ("ate.png", b"\x89PNG")):
        assert runner.invoke(app, ["eval", str(est_file), gt, "--plot", str(tmp_path / name)]).exit_code == 0
        assert (tmp_path / name).read_bytes().startswith(head), name
    res = runner.invoke(
        app, ["eval", str(est_file), gt, "--plot", str(tmp_path / "ate.txt"), "--json", str(tmp_path / "j.json")]
    )
    assert res.exit_code == 2 and "ate.txt: a plot is written as PNG, PDF or SVG" in res.output, res.output
    assert not (tmp_path / "ate.txt").exists() and not (tmp_path / "j.json").exists()  # nothing half-written


def test_open3d_extras_are_not_loaded_until_used():
    """The omslam command (and this suite, through conftest) defers ``open3d.ml`` and
    ``open3d.visualization``: scikit-learn and scipy.stats, Plotly and Dash at every process's start
    (1.7-2.5 s), for datasets and viewers omslam never uses. The modules are still there, the real
    ones, for anything that touches them."""
    import importlib.util
    import subprocess
    import sys

    import open3d  # noqa: F401  (imported by collection already: this is the state it left)

    assert "open3d.ml" in sys.modules and "open3d._ml3d" not in sys.modules
    assert "sklearn" not in sys.modules and "dash" not in sys.modules and "plotly" not in sys.modules
    assert importlib.util.find_spec("open3d._ml3d") is not None
    # A fresh process: deferred, and run whole on their first use.
    probe = (
        "import sys; from omslam.cli import defer_open3d_extras; defer_open3d_extras(); import open3d as o3d; "
        "assert 'dash' not in sys.modules; import open3d.visualization.rendering as r; "
        "assert 'dash' in sys.modules and callable(o3d.visualization.draw_plotly); print(r.__name__)"
    )
    cp = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert cp.returncode == 0 and cp.stdout.strip().endswith("visualization.rendering"), cp.stderr
