"""Emulator configuration: defaults of the paper's bench, TOML loading, clear rejection of bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from plant_emulator.config import ConfigError, EmulatorConfig, config_from_mapping, load_config


def test_defaults_follow_the_paper_bench() -> None:
    config = EmulatorConfig()
    assert config.period_ns == 500_000  # Ts = 500 us (paper §4)
    assert config.encoder.metres_per_count == 1e-6  # 1 um encoder (paper §4)
    # The paper's motion (0..0.1 m) lies comfortably inside both the drive limits and the end stops.
    for drive in (config.drive_a, config.drive_b):
        assert drive.position_limit_min_m <= -0.02 and drive.position_limit_max_m >= 0.12
        assert config.axis.stroke_min_m < drive.position_limit_min_m
        assert drive.position_limit_max_m < config.axis.stroke_max_m
    json.dumps(config.to_dict())  # --check-config prints it


def test_toml_overrides_only_what_it_names(tmp_path: Path) -> None:
    path = tmp_path / "bench.toml"
    path.write_text(
        "period_ns = 250000\n[axis]\nmoving_mass_kg = 2\n[drive_b]\nwatchdog_samples = 7\n"
        "[encoder]\nnoise_std_counts = 0.5\n"
    )
    config = load_config(path)
    assert config.period_ns == 250_000
    assert config.axis.moving_mass_kg == 2.0 and isinstance(config.axis.moving_mass_kg, float)
    assert config.drive_b.watchdog_samples == 7
    assert config.drive_a == EmulatorConfig().drive_a
    assert config.encoder.noise_std_counts == 0.5
    assert config.axis.coulomb_friction_n == EmulatorConfig().axis.coulomb_friction_n


@pytest.mark.parametrize(
    ("data", "named"),
    [
        ({"period": 1}, "period"),
        ({"axis": {"mass_kg": 1.0}}, "axis.mass_kg"),
        ({"drive_c": {}}, "drive_c"),
        ({"drive_a": {"watchdog_samples": 2.5}}, "drive_a.watchdog_samples"),
        ({"drive_a": {"watchdog_samples": True}}, "drive_a.watchdog_samples"),
        ({"axis": {"moving_mass_kg": "1"}}, "axis.moving_mass_kg"),
        ({"axis": 3}, "axis"),
        ({"axis": {"moving_mass_kg": -1.0}}, "axis.moving_mass_kg"),
        ({"axis": {"stroke_min_m": 0.2}}, "axis.stroke_min_m"),
        ({"drive_a": {"continuous_current_ma": 9000}}, "drive_a.continuous_current_ma"),
        ({"axis": {"coulomb_friction_n": float("nan")}}, "axis.coulomb_friction_n"),
        ({"period_ns": 0}, "period_ns"),
    ],
)
def test_bad_configuration_is_rejected_naming_the_key(data: dict, named: str) -> None:
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        config_from_mapping(data)


def test_unreadable_or_invalid_toml_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"missing\.toml"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[axis\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(bad)


def test_shipped_bench_file_spells_out_exactly_the_defaults() -> None:
    path = Path(__file__).resolve().parents[1] / "plant_emulator" / "bench.toml"
    assert load_config(path) == EmulatorConfig()
