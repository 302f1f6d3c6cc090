"""The controller against the real emulated drive and bench: enabling, faults, quick stop, bandwidth.

The bandwidth figure is measured, not assumed: stepped sines through the in-process bench (controller +
drive A + axis + spring-damper load on drive B), and the measuring code itself is checked on a linear
system whose frequency response scipy computes independently.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from plant_emulator.config import EmulatorConfig
from plant_emulator.emulator import PlantEmulator
from protocols.frames import ControlWord, DriveState, ErrorCode, Setpoint
from protocols.keys import Axis
from services.controller.core import ControllerConfig, PositionController
from services.disturbance.core import DisturbanceService
from services.experiments.frequency_response import (
    EmulatedBenchLoop,
    FrequencyResponse,
    cutoff_frequency,
    harmonic_convergence,
    measure_frequency_response,
    single_bin_response,
)
from services.rc_trajectory.frequency_response import load_frequency_response

TS_NS = 500_000


class LinearLoop:
    """A known discrete system y = B(z)/A(z) r, stepped one sample at a time (direct form II)."""

    def __init__(self, b: np.ndarray, a: np.ndarray, period_s: float) -> None:
        self.b, self.a = np.asarray(b) / a[0], np.asarray(a) / a[0]
        self.state = np.zeros(max(len(a), len(b)) - 1)
        self.period_s = period_s

    def step(self, reference_m: float, reference_velocity_m_s: float) -> float:
        y, self.state = signal.lfilter(self.b, self.a, [reference_m], zi=self.state)
        return float(y[0])


def test_stepped_sine_matches_scipy_freqz_on_a_known_system() -> None:
    ts = TS_NS * 1e-9
    # A discretised 2nd-order low-pass (wn = 80 rad/s, zeta = 0.6) with one extra sample of delay.
    b, a = signal.cont2discrete(([80.0**2], [1.0, 2 * 0.6 * 80.0, 80.0**2]), ts, method="zoh")[:2]
    b = np.concatenate([[0.0], np.ravel(b)])
    a = np.concatenate([np.ravel(a), [0.0]])
    omegas = np.array([5.0, 30.0, 60.0, 80.0, 120.0, 300.0])
    loop = LinearLoop(b, a, ts)
    for _ in range(2000):
        loop.step(0.05, 0.0)
    measured = measure_frequency_response(loop, omegas, amplitude_m=0.005, offset_m=0.05)
    _, expected = signal.freqz(b, a, worN=omegas * ts)
    np.testing.assert_allclose(measured.response, expected, rtol=2e-3, atol=2e-4)


def test_cutoff_of_a_first_order_lag_is_its_corner() -> None:
    omega = np.geomspace(1.0, 1000.0, 400)
    response = 40.0 / (1j * omega + 40.0)
    assert cutoff_frequency(omega, response) == pytest.approx(40.0, rel=2e-3)
    assert cutoff_frequency(omega[:10], response[:10]) is None


def test_single_bin_recovers_gain_and_phase_of_a_pure_sine() -> None:
    ts = 1e-3
    k = np.arange(1000)  # 10 periods of 100 samples
    omega = 2 * math.pi / (100 * ts)
    u = np.sin(omega * k * ts)
    y = 0.5 * np.sin(omega * k * ts - 0.3) + 7.0
    assert single_bin_response(u, y, omega, ts) == pytest.approx(0.5 * np.exp(-0.3j), abs=1e-12)


def test_enabling_sequence_fault_acknowledge_and_quick_stop_on_the_real_drive() -> None:
    emulator = PlantEmulator(EmulatorConfig())
    controller = PositionController(ControllerConfig())
    disturbance = DisturbanceService()
    fb = emulator.step({}, t_ns=0)
    states: list[int] = []
    sample = 0

    def play(samples: int, silence_a: bool = False) -> None:
        nonlocal fb, sample
        for _ in range(samples):
            controller.offer_setpoint(
                Setpoint(sample=sample, position_m=0.0, velocity_m_s=0.0, cycle=0, rc_active=False)
            )
            cmd_a = controller.step(fb[Axis.A])
            cmd_b = disturbance.step(fb[Axis.B])
            sample += 1
            fb = emulator.step({Axis.A: [] if silence_a else [cmd_a], Axis.B: [cmd_b]}, t_ns=sample * TS_NS)
            states.append(fb[Axis.A].state)

    play(10)
    # One transition per reported state: the answer to feedback k is latched at the boundary of k+1 and
    # shows in feedback k+2, so each state is reported twice before the next.
    assert states[:6] == [
        DriveState.SWITCH_ON_DISABLED,
        DriveState.READY_TO_SWITCH_ON,
        DriveState.READY_TO_SWITCH_ON,
        DriveState.READY_TO_OPERATE,
        DriveState.READY_TO_OPERATE,
        DriveState.OPERATION_ENABLED,
    ]
    assert fb[Axis.B].state == DriveState.OPERATION_ENABLED
    # A silent controller trips the drive's watchdog; the fault stays latched until told to acknowledge.
    play(emulator.config.drive_a.watchdog_samples + 2, silence_a=True)
    assert fb[Axis.A].state == DriveState.ERROR
    assert fb[Axis.A].error_code == ErrorCode.COMMAND_WATCHDOG
    play(200)
    assert fb[Axis.A].state == DriveState.ERROR and controller.sequencer.acknowledges_sent == 0
    controller.acknowledge_fault()
    play(10)
    assert fb[Axis.A].state == DriveState.OPERATION_ENABLED
    assert controller.counters()["faults_seen"] == 1
    # Shutdown: both quick-stop, no current flows afterwards.
    controller.shutdown()
    disturbance.shutdown()
    play(5)
    assert controller.stopped and disturbance.stopped
    assert fb[Axis.A].state == DriveState.QUICK_STOP
    assert fb[Axis.A].demand_current_ma == 0 and fb[Axis.B].demand_current_ma == 0
    assert not controller.step(fb[Axis.A]).control_word & ControlWord.QUICK_STOP_N


def test_default_tuning_gives_the_papers_bandwidth() -> None:
    """Default controller on the default bench with the paper's load: omega_c ~ 63 rad/s (paper §4)."""
    loop = EmulatedBenchLoop()
    loop.enable(0.05)
    omegas = np.array([3.0, 20.0, 40.0, 50.0, 56.0, 60.0, 64.0, 68.0, 72.0, 80.0, 100.0])
    response = measure_frequency_response(loop, omegas, amplitude_m=0.005, offset_m=0.05)
    assert response.omega_c_rad_s is not None
    assert 55.0 <= response.omega_c_rad_s <= 72.0
    # A well-behaved controlled plant: low-pass, static gain near one, no resonant peak.
    gain = np.abs(response.response)
    assert 0.9 < gain[0] <= 1.0
    assert np.all(gain <= gain[0] * 1.01)
    counters = loop.emulator.counters
    assert counters["faults_a"] == 0 and counters["faults_b"] == 0


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_saved_response_is_what_the_trajectory_service_loads(tmp_path, suffix: str) -> None:
    omega = np.geomspace(1.0, 300.0, 30)
    measured = FrequencyResponse(omega, 63.0 / (1j * omega + 63.0), 63.0)
    path = tmp_path / f"g{suffix}"
    measured.save(path)
    omega_back, response_back = load_frequency_response(path)
    np.testing.assert_array_equal(omega_back, omega)
    np.testing.assert_allclose(response_back, measured.response, rtol=1e-15)
    assert FrequencyResponse.load(path).omega_c_rad_s == pytest.approx(63.0, rel=5e-3)


def test_harmonic_convergence_closed_forms() -> None:
    omega = np.linspace(0.0, 2000.0, 20001)
    # An ideal plant: Kp = 1 cancels every harmonic in one cycle; a static gain g leaves |1 - g|.
    np.testing.assert_allclose(
        harmonic_convergence(omega, np.ones_like(omega, dtype=complex), 0.25), 0.0, atol=1e-12
    )
    np.testing.assert_allclose(
        harmonic_convergence(omega, np.full(omega.shape, 0.8 + 0j), 0.25), 0.2, atol=1e-12
    )
    # A pure delay of one knot T shifts the knot samples by one: G_eff = exp(-j theta), so 2 |sin(theta/2)|.
    knot = 0.05
    delay = np.exp(-1j * omega * knot)
    theta = 2 * np.pi * np.arange(20) / 20
    got = harmonic_convergence(omega, delay, knot, aliases=3)
    np.testing.assert_allclose(got, 2 * np.abs(np.sin(theta / 2)), atol=2e-3)
