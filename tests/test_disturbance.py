"""Disturbance service (motor B): load models, force sign and magnitude, current conversion, sequencing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocols.errors import ConfigError
from protocols.frames import ControlWord, DriveState
from services.disturbance.core import (
    ConstantForce,
    DisturbanceConfig,
    DisturbanceService,
    LoadModel,
    PeriodicForce,
    SpringDamper,
)
from tests.helpers import TS_NS, feedback

TS = TS_NS * 1e-9


def test_paper_spring_damper_is_the_default() -> None:
    load = DisturbanceConfig().load
    assert isinstance(load, SpringDamper)
    assert (load.stiffness_n_per_m, load.damping_n_s_per_m) == (500.0, 100.0)


@pytest.mark.parametrize(
    ("position_m", "velocity_m_s", "force_n"),
    [(0.01, 0.0, -5.0), (-0.02, 0.0, 10.0), (0.0, 0.1, -10.0), (0.01, -0.1, 5.0)],
)
def test_spring_damper_force_sign_and_magnitude(
    position_m: float, velocity_m_s: float, force_n: float
) -> None:
    # Positive force pushes toward +position: the spring pulls back to 0, the damper opposes motion.
    assert SpringDamper().force_n(0, position_m, velocity_m_s) == pytest.approx(force_n)


def test_service_turns_spring_force_into_drive_b_current() -> None:
    service = DisturbanceService(DisturbanceConfig(force_constant_n_per_a=20.0))
    # At rest at +10 mm (10_000 counts of 1 µm): F = -500 * 0.01 = -5 N -> -5/20 A = -250 mA.
    for k in range(3):
        command = service.step(feedback(k, 10_000))
    assert command.seq == 2
    assert command.demand_current_ma == -250
    assert command.control_word == int(ControlWord.operate())
    assert service.last_force_n == pytest.approx(-5.0)


def test_damper_uses_the_filtered_encoder_velocity() -> None:
    cutoff = 1000.0
    service = DisturbanceService(DisturbanceConfig(velocity_filter_cutoff_rad_s=cutoff))
    # Constant 0.1 m/s = 50 counts per 500 µs sample, starting at 0.
    currents = [service.step(feedback(k, 50 * k)).demand_current_ma for k in range(400)]
    k = np.arange(400)
    position = 50e-6 * k
    velocity = 0.1 * (1.0 - np.exp(-cutoff * TS * k))  # first-order filter from 0
    expected_ma = np.round((-500.0 * position - 100.0 * velocity) / 17.0 * 1000.0)
    np.testing.assert_allclose(currents, expected_ma, atol=1.0)
    assert currents[-1] == round((-500.0 * position[-1] - 10.0) / 17.0 * 1000.0)


def test_constant_force_and_current_limit() -> None:
    service = DisturbanceService(DisturbanceConfig(load=ConstantForce(value_n=-17.0), current_limit_ma=8000))
    assert service.step(feedback(0, 123)).demand_current_ma == -1000
    limited = DisturbanceService(DisturbanceConfig(load=ConstantForce(value_n=500.0), current_limit_ma=3000))
    assert limited.step(feedback(0, 0)).demand_current_ma == 3000
    assert limited.counters()["saturated_samples"] == 1


def test_periodic_force_is_locked_to_the_trajectory_period() -> None:
    load = PeriodicForce.for_trajectory(
        via_points=20, knot_span_s=0.25, period_ns=TS_NS, amplitude_n=8.0, offset_n=1.0
    )
    assert load.period_samples == 20 * 500  # n T / Ts
    samples = np.arange(0, 30_000, 7)
    forces = np.array([load.force_n(int(k), 0.0, 0.0) for k in samples])
    again = np.array([load.force_n(int(k) + load.period_samples, 0.0, 0.0) for k in samples])
    np.testing.assert_allclose(forces, again, atol=1e-9)
    assert load.force_n(0, 0.0, 0.0) == pytest.approx(1.0)
    assert load.force_n(load.period_samples // 4, 0.0, 0.0) == pytest.approx(9.0)
    assert forces.max() <= 9.0 and forces.min() >= -7.0
    with pytest.raises(ConfigError, match="knot_span_s"):
        PeriodicForce.for_trajectory(
            via_points=20, knot_span_s=0.00025 * 3.5, period_ns=TS_NS, amplitude_n=1.0
        )


def test_every_load_satisfies_the_interface() -> None:
    for load in (SpringDamper(), ConstantForce(), PeriodicForce()):
        assert isinstance(load, LoadModel)
        assert math.isfinite(load.force_n(5, 0.01, 0.1))


def test_no_current_unless_enabled_and_quick_stop_on_shutdown() -> None:
    service = DisturbanceService()
    for state in (DriveState.SWITCH_ON_DISABLED, DriveState.READY_TO_SWITCH_ON, DriveState.ERROR):
        assert service.step(feedback(0, 10_000, state)).demand_current_ma == 0
    assert service.step(feedback(1, 10_000)).demand_current_ma != 0
    service.shutdown()
    command = service.step(feedback(2, 10_000))
    assert command.demand_current_ma == 0 and not command.control_word & ControlWord.QUICK_STOP_N
    service.step(feedback(3, 10_000, DriveState.QUICK_STOP))
    assert service.stopped


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"force_constant_n_per_a": 0.0}, "force_constant_n_per_a"),
        ({"metres_per_count": math.inf}, "metres_per_count"),
        ({"current_limit_ma": -1}, "current_limit_ma"),
        ({"load": object()}, "load"),
    ],
)
def test_bad_config_is_named(kwargs: dict, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        DisturbanceConfig(**kwargs)


def test_bad_load_parameters_are_named() -> None:
    with pytest.raises(ConfigError, match="stiffness_n_per_m"):
        SpringDamper(stiffness_n_per_m=-1.0)
    with pytest.raises(ConfigError, match="period_samples"):
        PeriodicForce(period_samples=1)
    with pytest.raises(ConfigError, match="value_n"):
        ConstantForce(value_n=math.nan)
