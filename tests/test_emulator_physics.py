"""Rigid-axis physics of the plant emulator against closed forms and an independent ODE solver."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_emulator.config import AxisConfig, DriveConfig, EmulatorConfig, EncoderConfig, MotorConfig
from plant_emulator.physics import CurrentLoop, Encoder, RigidAxis

TS_S = 500e-6


def make_axis(
    *,
    axis: AxisConfig | None = None,
    drive: DriveConfig | None = None,
    k_f: float = 17.0,
    substeps: int = 10,
) -> RigidAxis:
    axis = axis or AxisConfig(
        viscous_friction_n_s_per_m=0.0, coulomb_friction_n=0.0, stroke_min_m=-10.0, stroke_max_m=10.0
    )
    drive = drive or DriveConfig()
    motor = MotorConfig(force_constant_n_per_a=k_f)
    return RigidAxis(axis, motor, motor, drive, drive, substeps)


def run(model: RigidAxis, demand_a: float, demand_b: float, n: int) -> np.ndarray:
    positions = np.empty(n)
    for k in range(n):
        positions[k] = model.step(demand_a, demand_b, TS_S).position_m
    return positions


def test_free_mass_under_constant_force_matches_closed_form_with_current_lag() -> None:
    # m x'' = K d (1 - exp(-w t))  =>  x = (K d / m) (t^2/2 - t/w + (1 - exp(-w t)) / w^2)
    model = make_axis()
    demand_amp = 1.0
    n = 1000
    positions = run(model, demand_amp, 0.0, n)
    t = TS_S * np.arange(1, n + 1)
    w = 2 * math.pi * DriveConfig().current_loop_bandwidth_hz
    gain = 17.0 * demand_amp / AxisConfig().moving_mass_kg
    expected = gain * (t**2 / 2 - t / w + (1 - np.exp(-w * t)) / w**2)
    np.testing.assert_allclose(positions, expected, rtol=0, atol=1e-9)


def test_both_motors_add_their_forces() -> None:
    one = run(make_axis(), 1.0, 0.0, 200)
    both = run(make_axis(), 0.5, 0.5, 200)
    np.testing.assert_allclose(both, one, rtol=0, atol=1e-12)
    opposed = run(make_axis(), 1.0, -1.0, 200)
    assert np.all(opposed == 0.0)


def test_viscous_friction_matches_independent_ode_solver() -> None:
    b = 8.0
    axis = AxisConfig(viscous_friction_n_s_per_m=b, coulomb_friction_n=0.0, stroke_min_m=-10, stroke_max_m=10)
    model = make_axis(axis=axis)
    n = 2000
    positions = run(model, 2.0, 0.0, n)
    w = 2 * math.pi * DriveConfig().current_loop_bandwidth_hz

    def rhs(t: float, y: np.ndarray) -> list[float]:
        current = 2.0 * (1 - math.exp(-w * t))
        return [y[1], (17.0 * current - b * y[1]) / axis.moving_mass_kg]

    t = TS_S * np.arange(1, n + 1)
    ref = solve_ivp(rhs, (0, t[-1]), [0.0, 0.0], t_eval=t, method="DOP853", rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(positions, ref.y[0], rtol=0, atol=1e-9)


def test_coulomb_friction_sliding_matches_closed_form() -> None:
    f_c = 5.0
    axis = AxisConfig(
        viscous_friction_n_s_per_m=0.0, coulomb_friction_n=f_c, stroke_min_m=-10, stroke_max_m=10
    )
    drive = DriveConfig(current_loop_bandwidth_hz=1e5)  # stick phase of ~0.5 us: negligible
    model = make_axis(axis=axis, drive=drive)
    n = 1000
    positions = run(model, 1.0, 0.0, n)
    t = TS_S * np.arange(1, n + 1)
    w = 2 * math.pi * 1e5
    m = axis.moving_mass_kg
    force = 17.0
    expected = (force - f_c) / m * t**2 / 2 - force / m * (t / w - (1 - np.exp(-w * t)) / w**2)
    np.testing.assert_allclose(positions, expected, rtol=0, atol=1e-7)


def test_force_below_coulomb_friction_does_not_move_the_mass() -> None:
    axis = AxisConfig(coulomb_friction_n=5.0, stroke_min_m=-10, stroke_max_m=10)
    model = make_axis(axis=axis)
    positions = run(model, 4.9 / 17.0, 0.0, 500)
    assert np.all(positions == 0.0)


def test_moving_mass_with_friction_comes_to_rest_and_stays() -> None:
    # A 1 kg axis: the stopping time below is v0 m / F_c with m = 1 kg.
    axis = AxisConfig(
        moving_mass_kg=1.0,
        coulomb_friction_n=2.0,
        initial_velocity_m_s=0.3,
        stroke_min_m=-10,
        stroke_max_m=10,
    )
    model = make_axis(axis=axis)
    velocities = []
    for _ in range(2000):
        velocities.append(model.step(0.0, 0.0, TS_S).velocity_m_s)
    v = np.array(velocities)
    assert np.all(v >= 0.0), "friction must never reverse the motion"
    assert v[-1] == 0.0
    # Pure Coulomb deceleration alone would stop it after v0 m / F_c = 0.15 s; viscous makes it sooner.
    assert np.argmax(v == 0.0) * TS_S <= 0.15 + TS_S


@pytest.mark.parametrize("stop", ["max", "min"])
def test_end_stop_is_plastic_no_overshoot_no_energy_gained(stop: str) -> None:
    sign = 1.0 if stop == "max" else -1.0
    axis = AxisConfig(
        viscous_friction_n_s_per_m=0.0,
        coulomb_friction_n=0.0,
        stroke_min_m=-0.01,
        stroke_max_m=0.01,
        initial_velocity_m_s=sign * 0.5,
    )
    model = make_axis(axis=axis)
    energies, positions = [], []
    for k in range(400):
        demand = sign * 1.0 if k >= 200 else 0.0  # later push into the stop
        state = model.step(demand, 0.0, TS_S)
        energies.append(0.5 * axis.moving_mass_kg * state.velocity_m_s**2)
        positions.append(state.position_m)
    positions_arr = np.array(positions)
    limit = axis.stroke_max_m if stop == "max" else axis.stroke_min_m
    assert np.all(positions_arr <= axis.stroke_max_m) and np.all(positions_arr >= axis.stroke_min_m)
    assert positions_arr[-1] == limit
    assert np.all(np.diff(energies[:200]) <= 0.0), "kinetic energy never grows without a driving force"
    assert energies[199] == 0.0 and energies[-1] == 0.0, "no bounce, no creep into the stop"
    # Pulling away from the stop moves the mass again.
    away = model.step(-sign * 2.0, 0.0, TS_S)
    for _ in range(20):
        away = model.step(-sign * 2.0, 0.0, TS_S)
    assert abs(away.position_m) < abs(limit)


def test_unpowered_drive_carries_no_current() -> None:
    model = make_axis()
    for _ in range(10):
        model.step(1.0, 0.0, TS_S)
    assert model.state.current_drive_a_amp > 0.9
    state = model.step(1.0, 3.0, TS_S, powered_a=False, powered_b=False)
    assert state.current_drive_a_amp == 0.0 and state.current_drive_b_amp == 0.0


def test_current_loop_is_first_order_and_saturates_at_peak() -> None:
    drive = DriveConfig(peak_current_ma=8000, current_loop_bandwidth_hz=200.0)
    model = make_axis(drive=drive)
    currents = []
    for _ in range(100):
        currents.append(model.step(20.0, -20.0, TS_S).current_drive_a_amp)
    i = np.array(currents)
    assert np.all(i <= 8.0)
    t = TS_S * np.arange(1, 101)
    np.testing.assert_allclose(i, 8.0 * (1 - np.exp(-2 * math.pi * 200.0 * t)), rtol=1e-12)
    assert model.state.current_drive_b_amp == pytest.approx(-i[-1])
    loop = CurrentLoop(drive)
    assert loop.saturate(-1e9) == -8.0


def test_halving_the_internal_step_changes_a_one_second_trajectory_by_less_than_one_count() -> None:
    # The open-loop currents below were chosen on a 1 kg axis (stick-slip and end-stop contacts whose
    # sub-step resolution is what is checked); the bench's default mass is not the point here.
    config = EmulatorConfig(axis=AxisConfig(moving_mass_kg=1.0))
    n = round(1.0 / config.period_s)
    t = config.period_s * np.arange(n)
    demand_a = 2.0 * np.sin(2 * math.pi * 3.0 * t) + 0.3
    demand_b = -1.0 * np.sin(2 * math.pi * 7.0 * t + 0.4)
    trajectories = []
    for substeps in (config.substeps, 2 * config.substeps):
        axis = RigidAxis(
            config.axis, config.motor_a, config.motor_b, config.drive_a, config.drive_b, substeps
        )
        positions = np.empty(n)
        velocities = np.empty(n)
        for k in range(n):
            state = axis.step(demand_a[k], demand_b[k], config.period_s)
            positions[k], velocities[k] = state.position_m, state.velocity_m_s
        trajectories.append((positions, velocities))
    (x1, v1), (x2, _) = trajectories
    assert np.ptp(x1) > 5e-3, "the test trajectory must actually move"
    assert np.count_nonzero(np.diff(np.sign(v1[v1 != 0]))) >= 4, "and reverse (friction switching)"
    assert np.max(np.abs(x1 - x2)) < config.encoder.metres_per_count


def test_encoder_quantises_to_nearest_count() -> None:
    encoder = Encoder(EncoderConfig())
    assert encoder.read(0.0) == 0
    assert encoder.read(0.1) == 100_000
    assert encoder.read(1.4e-6) == 1
    assert encoder.read(-2.6e-6) == -3


def test_encoder_noise_is_seeded_and_has_the_configured_spread() -> None:
    config = EncoderConfig(noise_std_counts=2.0, noise_seed=7)
    first, second = Encoder(config), Encoder(config)
    other = Encoder(dataclasses.replace(config, noise_seed=8))
    a = np.array([first.read(0.05) for _ in range(4000)])
    b = np.array([second.read(0.05) for _ in range(4000)])
    c = np.array([other.read(0.05) for _ in range(4000)])
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.std(a - 50_000) == pytest.approx(math.sqrt(2.0**2 + 1 / 12), rel=0.08)


def test_a_whole_sample_step_equals_the_sub_steps_where_the_mass_slides_one_way() -> None:
    """The one-step fast path changes nothing but rounding: against the same ``substeps`` sub-steps
    done one by one (substeps = 1 never takes it), over a trajectory that slides, reverses (stick-slip
    at Coulomb friction) and stops."""
    config = EmulatorConfig(axis=AxisConfig(moving_mass_kg=1.0))
    n = round(1.0 / config.period_s)
    t = config.period_s * np.arange(n)
    demand_a = 2.0 * np.sin(2 * math.pi * 3.0 * t) + 0.3
    demand_b = -1.0 * np.sin(2 * math.pi * 7.0 * t + 0.4)
    parts = (config.axis, config.motor_a, config.motor_b, config.drive_a, config.drive_b)
    fast = RigidAxis(*parts, config.substeps)
    sliced = RigidAxis(*parts, 1)
    h = config.period_s / config.substeps
    worst_x = worst_v = 0.0
    for k in range(n):
        a = fast.step(demand_a[k], demand_b[k], config.period_s)
        for _ in range(config.substeps):
            b = sliced.step(demand_a[k], demand_b[k], h)
        worst_x = max(worst_x, abs(a.position_m - b.position_m))
        worst_v = max(worst_v, abs(a.velocity_m_s - b.velocity_m_s))
        assert a.current_drive_a_amp == pytest.approx(b.current_drive_a_amp, abs=1e-9)
    assert worst_x < 1e-9 and worst_v < 1e-6, (worst_x, worst_v)
