"""Live changes of the RC-trajectory step object: each at its period boundary, never half a cycle."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.interpolate import BSpline

from protocols.frames import CycleFrame, Frame, KnotFrame, Setpoint
from services.rc_trajectory.streamer import TrajectoryStreamer
from tests.test_streamer import VIA, config, delay_gain, of_type

N = 20  # samples per knot (config(): 0.01 s / 0.5 ms)
n = len(VIA)
PERIOD = n * N


def exact_control_points(via: np.ndarray, degree: int = 3) -> np.ndarray:
    """p* from an exact linear solve, with the basis values from scipy's BSpline (independent of the code).

    Control point k starts at knot k, so the uniform basis of degree p is B0(t - k) with B0 supported on
    [0, p + 1]; via-point i is reached at knot i + m (m = (p + 1) / 2): q_i = sum_k B0(i + m - k) p_k,
    indices modulo n (a periodic spline).
    """
    size = len(via)
    m = (degree + 1) // 2
    cardinal = BSpline.basis_element(np.arange(degree + 2, dtype=float), extrapolate=False)
    matrix = np.zeros((size, size))
    for i in range(size):
        for offset in range(1, degree + 1):  # B0 is zero at 0 and p + 1
            matrix[i, (i + m - offset) % size] += float(cardinal(float(offset)))
    return np.linalg.solve(matrix, via)


class Loop:
    """The closed loop of tests/test_streamer.run, kept open between calls so changes can be scheduled."""

    def __init__(self, streamer: TrajectoryStreamer) -> None:
        self.streamer = streamer
        self.setpoints: list[float] = []
        self.pending: dict[int, float] = {}
        self.k = 0
        self.frames: list[Frame] = []
        self.all_setpoints: dict[int, float] = {}

    def run(self, samples: int) -> list[Frame]:
        out_all: list[Frame] = []
        for _ in range(samples):
            k = self.k
            if k in self.pending:
                self.setpoints.append(self.pending.pop(k))
            y = delay_gain(self.setpoints)
            out = self.streamer.step(y, k)
            for frame in out:
                if isinstance(frame, Setpoint):
                    self.all_setpoints[frame.sample] = frame.position_m
                    if frame.sample == k:
                        self.setpoints.append(frame.position_m)
                    else:
                        self.pending[frame.sample] = frame.position_m
            out_all.extend(out)
            self.k += 1
        self.frames.extend(out_all)
        return out_all

    def run_to_cycle_end(self, cycle: int) -> None:
        """Run until the CycleFrame of ``cycle`` came out."""
        while not any(isinstance(f, CycleFrame) and f.cycle == cycle for f in self.frames):
            self.run(N)

    def cycle_error(self, cycle: int) -> float:
        return next(f.via_error_max_m for f in self.frames if isinstance(f, CycleFrame) and f.cycle == cycle)

    def knots(self, cycle: int) -> list[KnotFrame]:
        return [f for f in of_type(self.frames, KnotFrame) if f.cycle == cycle]


@pytest.mark.parametrize("lookahead", [0, 100])
def test_rc_on_and_off_take_effect_at_the_next_period_boundary(lookahead: int) -> None:
    loop = Loop(TrajectoryStreamer(config(rc_start_cycle=None, lookahead_samples=lookahead)))
    loop.run_to_cycle_end(1)
    no_rc_error = loop.cycle_error(1)
    on_at = loop.streamer.schedule("rc", True)
    assert on_at == loop.streamer.next_boundary_cycle()
    loop.run_to_cycle_end(on_at + 6)
    # No update from a measurement before the boundary cycle, every one from it on (once u >= 0).
    assert all(k.updated_index == -1 and not k.rc_active for c in range(on_at) for k in loop.knots(c))
    assert all(k.rc_active and k.updated_index >= 0 for c in range(on_at, on_at + 6) for k in loop.knots(c))
    learned_error = loop.cycle_error(on_at + 6)
    assert learned_error < 0.2 * no_rc_error, (learned_error, no_rc_error)

    off_at = loop.streamer.schedule("rc", False)
    loop.run_to_cycle_end(off_at + 3)
    assert all(
        k.updated_index == -1 and not k.rc_active for c in range(off_at, off_at + 3) for k in loop.knots(c)
    )
    # Off takes the learned correction away: back to p*, the error back to its no-RC level.
    np.testing.assert_allclose(loop.streamer.control_points, loop.streamer.ideal_control_points)
    assert loop.cycle_error(off_at + 2) == pytest.approx(no_rc_error, rel=1e-6)


@pytest.mark.parametrize(
    ("command", "value"),
    [("reset", None), ("rc", False), ("gain", 0.3), ("via_points", (np.asarray(VIA) * 0.8 + 0.01).tolist())],
)
def test_a_cycle_is_never_half_old_half_new(command: str, value: object) -> None:
    """Scheduled mid-cycle, a change leaves every via-point of the cycles before its boundary exactly as a
    twin loop that never got it has them, and every set-point before its cut; from the boundary on the
    via-points follow the new rule."""
    make = lambda: TrajectoryStreamer(config(rc_start_cycle=1, lookahead_samples=100))  # noqa: E731
    loop, twin = Loop(make()), Loop(make())
    loop.run_to_cycle_end(4)
    loop.run(PERIOD // 3)  # mid-cycle
    twin.run(loop.k)
    at = loop.streamer.schedule(command, value)
    loop.run(3 * PERIOD)
    twin.run(3 * PERIOD)
    measured = lambda knots: [(k.sample, k.target_m, k.measured_m, k.error_m) for k in knots]  # noqa: E731
    for cycle in range(at):
        assert measured(loop.knots(cycle)) == measured(twin.knots(cycle)), cycle
    # Cycle at - 1's updates still due when the generator passed the cut are dropped (they would change
    # control points of the new rule's cycle), the earlier ones are kept; before it, nothing differs.
    for cycle in range(at - 1):
        assert loop.knots(cycle) == twin.knots(cycle), cycle
    kept = [a == b for a, b in zip(loop.knots(at - 1), twin.knots(at - 1), strict=True)]
    if command in ("reset", "rc", "via_points"):
        assert kept[0] and not kept[-1] and kept == sorted(kept, reverse=True)
    else:
        assert all(kept)
    m = 2
    cut_sample = (at * n + m - 1) * N  # the generator's step that first pushes a new control point
    for sample in range(cut_sample + 1):
        assert loop.all_setpoints[sample] == twin.all_setpoints[sample], sample
    assert loop.knots(at + 1) != twin.knots(at + 1)
    assert loop.streamer.boundary_sample(at) == (at * n + m) * N
    assert loop.knots(at)[0].sample == loop.streamer.boundary_sample(at)


def test_reset_brings_the_control_points_back_to_p_star_and_rc_learns_again() -> None:
    loop = Loop(TrajectoryStreamer(config(rc_start_cycle=1, lookahead_samples=0)))
    loop.run_to_cycle_end(6)
    reset_at = loop.streamer.schedule("reset")
    # Run to just past the generator's boundary: p* again, before any update of the new cycle.
    while loop.streamer.next_boundary_cycle() <= reset_at:
        loop.run(1)
    np.testing.assert_allclose(
        loop.streamer.control_points, exact_control_points(np.asarray(VIA)), atol=1e-12
    )
    loop.run_to_cycle_end(reset_at + 6)
    assert loop.cycle_error(reset_at + 6) < 0.2 * loop.cycle_error(reset_at)


def test_gain_changes_from_its_boundary_cycle() -> None:
    loop = Loop(TrajectoryStreamer(config(rc_start_cycle=1, lookahead_samples=0)))
    loop.run_to_cycle_end(2)
    at = loop.streamer.schedule("gain", 0.25)
    loop.run_to_cycle_end(at + 1)
    assert loop.streamer.gain == 0.25
    # The reference: the same loop with the updater's gain set by hand just before cycle `at`'s first
    # via-point is fed. Every knot update from cycle `at` on must be the same, and cycle at - 1's too.
    twin = Loop(TrajectoryStreamer(config(rc_start_cycle=1, lookahead_samples=0)))
    while twin.streamer._updater.measurements < at * n:
        twin.run(1)
    twin.streamer._updater.set_gain(0.25)
    twin.run_to_cycle_end(at + 1)
    for cycle in (at - 1, at, at + 1):
        ours = [(k.updated_index, k.control_point_after_m) for k in loop.knots(cycle)]
        assert ours == [(k.updated_index, k.control_point_after_m) for k in twin.knots(cycle)], cycle
    # ... and differ from a loop that kept Kp = 1.
    kept = Loop(TrajectoryStreamer(config(rc_start_cycle=1, lookahead_samples=0)))
    kept.run_to_cycle_end(at + 1)
    assert [k.control_point_after_m for k in kept.knots(at)] != [
        k.control_point_after_m for k in loop.knots(at)
    ]


def test_new_via_points_take_effect_at_the_boundary_with_their_exact_p_star() -> None:
    loop = Loop(TrajectoryStreamer(config(rc_start_cycle=None, lookahead_samples=100)))
    loop.run_to_cycle_end(1)
    new_via = np.asarray(VIA) * 0.5 + 0.02
    at = loop.streamer.schedule("via_points", new_via.tolist())
    loop.run_to_cycle_end(at + 1)
    np.testing.assert_allclose(loop.streamer.via_points, new_via)
    np.testing.assert_allclose(loop.streamer.control_points, exact_control_points(new_via), atol=1e-12)
    assert [k.target_m for k in loop.knots(at - 1)] == pytest.approx(list(VIA))
    assert [k.target_m for k in loop.knots(at)] == pytest.approx(new_via.tolist())
    assert loop.streamer.config.via_points_m == pytest.approx(tuple(new_via.tolist()))


@pytest.mark.parametrize(
    ("command", "value", "match"),
    [
        ("gain", -1.0, "gain"),
        ("gain", float("nan"), "gain"),
        ("via_points", [0.01, 0.02], "n = 20"),
        ("via_points", [float("nan")] * 20, "finite"),
        ("rc", "yes", "True or False"),
        ("warp", None, "unknown change"),
    ],
)
def test_a_bad_change_is_refused_and_changes_nothing(command: str, value: object, match: str) -> None:
    loop = Loop(TrajectoryStreamer(config(rc_start_cycle=1)))
    loop.run(PERIOD)
    before = (loop.streamer.gain, loop.streamer.control_points.copy(), loop.streamer.pending_changes)
    with pytest.raises(ValueError, match=match):
        loop.streamer.schedule(command, value)
    assert loop.streamer.gain == before[0] and loop.streamer.pending_changes == before[2] == []
    np.testing.assert_array_equal(loop.streamer.control_points, before[1])


def test_rc_on_after_divergence_needs_a_reset() -> None:
    streamer = TrajectoryStreamer(dataclasses.replace(config(rc_start_cycle=1), divergence_bound_m=1e-9))
    loop = Loop(streamer)
    streamer._go_unstable("test divergence")
    with pytest.raises(ValueError, match="send reset first"):
        streamer.schedule("rc", True)
    at = streamer.schedule("reset")
    loop.run_to_cycle_end(at)
    assert streamer.unstable_reason == ""
