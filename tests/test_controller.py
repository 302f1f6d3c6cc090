"""Position controller (motor A): the cascade law, set-point pairing, drive sequencing, step response.

The step response is checked on a model of our own (mass + spring-damper load + first-order current loop,
discretised exactly with a matrix exponential) against an independent linear closed-loop recursion and the
closed-form static gain of the P position loop with a spring load.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.linalg import expm

from protocols.errors import ConfigError
from protocols.frames import ControlWord, DriveCommand, DriveState
from services.controller.core import (
    CascadeLaw,
    ControllerConfig,
    PositionController,
    SetpointSelector,
    SetpointStatus,
)
from services.drive.sequencer import BASE_WORD, DriveSequencer
from services.drive.velocity import VelocityEstimator
from tests.helpers import TS_NS, feedback, setpoint

TS = TS_NS * 1e-9


class MassModel:
    """Our own plant model: m q'' = Kf i - (b + c) q' - k q, i' = w_i (d - i), held demand over each Ts."""

    def __init__(self, mass_kg=1.0, kf=17.0, damping=105.0, stiffness=500.0, w_i=2 * math.pi * 1000.0):
        a = np.array(
            [[0.0, 1.0, 0.0], [-stiffness / mass_kg, -damping / mass_kg, kf / mass_kg], [0.0, 0.0, -w_i]]
        )
        b = np.array([[0.0], [0.0], [w_i]])
        # Exact ZOH discretisation through the augmented matrix exponential.
        aug = np.zeros((4, 4))
        aug[:3, :3] = a * TS
        aug[:3, 3:] = b * TS
        phi = expm(aug)
        self.ad, self.bd = phi[:3, :3], phi[:3, 3]
        self.x = np.zeros(3)

    def advance(self, demand_a: float) -> None:
        self.x = self.ad @ self.x + self.bd * demand_a


def run_step_objects(config: ControllerConfig, target_m: float, samples: int, model: MassModel) -> np.ndarray:
    controller = PositionController(config)
    positions = np.empty(samples)
    for k in range(samples):
        counts = round(model.x[0] / config.metres_per_count)
        positions[k] = counts * config.metres_per_count
        controller.offer_setpoint(setpoint(k, target_m))
        command = controller.step(feedback(k, counts))
        model.advance(command.demand_current_ma * 1e-3)
    return positions


# -- configuration ------------------------------------------------------------------------------------
def test_defaults_follow_the_paper() -> None:
    config = ControllerConfig()
    assert config.integral_enabled is False  # paper, footnote 1
    assert config.velocity_feedforward == 0.0
    assert config.period_ns == 500_000


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("position_gain_1_s", -1.0),
        ("velocity_gain_a_s_per_m", 0.0),
        ("velocity_gain_a_s_per_m", math.nan),
        ("velocity_feedforward", 1.5),
        ("current_limit_ma", 0),
        ("setpoint_timeout_samples", 0),
        ("period_ns", 0),
        ("metres_per_count", -1e-6),
        ("velocity_filter_cutoff_rad_s", math.nan),
    ],
)
def test_bad_parameters_are_named(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        ControllerConfig(**{field: value})


# -- velocity estimate ----------------------------------------------------------------------------------
def test_velocity_filter_step_is_the_first_order_closed_form() -> None:
    cutoff = 500.0
    estimator = VelocityEstimator(TS, 1e-6, cutoff)
    estimator.update(0)
    velocity = 0.2  # m/s: 100 counts per sample
    got = [estimator.update(100 * (k + 1)) for k in range(200)]
    expected = velocity * (1.0 - np.exp(-cutoff * TS * np.arange(1, 201)))
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)


def test_unfiltered_velocity_is_the_backward_difference() -> None:
    estimator = VelocityEstimator(TS, 1e-6, math.inf)
    assert estimator.update(1000) == 0.0  # no previous sample yet
    assert estimator.update(1003) == pytest.approx(3e-6 / TS)


def test_velocity_over_a_feedback_gap_divides_by_the_samples_that_elapsed() -> None:
    estimator = VelocityEstimator(TS, 1e-6, math.inf)
    estimator.update(1000, seq=10)
    # Samples 11 and 12 were lost: 30 counts over 3 periods is 10 counts per period, not a spike of 30.
    assert estimator.update(1030, seq=13) == pytest.approx(10e-6 / TS)
    # A repeated sample (lockstep re-publishes feedback until answered) changes nothing.
    assert estimator.update(1030, seq=13) == pytest.approx(10e-6 / TS)
    assert estimator.update(1040, seq=14) == pytest.approx(10e-6 / TS)


# -- cascade law ----------------------------------------------------------------------------------------
def test_p_position_pi_velocity_law_and_limit() -> None:
    config = ControllerConfig(position_gain_1_s=80.0, velocity_gain_a_s_per_m=10.0, current_limit_ma=3000)
    law = CascadeLaw(config)
    # 1 mm error at 0.05 m/s: Kv (Kq e - v) = 10 (0.08 - 0.05) = 0.3 A; integral off, so repeatable.
    for _ in range(3):
        assert law.update(0.011, 0.0, 0.010, 0.05) == pytest.approx(0.3)
    assert law.update(1.0, 0.0, 0.0, 0.0) == pytest.approx(3.0)  # limited
    assert law.saturated
    assert law.update(-1.0, 0.0, 0.0, 0.0) == pytest.approx(-3.0)


def test_integral_term_accumulates_when_enabled_and_does_not_wind_up() -> None:
    config = ControllerConfig(
        position_gain_1_s=80.0, velocity_gain_a_s_per_m=10.0, integral_enabled=True, integral_time_s=0.01
    )
    law = CascadeLaw(config)
    velocity_error = 0.08  # from a 1 mm position error
    outputs = [law.update(0.001, 0.0, 0.0, 0.0) for _ in range(10)]
    ki = 10.0 * TS / 0.01
    np.testing.assert_allclose(outputs, 10.0 * velocity_error + ki * velocity_error * np.arange(1, 11))
    law.reset()
    for _ in range(100_000):
        law.update(1.0, 0.0, 0.0, 0.0)  # saturated for a long time
    assert abs(law.integral_a) <= config.current_limit_ma * 1e-3 + 1e-9


def test_velocity_feedforward_adds_the_reference_velocity() -> None:
    law = CascadeLaw(
        ControllerConfig(position_gain_1_s=80.0, velocity_gain_a_s_per_m=10.0, velocity_feedforward=1.0)
    )
    assert law.update(0.0, 0.1, 0.0, 0.0) == pytest.approx(1.0)
    assert CascadeLaw(ControllerConfig()).update(0.0, 0.1, 0.0, 0.0) == 0.0  # off by default


# -- set-point pairing ----------------------------------------------------------------------------------
def test_selector_pairs_exact_sample_and_counts_stale_and_missing() -> None:
    selector = SetpointSelector(timeout_samples=3)
    assert selector.select(0).status is SetpointStatus.WAITING
    for sample in (1, 2, 3):
        selector.offer(setpoint(sample, sample * 1e-3))
    choice = selector.select(2)
    assert choice.status is SetpointStatus.EXACT and choice.setpoint is not None
    assert choice.setpoint.sample == 2  # not the newest (3): the one of this sample
    choice = selector.select(5)
    assert choice.status is SetpointStatus.STALE and choice.setpoint is not None
    assert choice.setpoint.sample == 3  # newest held
    assert selector.select(6).status is SetpointStatus.STALE
    assert selector.select(7).status is SetpointStatus.STALE
    assert selector.select(8).status is SetpointStatus.MISSING  # > 3 samples since the last arrival
    assert (selector.exact, selector.stale, selector.missing) == (1, 3, 1)
    selector.offer(setpoint(9, 0.0))
    assert selector.has(9) and not selector.has(8)
    assert selector.select(9).status is SetpointStatus.EXACT


def test_selector_uses_setpoints_sent_ahead_before_counting_the_stream_lost() -> None:
    selector = SetpointSelector(timeout_samples=3)
    for sample in range(100):  # a lookahead batch, then the trajectory dies
        selector.offer(setpoint(sample, sample * 1e-3))
    statuses = [selector.select(seq).status for seq in range(105)]
    assert statuses[:100] == [SetpointStatus.EXACT] * 100  # the path sent ahead is followed
    assert statuses[100:] == [SetpointStatus.STALE] * 3 + [SetpointStatus.MISSING] * 2
    selector.offer(setpoint(50, 0.0))  # far behind the served sample: a replay
    assert selector.out_of_order == 1 and not selector.has(50)


def test_selector_matches_out_of_order_arrivals() -> None:
    selector = SetpointSelector(timeout_samples=10)
    selector.offer(setpoint(11, 0.011))
    selector.offer(setpoint(10, 0.010))
    choice = selector.select(10)
    assert choice.status is SetpointStatus.EXACT and choice.setpoint.position_m == 0.010


# -- drive sequencing -----------------------------------------------------------------------------------
def test_sequencer_words_follow_the_reported_state() -> None:
    seq = DriveSequencer()
    assert not seq.control_word(DriveState.SWITCH_ON_DISABLED) & ControlWord.SWITCH_ON
    assert seq.control_word(DriveState.READY_TO_SWITCH_ON) & ControlWord.SWITCH_ON
    assert not seq.control_word(DriveState.READY_TO_SWITCH_ON) & ControlWord.ENABLE_OPERATION
    assert seq.control_word(DriveState.READY_TO_OPERATE) == int(ControlWord.operate())
    assert seq.control_word(DriveState.OPERATION_ENABLED) == int(ControlWord.operate())
    # A fault is only acknowledged when asked, once.
    assert seq.control_word(DriveState.ERROR) == int(BASE_WORD)
    seq.acknowledge_fault()
    assert seq.control_word(DriveState.ERROR) & ControlWord.ERROR_ACKNOWLEDGE
    assert not seq.control_word(DriveState.SWITCH_ON_DISABLED) & ControlWord.ERROR_ACKNOWLEDGE
    assert seq.control_word(DriveState.ERROR) == int(BASE_WORD)
    seq.request_quick_stop()
    assert not seq.control_word(DriveState.OPERATION_ENABLED) & ControlWord.QUICK_STOP_N


def test_no_current_unless_operation_enabled_and_quick_stop_on_shutdown() -> None:
    controller = PositionController()
    for state in (DriveState.SWITCH_ON_DISABLED, DriveState.READY_TO_OPERATE, DriveState.ERROR):
        assert controller.step(feedback(0, 0, state)).demand_current_ma == 0
    command = controller.step(feedback(1, 0))
    assert command.seq == 1 and command.demand_current_ma == 0  # WAITING: holds where enabled (0)
    controller.offer_setpoint(setpoint(0, 0.01))
    assert controller.step(feedback(1, 0)).demand_current_ma > 0  # stale: the newest is held
    controller.offer_setpoint(setpoint(2, 0.01))
    assert controller.step(feedback(2, 0)).demand_current_ma > 0
    controller.shutdown()
    command = controller.step(feedback(3, 0))
    assert command.demand_current_ma == 0
    assert not command.control_word & ControlWord.QUICK_STOP_N
    assert not controller.stopped  # the drive still reports operation
    controller.step(feedback(4, 0, DriveState.QUICK_STOP))
    assert controller.stopped


def test_lost_trajectory_stream_quick_stops_until_acknowledged() -> None:
    config = ControllerConfig(setpoint_timeout_samples=5)
    controller = PositionController(config)
    controller.offer_setpoint(setpoint(0, 0.0))
    commands: list[DriveCommand] = [controller.step(feedback(k, 0)) for k in range(10)]
    assert all(c.control_word & ControlWord.QUICK_STOP_N for c in commands[:6])
    assert not commands[6].control_word & ControlWord.QUICK_STOP_N
    assert controller.trajectory_lost and controller.counters()["setpoints_stale"] == 5
    controller.offer_setpoint(setpoint(10, 0.0))
    assert not controller.step(feedback(10, 0)).control_word & ControlWord.QUICK_STOP_N  # latched
    controller.acknowledge_fault()
    controller.offer_setpoint(setpoint(11, 0.0))
    assert controller.step(feedback(11, 0)).control_word & ControlWord.QUICK_STOP_N


# -- step response on a model -----------------------------------------------------------------------------
def linear_reference(config: ControllerConfig, target_m: float, samples: int, model: MassModel) -> np.ndarray:
    """The same loop as one linear recursion (no frames, no rounding): x, last q, velocity estimate."""
    alpha = -math.expm1(-config.velocity_filter_cutoff_rad_s * TS)
    kq, kv = config.position_gain_1_s, config.velocity_gain_a_s_per_m
    x = np.zeros(3)
    q_prev, v_hat = None, 0.0
    out = np.empty(samples)
    for k in range(samples):
        q = round(x[0] / config.metres_per_count) * config.metres_per_count
        if q_prev is not None:
            v_hat += alpha * ((q - q_prev) / TS - v_hat)
        q_prev = q
        out[k] = q
        demand_a = round(1000.0 * kv * (kq * (target_m - q) - v_hat)) / 1000.0  # the wire carries mA
        x = model.ad @ x + model.bd * demand_a
    return out


def test_step_response_matches_linear_loop_and_static_gain() -> None:
    # The law's own step response: the whole step at once, no catch-up.
    config = ControllerConfig(metres_per_count=1e-9, catch_up_speed_m_s=math.inf)
    target = 0.002
    samples = 600  # 0.3 s, many closed-loop time constants
    got = run_step_objects(config, target, samples, MassModel())
    # The step object starts holding until its first set-point; here set-point 0 is there at once.
    np.testing.assert_allclose(got, linear_reference(config, target, samples, MassModel()), atol=1e-12)
    # Static gain of the P position loop against a spring: P / (k + P), P = Kf Kv Kq.
    stiffness = 17.0 * config.velocity_gain_a_s_per_m * config.position_gain_1_s
    # The wire's 1 mA resolution leaves a dead band of 1 mA / (Kv Kq) in the position error.
    dead_band_m = 1e-3 / (config.velocity_gain_a_s_per_m * config.position_gain_1_s)
    assert got[-1] == pytest.approx(target * stiffness / (500.0 + stiffness), abs=dead_band_m)
    # Well damped: no more than 5 % overshoot of the final value.
    assert got.max() <= 1.05 * got[-1]


def test_integral_term_removes_the_static_error() -> None:
    config = ControllerConfig(metres_per_count=1e-9, integral_enabled=True, integral_time_s=0.05)
    got = run_step_objects(config, 0.002, 4000, MassModel())
    assert got[-1] == pytest.approx(0.002, rel=1e-4)


def test_current_limit_holds_on_a_large_step() -> None:
    config = ControllerConfig(current_limit_ma=2000, catch_up_speed_m_s=math.inf)
    controller = PositionController(config)
    model = MassModel(stiffness=0.0)
    peak = 0
    for k in range(200):
        controller.offer_setpoint(setpoint(k, 0.05))
        command = controller.step(feedback(k, round(model.x[0] / 1e-6)))
        peak = max(peak, abs(command.demand_current_ma))
        model.advance(command.demand_current_ma * 1e-3)
    assert peak == 2000
    assert controller.counters()["saturated_samples"] > 0


def test_operation_entered_away_from_the_stream_closes_the_gap_at_the_catch_up_speed() -> None:
    """After an acknowledge the axis may sit centimetres from the trajectory (it coasted while the drive
    was off): the reference starts at the axis and closes the gap at catch_up_speed_m_s, no step."""
    config = ControllerConfig()
    controller = PositionController(config)
    model = MassModel(mass_kg=3.5, damping=105.0, stiffness=500.0)
    target_m = -0.02  # the stream's position; the axis is at 0
    step_m = config.catch_up_speed_m_s * TS
    references, positions, currents = [], [], []
    for k in range(2000):
        counts = round(model.x[0] / config.metres_per_count)
        controller.offer_setpoint(setpoint(k, target_m))
        command = controller.step(feedback(k, counts))
        model.advance(command.demand_current_ma * 1e-3)
        references.append(controller.last_reference_m)
        positions.append(counts * config.metres_per_count)
        currents.append(command.demand_current_ma)
    gap = np.asarray(references) - target_m
    closing = math.ceil(0.02 / step_m)  # 400 samples at 0.05 m/s, Ts = 500 us
    np.testing.assert_allclose(gap[: closing - 1], 0.02 - step_m * np.arange(1, closing), atol=1e-12)
    assert np.all(gap[closing:] == 0.0)  # on the stream from then on
    assert max(abs(c) for c in currents) < config.current_limit_ma  # never the current limit
    assert min(positions) > target_m - 0.001  # no overshoot past the stream's position
    # The same gap taken as one step: the current limit, and an overshoot several times larger.
    stepped = PositionController(config.replace(catch_up_speed_m_s=math.inf))
    model = MassModel(mass_kg=3.5, damping=105.0, stiffness=500.0)
    peak_ma, lowest_m = 0, 0.0
    for k in range(2000):
        counts = round(model.x[0] / config.metres_per_count)
        stepped.offer_setpoint(setpoint(k, target_m))
        command = stepped.step(feedback(k, counts))
        model.advance(command.demand_current_ma * 1e-3)
        peak_ma = max(peak_ma, abs(command.demand_current_ma))
        lowest_m = min(lowest_m, counts * config.metres_per_count)
    assert peak_ma == config.current_limit_ma
    assert target_m - lowest_m > 3 * max(0.0, target_m - min(positions))


def test_a_fault_restarts_the_catch_up_from_where_the_axis_then_is() -> None:
    config = ControllerConfig()
    controller = PositionController(config)
    for k in range(10):  # operating at the stream's position: nothing to close
        controller.offer_setpoint(setpoint(k, 0.01))
        controller.step(feedback(k, 10_000))
    assert controller.last_reference_m == 0.01 and controller.catch_up.gap_m == 0.0
    controller.offer_setpoint(setpoint(10, 0.01))
    controller.step(feedback(10, 40_000, DriveState.ERROR))  # faulted: the axis coasts to 40 mm
    for k in range(11, 14):
        controller.offer_setpoint(setpoint(k, 0.01))
        controller.step(feedback(k, 40_000, DriveState.OPERATION_ENABLED))
    step_m = config.catch_up_speed_m_s * TS
    assert controller.last_reference_m == pytest.approx(0.04 - 3 * step_m, abs=1e-12)


def test_catch_up_speed_is_validated() -> None:
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ConfigError, match="catch_up_speed_m_s"):
            ControllerConfig(catch_up_speed_m_s=bad)


def test_core_modules_do_not_import_zenoh() -> None:
    # The frequency-response measurement is an experiment now: its package loads the launcher, so
    # tests/test_layers.py checks that its own module imports no zenoh.
    code = (
        "import sys\n"
        "import services.controller.core, services.controller.settings\n"
        "import services.disturbance.core, services.disturbance.settings\n"
        "import services.drive.errors, services.drive.sequencer, services.drive.settings\n"
        "import services.drive.velocity\n"
        "assert 'zenoh' not in sys.modules, 'zenoh imported by a core module'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
