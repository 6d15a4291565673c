"""ekf.toml: the built-in file loads; malformed files are ConfigErrors naming the problem."""

from __future__ import annotations

import pytest

from karl.config import builtin_path
from karl.errors import ConfigError
from karl.estimation import load_ekf_config
from karl.estimation.config import EKF_CONFIG_VERSION


def test_builtin_config_loads_with_units():
    cfg = load_ekf_config()
    assert cfg.version == EKF_CONFIG_VERSION
    assert cfg.loss.mode in ("predict_only", "last_observation")
    assert cfg.noise.meas_pos_sigma == pytest.approx(0.005)
    assert cfg.noise.meas_rot_sigma_rad == pytest.approx(0.0349, abs=1e-4)
    assert 0 < cfg.gating.chi2_level < 1


@pytest.mark.parametrize(
    "old, new, match",
    [
        ("version = 1", "version = 7", "version"),
        ('mode = "predict_only"', 'mode = "hope"', "not one of"),
        ("chi2_level = 0.99", "chi2_level = 1.5", "chi2_level"),
        ("chi2_level = 0.99", "chi2_lvl = 0.99", "unknown key"),
        ("meas_pos_sigma = 0.005", "meas_pos_sigma = -0.005", "meas_pos_sigma"),
        ("enabled = false", "enabled = 1", "true/false"),
    ],
)
def test_bad_config_is_a_config_error(tmp_path, old, new, match):
    text = builtin_path("ekf").read_text()
    assert old in text
    p = tmp_path / "ekf.toml"
    p.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError, match=match):
        load_ekf_config(p)


def test_missing_key_and_missing_file(tmp_path):
    text = builtin_path("ekf").read_text()
    p = tmp_path / "ekf.toml"
    p.write_text("\n".join(l for l in text.splitlines() if not l.startswith("fresh_s")))
    with pytest.raises(ConfigError, match="fresh_s"):
        load_ekf_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_ekf_config(tmp_path / "nope.toml")
