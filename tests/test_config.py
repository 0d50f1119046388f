"""Configuration: types checked once, errors naming the field, every result-changing setting in a cache key."""

import numpy as np
import pytest
from conftest import FR1
from typer.testing import CliRunner

from omslam.cli import app
from omslam.config import FeatureConfig, RegistrationConfig, RunConfig, apply_overrides, load_config_file, preset
from omslam.errors import ConfigError, InputError
from omslam.pipeline.cache import registration_key

runner = CliRunner()


@pytest.mark.parametrize(
    "settings, field, expected",
    [
        ({"stride": "abc"}, "stride", "a whole number"),
        ({"stride": 2.5}, "stride", "a whole number"),
        ({"stride": 0}, "stride", "at least 1"),
        ({"registration": {"kabsch_pair": "x"}}, "registration.kabsch_pair", "a number"),
        ({"registration.kabsch_pair": float("nan")}, "registration.kabsch_pair", "a number"),
        ({"graph": {"robust": "tukey"}}, "graph.robust", "one of gnc, cauchy, huber, dcs, none"),
        ({"features": {"extractor": "orb"}}, "features.extractor", "one of aliked, disk, sift"),
        ({"features": {"max_keypoints": 0}}, "features.max_keypoints", "at least 1"),
        ({"registration": {"gn_reject": "0.1"}}, "registration.gn_reject", "a list"),
        ({"mesh": "yes"}, "mesh", "true or false"),
        ({"graph": 3}, "graph", "mapping"),
        ({"nonsense": 1}, "nonsense", "unknown setting"),
        # a number below 0 or a share above 1 was taken, and silently refused or allowed everything
        ({"graph": {"chain_drift": -1}}, "graph.chain_drift", "at least 0, got -1.0"),
        ({"registration": {"gn_reject": [0.1, -0.05]}}, "registration.gn_reject", "at least 0, got -0.05"),
        ({"graph": {"join_min_share": 5}}, "graph.join_min_share", "at most 1.0, got 5.0"),
        ({"objects": {"seed": -1}}, "objects.seed", "at least 0"),
    ],
)
def test_bad_values_name_the_field(settings, field, expected):
    with pytest.raises(ConfigError) as e:
        apply_overrides(preset("tum"), settings)
    assert e.value.field == field and expected in e.value.problem


def test_values_are_coerced_to_the_field_types():
    conf = apply_overrides(RunConfig(), {"registration": {"kabsch_pair": 1, "gn_reject": [0.2, 0.1]}, "end": None})
    assert conf.registration.kabsch_pair == 1.0 and isinstance(conf.registration.kabsch_pair, float)
    assert conf.registration.gn_reject == (0.2, 0.1)
    assert apply_overrides(RunConfig(), {"end": -2}).end == -2  # a slice's end: all but the last two frames


def test_config_file_errors_name_the_file_and_key(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("stride: abc\n")
    with pytest.raises(InputError) as e:
        load_config_file(f)
    assert str(e.value) == f"{f}: stride: expected a whole number, got 'abc'"
    res = runner.invoke(app, ["run", str(FR1), "--config", str(f), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "stride: expected a whole number" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "r").exists()  # refused before anything was written


def test_a_config_files_numbers_in_exponent_form_are_numbers(tmp_path):
    """PyYAML (YAML 1.1) reads 1e-4 as text; a user's ``refine_dense_sigma: 1e-4`` was refused as
    "expected a number"."""
    f = tmp_path / "c.yaml"
    f.write_text("graph:\n  refine_dense_sigma: 1e-4\n  refine_pixel_sigma: 2.5E-1\n  chain_base_m: 1E+0\n")
    g = load_config_file(f).graph
    assert (g.refine_dense_sigma, g.refine_pixel_sigma, g.chain_base_m) == (1e-4, 0.25, 1.0)
    f.write_text("graph:\n  refine_dense_sigma: 1e-4x\n")  # still text, still refused
    with pytest.raises(InputError, match="refine_dense_sigma: expected a number, got '1e-4x'"):
        load_config_file(f)


def test_flags_are_named_for_fields_the_cli_sets(tmp_path):
    res = runner.invoke(app, ["run", str(FR1), "--robust", "tukey", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "--robust: expected one of gnc" in res.output
    res = runner.invoke(app, ["run", str(FR1), "--max-keypoints", "0", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "--max-keypoints: must be at least 1" in res.output


def test_every_matcher_and_registration_setting_is_in_the_pair_cache_key():
    """A changed matcher setting must re-register pairs, never reuse stale results."""
    base = registration_key(FeatureConfig(), RegistrationConfig())
    assert registration_key(FeatureConfig(), RegistrationConfig()) == base
    for change in (
        {"lightglue_filter_threshold": 0.2},
        {"lightglue_depth_confidence": -1.0},
        {"lightglue_width_confidence": -1.0},
        {"max_keypoints": 512},
    ):
        assert registration_key(FeatureConfig(**change), RegistrationConfig()) != base, change
    sift = FeatureConfig("sift")
    assert registration_key(FeatureConfig("sift", sift_ratio=0.9), RegistrationConfig()) != registration_key(
        sift, RegistrationConfig()
    )
    assert registration_key(FeatureConfig(), RegistrationConfig(icp_min_correspondences=10)) != base
    assert registration_key(FeatureConfig(), RegistrationConfig(object_threshold_widening=(0.5,))) != base


def test_intrinsics_and_depth_unit_are_in_the_pair_cache_key(tmp_path):
    from conftest import FR1

    from omslam.data import open_sequence
    from omslam.pipeline.cache import calibration_key

    seq = open_sequence(FR1)
    base = registration_key(FeatureConfig(), RegistrationConfig(), "", calibration_key(seq))
    other_K = open_sequence(FR1, K=seq.K * np.array([[1.01], [1.0], [1.0]]))
    other_unit = open_sequence(FR1, depth_scale=1000.0)
    for changed in (other_K, other_unit):
        assert registration_key(FeatureConfig(), RegistrationConfig(), "", calibration_key(changed)) != base
