"""The repetitive updater of eq. (8) closed around simple discrete plants, and the eq. (9) test."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from scipy.signal import lfilter

from services.rc_trajectory.bspline import BSplineFilter, fir_approximation_error
from services.rc_trajectory.repetitive import (
    RepetitiveUpdater,
    frequency_response,
    stability_from_response,
    stability_from_transfer_function,
)

N_VIA = 20
SAMPLES_PER_KNOT = 20
TS_S = 5e-4
KNOT_SPAN_S = SAMPLES_PER_KNOT * TS_S
VIA = (
    0.05
    + 0.03 * np.sin(2 * np.pi * np.arange(N_VIA) / N_VIA)
    + 0.005 * np.random.default_rng(3).standard_normal(N_VIA)
)

# Plants G(z) = B(z^-1) / A(z^-1) acting on the set-point at Ts.
DELAY_GAIN = ([0.0, 0.0, 0.8], [1.0])  # 0.8 z^-2
LOW_PASS = ([0.0, 1 - math.exp(-0.5)], [1.0, -math.exp(-0.5)])  # first order, time constant 2 Ts
TOO_MUCH_GAIN = ([3.0], [1.0])  # |Kp G_wc - 1| = 2


def run_loop(
    plant: tuple[Sequence[float], Sequence[float]],
    updater: RepetitiveUpdater,
    cycles: int,
    degree: int = 3,
) -> RepetitiveUpdater:
    """Generator -> plant -> measurement at each via-point instant (c n + i + m) N -> updater."""
    b, a = plant
    gen = BSplineFilter(degree, SAMPLES_PER_KNOT)
    state = np.zeros(max(len(a), len(b)) - 1)
    _, state = lfilter(b, a, [gen.step()], zi=state)
    m = gen.knot_delay
    for knot in range(cycles * updater.n + m):
        block = gen.knot(updater.control_point(knot))  # samples knot*N + 1 .. (knot + 1)*N
        measured, state = lfilter(b, a, block, zi=state)
        if knot + 1 >= m:
            updater.feed(float(measured[-1]))  # sample (knot + 1) N is via-point knot + 1 - m
    return updater


def via_errors(updater: RepetitiveUpdater) -> np.ndarray:
    return np.array([s.via_error_max_m for s in updater.cycle_history])


@pytest.mark.parametrize("plant", [DELAY_GAIN, LOW_PASS], ids=["delay_gain", "low_pass"])
def test_error_falls_100x_within_10_cycles(plant: tuple[list[float], list[float]]) -> None:
    start = 3
    errors = via_errors(
        run_loop(plant, RepetitiveUpdater(VIA, 3, 4, 1.0, start_cycle=start), cycles=start + 11)
    )
    assert errors[start - 1] > 1e-3  # the plant alone misses the via-points by millimetres
    assert errors[start + 9] < errors[start - 1] / 100
    assert stability_from_transfer_function(*plant, TS_S, KNOT_SPAN_S).stable


def test_lower_gain_converges_slower_to_the_same_control_points() -> None:
    start = 2
    fast = run_loop(DELAY_GAIN, RepetitiveUpdater(VIA, 3, 4, 1.0, start_cycle=start), cycles=70)
    slow = run_loop(DELAY_GAIN, RepetitiveUpdater(VIA, 3, 4, 0.5, start_cycle=start), cycles=70)
    e_fast, e_slow = via_errors(fast), via_errors(slow)
    for c in range(start + 1, start + 8):
        assert e_slow[c] > 2 * e_fast[c]
    assert e_slow[-1] < 1e-10 and e_fast[-1] < 1e-10
    np.testing.assert_allclose(slow.control_points, fast.control_points, atol=1e-10)
    # The learned control points are not the ideal ones: they pre-compensate the plant's gain and delay.
    assert np.max(np.abs(fast.control_points - fast.ideal_control_points)) > 1e-3


def test_plant_violating_eq9_diverges() -> None:
    report = stability_from_transfer_function(*TOO_MUCH_GAIN, TS_S, KNOT_SPAN_S)
    assert not report.stable and report.margin == pytest.approx(2.0)
    errors = via_errors(run_loop(TOO_MUCH_GAIN, RepetitiveUpdater(VIA, 3, 4, 1.0, start_cycle=2), cycles=12))
    assert errors[-1] > 100 * errors[1]
    assert np.all(np.diff(errors[3:]) > 0)


def test_ideal_plant_contracts_by_the_fir_error_per_cycle() -> None:
    # G = 1: each active cycle multiplies the via-point error by at most ||A_p H_r - I|| (plus wrap effects).
    r = 6
    updater = run_loop(([1.0], [1.0]), RepetitiveUpdater(VIA, 3, r, 1.0, start_cycle=2), cycles=5)
    errors = via_errors(updater)
    bound = fir_approximation_error(3, r).via_point_error
    assert errors[4] <= 3 * bound * errors[3] + 1e-15


@pytest.mark.parametrize("degree", [3, 5])
def test_quintic_loop_converges_too(degree: int) -> None:
    updater = run_loop(
        LOW_PASS, RepetitiveUpdater(VIA, degree, 4, 1.0, start_cycle=2), cycles=14, degree=degree
    )
    errors = via_errors(updater)
    assert errors[12] < errors[1] / 100


def test_switching_on_off_and_reset() -> None:
    off = run_loop(DELAY_GAIN, RepetitiveUpdater(VIA, 3, 4, start_cycle=None), cycles=4)
    assert np.array_equal(off.control_points, off.ideal_control_points)
    assert not any(s.rc_active for s in off.cycle_history)

    updater = RepetitiveUpdater(VIA, 3, 4, start_cycle=None)
    updater.switch_on(3)
    updater.switch_off(6)
    assert [updater.is_active(c) for c in range(8)] == [False] * 3 + [True] * 3 + [False] * 2
    run_loop(DELAY_GAIN, updater, cycles=6)
    frozen = updater.control_points
    history = updater.cycle_history
    assert [s.rc_active for s in history] == [False] * 3 + [True] * 3
    assert history[5].via_error_max_m < history[2].via_error_max_m / 10
    # Off from cycle 6: feeding more via-points changes nothing.
    for _ in range(N_VIA):
        assert updater.feed(0.0).updated_index == -1
    assert np.array_equal(updater.control_points, frozen)
    updater.reset()
    assert updater.measurements == 0 and updater.cycle_history == []
    assert np.array_equal(updater.control_points, updater.ideal_control_points)


def test_update_lands_r_knots_after_its_via_point() -> None:
    r = 4
    updater = RepetitiveUpdater(VIA, 3, r, start_cycle=0)
    updates = [updater.feed(v + 1e-3) for v in VIA]
    assert [u.updated_index for u in updates[:r]] == [-1] * r
    assert [u.updated_index for u in updates[r:]] == list(range(N_VIA - r))
    assert all(u.error_m == pytest.approx(-1e-3) for u in updates)
    stats = updates[-1].cycle_stats
    assert stats is not None and stats.via_error_max_m == pytest.approx(1e-3)
    assert stats.via_error_rms_m == pytest.approx(1e-3)


def test_state_dict_round_trip_resumes_identically() -> None:
    rng = np.random.default_rng(5)
    measured = VIA[np.arange(95) % N_VIA] + rng.normal(0, 1e-3, 95)
    reference = RepetitiveUpdater(VIA, 5, 6, 0.7, start_cycle=1)
    for value in measured:
        reference.feed(value)
    first = RepetitiveUpdater(VIA, 5, 6, 0.7, start_cycle=1)
    for value in measured[:47]:
        first.feed(value)
    resumed = RepetitiveUpdater(VIA, 5, 6, 0.7, start_cycle=1)
    resumed.load_state_dict(first.state_dict())
    for value in measured[47:]:
        resumed.feed(value)
    assert np.array_equal(resumed.control_points, reference.control_points)
    with pytest.raises(ValueError, match="degree"):
        RepetitiveUpdater(VIA, 3, 6).load_state_dict(first.state_dict())


def test_construction_checks_the_loop_delays_fit_one_period() -> None:
    RepetitiveUpdater(np.arange(8.0), 5, 5)  # r + m = 5 + 3 = 8 = n: just fits
    with pytest.raises(ValueError, match=r"r \+ m = 6 \+ 3 = 9 exceeds n = 8"):
        RepetitiveUpdater(np.arange(8.0), 5, 6)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"via_points": [0.0, math.nan, 1.0, 2.0, 3.0, 4.0]}, "via_points"),
        ({"via_points": [0.0]}, "via_points"),
        ({"via_points": []}, "via_points"),
        ({"degree": 0}, "degree"),
        ({"degree": 4}, "degree"),
        ({"r": -1}, "r"),
        ({"gain": 0.0}, "gain"),
        ({"gain": math.inf}, "gain"),
        ({"start_cycle": -2}, "start_cycle"),
    ],
)
def test_bad_input_names_the_parameter(kwargs: dict[str, object], name: str) -> None:
    arguments: dict[str, object] = {"via_points": VIA, "degree": 3, "r": 2, "gain": 1.0} | kwargs
    with pytest.raises(ValueError, match=name):
        RepetitiveUpdater(**arguments)  # type: ignore[arg-type]
    updater = RepetitiveUpdater(VIA, 3, 2)
    with pytest.raises(ValueError, match="measured_m"):
        updater.feed(math.nan)


# --- eq. (9) --------------------------------------------------------------------------------------------


def test_eq9_pure_gain_and_pure_delay_closed_forms() -> None:
    omega0 = 2 * math.pi / KNOT_SPAN_S
    for gain in (0.5, 1.0, 1.9, 2.1):
        report = stability_from_transfer_function([gain], [1.0], TS_S, KNOT_SPAN_S)
        assert report.margin == pytest.approx(abs(gain - 1.0), abs=1e-12)
        assert report.stable == (abs(gain - 1.0) < 1)
    for delay in (1, 3, 5):
        report = stability_from_transfer_function(
            [0.0] * delay + [1.0], [1.0], TS_S, KNOT_SPAN_S, points=5001
        )
        phase = omega0 * delay * TS_S
        assert report.phase_min_rad == pytest.approx(-phase, rel=1e-9)
        assert report.margin == pytest.approx(2 * math.sin(phase / 2), rel=1e-9)
    # Kp scales G_wc.
    assert stability_from_transfer_function(
        [3.0], [1.0], TS_S, KNOT_SPAN_S, gain=0.5
    ).margin == pytest.approx(0.5)


def test_eq9_from_samples_matches_the_transfer_function_and_interpolates_omega0() -> None:
    omega0 = 2 * math.pi / KNOT_SPAN_S
    omega = np.linspace(0.0, 3 * omega0, 3001)
    # Drop any sample at omega0 itself, so the band edge must be interpolated.
    omega = omega[np.abs(omega - omega0) > 1e-6]
    response = frequency_response(*LOW_PASS, omega, TS_S)
    from_samples = stability_from_response(omega, response, KNOT_SPAN_S)
    from_tf = stability_from_transfer_function(*LOW_PASS, TS_S, KNOT_SPAN_S, points=20001)
    assert from_samples.margin == pytest.approx(from_tf.margin, rel=1e-4)
    assert from_samples.gain_max == pytest.approx(1.0)  # low-pass: max gain at DC
    assert from_samples.omega0_rad_s == pytest.approx(omega0)


def test_eq9_phase_is_unwrapped_for_long_delays() -> None:
    # A 30-sample delay turns the phase through more than 2 pi below omega0 at T = 0.05 s.
    report = stability_from_transfer_function([0.0] * 30 + [1.0], [1.0], TS_S, 0.01, points=4001)
    assert report.phase_min_rad == pytest.approx(-2 * math.pi / 0.01 * 30 * TS_S, rel=1e-9)
    assert not report.stable


def test_eq9_bad_input() -> None:
    omega = np.linspace(0, 100.0, 11)
    with pytest.raises(ValueError, match="omega_rad_s must reach omega0"):
        stability_from_response(omega, np.ones(11), KNOT_SPAN_S)
    with pytest.raises(ValueError, match="response"):
        stability_from_response(omega, np.ones(10), 0.05)
    with pytest.raises(ValueError, match="knot_span_s"):
        stability_from_response(omega, np.ones(11), 0.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        stability_from_response(omega[::-1], np.ones(11), 0.1)
    with pytest.raises(ValueError, match="denominator"):
        frequency_response([1.0], [0.0], omega, TS_S)
