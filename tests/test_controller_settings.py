"""Controller / disturbance configuration: bench facts first, then the TOML tables, then the command line.

The shared reading (document, bench) is :mod:`services.drive.settings`; each service builds its own table.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from plant_emulator.config import EmulatorConfig
from protocols.errors import ConfigError
from services.controller.settings import controller_config
from services.disturbance.core import ConstantForce, PeriodicForce, SpringDamper
from services.disturbance.settings import disturbance_config
from services.drive.settings import bench_from_document, read_document

TOML = """
period_ns = 250000
[encoder]
metres_per_count = 5e-7
[drive_a]
peak_current_ma = 6000
[motor_b]
force_constant_n_per_a = 20.0

[controller]
position_gain_1_s = 70.0

[disturbance]
velocity_filter_cutoff_rad_s = 1500.0
[disturbance.load]
model = "spring_damper"
stiffness_n_per_m = 250.0

[trajectory]
degree = 5
"""


@pytest.fixture
def document(tmp_path: Path) -> dict:
    path = tmp_path / "run.toml"
    path.write_text(TOML)
    return read_document(path)


def test_bench_facts_fill_the_service_configs(document: dict) -> None:
    bench = bench_from_document(document)  # the [trajectory] table belongs to another service
    controller = controller_config(bench, document)
    assert controller.period_ns == 250_000 and controller.metres_per_count == 5e-7
    assert controller.current_limit_ma == 6000 and controller.position_gain_1_s == 70.0
    disturbance = disturbance_config(bench, document)
    assert disturbance.force_constant_n_per_a == 20.0 and disturbance.period_ns == 250_000
    assert disturbance.velocity_filter_cutoff_rad_s == 1500.0
    assert disturbance.load == SpringDamper(stiffness_n_per_m=250.0)


def test_command_line_overrides_the_file(document: dict) -> None:
    bench = bench_from_document(document)
    assert (
        controller_config(bench, document, position_gain_1_s=90.0, integral_enabled=None).position_gain_1_s
        == 90
    )
    load = disturbance_config(bench, document, {"model": "constant", "value_n": -4.0}).load
    assert load == ConstantForce(value_n=-4.0)  # another model replaces the file's load table


def test_periodic_load_locks_to_the_trajectory_period() -> None:
    bench = EmulatorConfig()
    config = disturbance_config(
        bench, {}, {"model": "periodic", "amplitude_n": 5.0, "via_points": 20, "knot_span_s": 0.25}
    )
    assert config.load == PeriodicForce(amplitude_n=5.0, period_samples=10_000)


@pytest.mark.parametrize(
    ("document", "name"),
    [
        ({"controller": {"position_gain": 1.0}}, "controller.position_gain"),
        ({"controller": {"velocity_gain_a_s_per_m": -2.0}}, "velocity_gain_a_s_per_m"),
        ({"disturbance": {"load": {"model": "rubber"}}}, "disturbance.load.model"),
        ({"disturbance": {"load": {"model": "constant", "k": 1.0}}}, "disturbance.load.k"),
        ({"disturbance": {"load": {"model": "periodic", "via_points": 20}}}, "knot_span_s"),
        ({"controller": 3}, "controller"),
    ],
)
def test_bad_tables_name_the_key(document: dict, name: str) -> None:
    bench = EmulatorConfig()
    with pytest.raises(ConfigError, match=name):
        controller_config(bench, document)
        disturbance_config(bench, document)


def test_bad_bench_table_and_missing_file_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"axis\.moving_mass_kg"):
        bench_from_document({"axis": {"moving_mass_kg": -1.0}})
    with pytest.raises(ConfigError, match="config file"):
        read_document(tmp_path / "absent.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[controller\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        read_document(broken)
