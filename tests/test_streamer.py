"""The RC-trajectory step object: set-points vs generate(), closed loops with in-process plants."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocols.frames import CycleFrame, Frame, HealthStatus, KnotFrame, Setpoint
from services.rc_trajectory.bspline import generate, periodic_control_points
from services.rc_trajectory.frequency_response import load_frequency_response, save_frequency_response
from services.rc_trajectory.repetitive import frequency_response
from services.rc_trajectory.streamer import StreamerConfig, TrajectoryStreamer, default_via_points

TS_S = 5e-4
KNOT_SPAN_S = 0.01  # N = 20 samples per knot keeps the loops fast
VIA = default_via_points(20)


def config(**overrides: object) -> StreamerConfig:
    values: dict[str, object] = {
        "via_points_m": VIA,
        "degree": 3,
        "knot_span_s": KNOT_SPAN_S,
        "ts_s": TS_S,
        "r": 4,
        "rc_start_cycle": 3,
    } | overrides
    return StreamerConfig(**values)  # type: ignore[arg-type]


Plant = Callable[[list[float]], float]


def delay_gain(setpoints: list[float]) -> float:
    """y_k = 0.9 sp_{k-2} (a pure delay and gain)."""
    return 0.9 * setpoints[-3] if len(setpoints) >= 3 else 0.0


class LowPass:
    """y_k = a y_{k-1} + (1 - a) sp_{k-1}, time constant 3 Ts."""

    def __init__(self) -> None:
        self.a = math.exp(-1 / 3)
        self.y = 0.0

    def __call__(self, setpoints: list[float]) -> float:
        if len(setpoints) >= 2:
            self.y = self.a * self.y + (1 - self.a) * setpoints[-2]
        return self.y


def run(streamer: TrajectoryStreamer, plant: Plant, samples: int, first_seq: int = 0) -> list[Frame]:
    """Close the loop: the set-point of sample k is known before feedback k, the plant answers with y_k."""
    setpoints: list[float] = []
    frames: list[Frame] = []
    pending: dict[int, float] = {}
    for k in range(first_seq, first_seq + samples):
        if k in pending:
            setpoints.append(pending.pop(k))
        y = plant(setpoints)
        out = streamer.step(y, k)
        for frame in out:
            if isinstance(frame, Setpoint):
                if frame.sample == k:  # the first call also gives sample k itself
                    setpoints.append(frame.position_m)
                else:
                    pending[frame.sample] = frame.position_m
        frames.extend(out)
    return frames


def of_type(frames: list[Frame], kind: type) -> list[Any]:
    return [f for f in frames if isinstance(f, kind)]


def used_control_points(frames: list[Frame], ideal: np.ndarray, n_per: int) -> np.ndarray:
    """Replay the knot frames: the control point pushed for knot j is the value it had at sample jN + 1."""
    current = ideal.copy()
    used: list[float] = []
    for frame in frames:
        if isinstance(frame, KnotFrame) and frame.updated_index >= 0:
            current[frame.updated_index] = frame.control_point_after_m
        elif isinstance(frame, Setpoint) and frame.sample % n_per == 1 % n_per and frame.sample >= 1:
            used.append(current[(frame.sample - 1) // n_per % current.size])
    return np.array(used)


def setpoint_positions(frames: list[Frame]) -> np.ndarray:
    setpoints = of_type(frames, Setpoint)
    assert [s.sample for s in setpoints] == list(range(len(setpoints)))
    return np.array([s.position_m for s in setpoints])


def test_setpoints_are_generate_of_the_ideal_control_points_with_rc_off() -> None:
    streamer = TrajectoryStreamer(config(rc_start_cycle=None))
    frames = run(streamer, delay_gain, 3 * 400)
    positions = setpoint_positions(frames)
    expected = generate(np.tile(periodic_control_points(VIA, 3), 4), 3, 20)[: positions.size]
    assert np.array_equal(positions, expected)
    assert not any(s.rc_active for s in of_type(frames, Setpoint))


def test_setpoints_are_generate_of_the_control_points_it_used_with_rc_on() -> None:
    streamer = TrajectoryStreamer(config(rc_start_cycle=1))
    frames = run(streamer, LowPass(), 6 * 400)
    positions = setpoint_positions(frames)
    used = used_control_points(frames, periodic_control_points(VIA, 3), 20)
    assert not np.array_equal(used[: 5 * 20], np.tile(periodic_control_points(VIA, 3), 5))  # RC changed them
    expected = generate(used, 3, 20)
    assert positions.size == expected.size + 1  # the last set-point is the first of a knot not yet pushed
    assert np.array_equal(positions[:-1], expected)


def test_initial_position_is_where_the_trajectory_starts() -> None:
    start = 0.042
    streamer = TrajectoryStreamer(config(rc_start_cycle=None, initial_position_m=None))
    frames = run(streamer, lambda sp: start, 2 * 400)
    positions = setpoint_positions(frames)
    padded = np.concatenate([np.full(4, start), np.tile(periodic_control_points(VIA, 3), 3)])
    assert positions[0] == pytest.approx(start, abs=1e-15)
    assert np.array_equal(positions, generate(padded, 3, 20)[4 * 20 : 4 * 20 + positions.size])


@pytest.mark.parametrize("plant_factory", [lambda: delay_gain, LowPass], ids=["delay_gain", "low_pass"])
def test_closed_loop_converges_with_rc_on(plant_factory: Callable[[], Plant]) -> None:
    streamer = TrajectoryStreamer(config(rc_start_cycle=3))
    frames = run(streamer, plant_factory(), 16 * 400)
    cycles = of_type(frames, CycleFrame)
    assert [c.cycle for c in cycles] == list(range(len(cycles)))
    errors = [c.via_error_max_m for c in cycles]
    assert errors[2] > 1e-3
    assert errors[13] < errors[2] / 100
    assert all(c.stable and c.reason == "" for c in cycles)
    assert [c.rc_active for c in cycles[:5]] == [False, False, False, True, True]
    assert all(math.isfinite(c.intersample_error_max_m) and c.intersample_error_max_m > 0 for c in cycles)
    # Via-point instants: via-point i of cycle c is measured at sample (c n + i + m) N.
    knots = of_type(frames, KnotFrame)
    assert all(k.sample == (k.cycle * 20 + k.knot + 2) * 20 for k in knots)
    assert streamer.status is HealthStatus.RUNNING


def test_divergence_is_reported_and_the_control_points_revert() -> None:
    streamer = TrajectoryStreamer(config(rc_start_cycle=2, divergence_bound_m=0.002))
    # G = 3: |Kp G_wc - 1| = 2 violates eq. (9).
    frames = run(streamer, lambda sp: 3.0 * sp[-1] if sp else 0.0, 14 * 400)
    cycles = of_type(frames, CycleFrame)
    unstable = [c for c in cycles if not c.stable]
    assert unstable, "divergence not detected"
    assert "grew over 3 consecutive cycles" in unstable[0].reason
    assert all(not c.stable for c in cycles[cycles.index(unstable[0]) :])
    assert streamer.status is HealthStatus.UNSTABLE
    assert np.array_equal(streamer.control_points, streamer.ideal_control_points)
    last_knots = of_type(frames, KnotFrame)[-40:]
    assert all(k.updated_index == -1 and not k.rc_active for k in last_knots)
    assert not of_type(frames, Setpoint)[-1].rc_active


def test_a_drive_fault_stops_the_update() -> None:
    streamer = TrajectoryStreamer(config(rc_start_cycle=1, on_divergence="freeze"))
    run(streamer, delay_gain, 3 * 400)
    learned = streamer.control_points
    streamer.report_fault("position lag")
    frames = run_more(streamer, delay_gain, 3 * 400, 2 * 400)
    assert np.array_equal(streamer.control_points, learned)  # frozen, not reverted
    cycles = of_type(frames, CycleFrame)
    assert cycles and all(not c.stable and c.reason == "drive fault: position lag" for c in cycles)


def run_more(streamer: TrajectoryStreamer, plant: Plant, first_seq: int, samples: int) -> list[Frame]:
    frames: list[Frame] = []
    for k in range(first_seq, first_seq + samples):
        frames.extend(streamer.step(0.05, k))
    return frames


def test_state_dict_resumes_identically_after_a_restart() -> None:
    reference = run(TrajectoryStreamer(config(rc_start_cycle=1)), delay_gain, 5 * 400)
    first = TrajectoryStreamer(config(rc_start_cycle=1))
    plant_inputs: list[float] = []

    def plant(sp: list[float]) -> float:
        plant_inputs[:] = sp
        return delay_gain(sp)

    head = run(first, plant, 1234)
    saved = json.loads(json.dumps(first.state_dict()))
    resumed = TrajectoryStreamer(config(rc_start_cycle=1))
    resumed.load_state_dict(saved)
    setpoints = list(plant_inputs)
    tail: list[Frame] = []
    pending = {f.sample: f.position_m for f in head if isinstance(f, Setpoint) and f.sample == 1234}
    for k in range(1234, 5 * 400):
        if k in pending:
            setpoints.append(pending.pop(k))
        out = resumed.step(delay_gain(setpoints), k)
        pending.update({f.sample: f.position_m for f in out if isinstance(f, Setpoint)})
        tail.extend(out)
    assert head + tail == reference
    with pytest.raises(ValueError, match="degree"):
        TrajectoryStreamer(config(degree=5)).load_state_dict(saved)


def test_lost_and_duplicate_feedback() -> None:
    reference = run(TrajectoryStreamer(config(rc_start_cycle=None)), lambda sp: 0.05, 900)
    streamer = TrajectoryStreamer(config(rc_start_cycle=None))
    frames: list[Frame] = []
    for k in [*range(0, 95), *range(100, 900)]:  # 95..99 lost; via-point instant 2*20*... covered below
        frames.extend(streamer.step(0.05, k))
    assert streamer.step(0.05, 500) == []  # an old seq is ignored
    repeat = streamer.step(0.05, 899)  # the last one again: same set-point, nothing else
    assert repeat == [f for f in frames if isinstance(f, Setpoint) and f.sample == 900]
    assert streamer.counters["lost_feedback"] == 5
    assert streamer.counters["duplicate_feedback"] == 2
    by_sample = {f.sample: f.position_m for f in of_type(frames, Setpoint)}
    expected = {f.sample: f.position_m for f in of_type(reference, Setpoint)}
    assert set(expected) - set(by_sample) == {96, 97, 98, 99}
    assert all(by_sample[s] == expected[s] for s in by_sample)

    streamer = TrajectoryStreamer(config(rc_start_cycle=0))
    for k in [*range(0, 59), *range(61, 200)]:  # sample 60 is via-point 1 of cycle 0
        streamer.step(0.05, k)
    assert streamer.counters["missed_via_points"] == 1


def test_first_feedback_sets_the_origin() -> None:
    streamer = TrajectoryStreamer(config())
    frames = streamer.step(0.0, 1000)
    assert [f.sample for f in frames] == [1000, 1001]
    assert streamer.step(0.0, 1000) == frames  # lockstep re-publishes sample 0 until it is answered
    assert frames[0].position_m == 0.0 and frames[1].position_m > 0.0
    knots = of_type(run_more(streamer, delay_gain, 1001, 100), KnotFrame)
    assert knots[0].sample == 1000 + 2 * 20 and knots[0].knot == 0


def test_eq9_prediction_from_a_frequency_response_file(tmp_path: Path) -> None:
    b, a = [0.0, 1 - math.exp(-1 / 3)], [1.0, -math.exp(-1 / 3)]
    omega = np.geomspace(1.0, 2000.0, 200)
    g = frequency_response(b, a, omega, TS_S)
    for suffix in (".csv", ".npz"):
        path = tmp_path / f"response{suffix}"
        save_frequency_response(path, omega, g)
        loaded = load_frequency_response(path)
        np.testing.assert_allclose(loaded[0], omega, rtol=1e-15)
        np.testing.assert_allclose(loaded[1], g, rtol=1e-15)
        streamer = TrajectoryStreamer(config(), frequency_response=loaded)
        assert streamer.stability is not None and streamer.stability.stable
        assert streamer.stability.omega0_rad_s == pytest.approx(2 * math.pi / KNOT_SPAN_S)
    bad = tmp_path / "bad.csv"
    bad.write_text("w,g\n1,2\n")
    with pytest.raises(ValueError, match="header"):
        load_frequency_response(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_frequency_response(tmp_path / "missing.csv")
    assert TrajectoryStreamer(config()).stability is None


@pytest.mark.parametrize(
    ("overrides", "name"),
    [
        ({"knot_span_s": 0.01025}, "knot_span_s"),
        ({"ts_s": 0.0}, "ts_s"),
        ({"via_points_m": (0.0, math.nan, 0.1)}, "via_points_m"),
        ({"via_points_m": (0.0,)}, "via_points_m"),
        ({"degree": 4}, "degree"),
        ({"r": 19}, r"r \+ m"),
        ({"gain": -1.0}, "gain"),
        ({"divergence_bound_m": 0.0}, "divergence_bound_m"),
        ({"rc_start_cycle": -1}, "rc_start_cycle"),
        ({"on_divergence": "explode"}, "on_divergence"),
    ],
)
def test_bad_config_names_the_parameter(overrides: dict[str, object], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        config(**overrides)


def test_bad_step_input() -> None:
    streamer = TrajectoryStreamer(config())
    with pytest.raises(ValueError, match="feedback_position_m"):
        streamer.step(math.nan, 0)
    with pytest.raises(ValueError, match="seq"):
        streamer.step(0.0, -1)


def test_default_via_points_fill_the_stroke() -> None:
    via = np.array(default_via_points(20, (0.0, 0.1)))
    assert via.shape == (20,)
    assert via.min() == pytest.approx(0.01) and via.max() == pytest.approx(0.09)


@pytest.mark.parametrize("lookahead", [1, 57, 280])
def test_lookahead_sends_the_same_setpoints_earlier(lookahead: int) -> None:
    """L only moves when a set-point is published (feedback k answers sample k + 1 + L), never its value,
    the RC updates or the frames of the measurements, as long as L <= (n - r - m) N."""
    samples = 8 * 400
    reference = run(TrajectoryStreamer(config(rc_start_cycle=1)), LowPass(), samples)
    ahead = TrajectoryStreamer(config(rc_start_cycle=1, lookahead_samples=lookahead))
    frames = run(ahead, LowPass(), samples)
    by_sample = {f.sample: f for f in of_type(frames, Setpoint)}
    assert sorted(by_sample) == list(range(samples + 1 + lookahead))
    assert all(by_sample[f.sample] == f for f in of_type(reference, Setpoint))
    assert [f for f in frames if not isinstance(f, Setpoint)] == [
        f for f in reference if not isinstance(f, Setpoint)
    ]
    assert any(k.updated_index >= 0 and k.rc_active for k in of_type(frames, KnotFrame))
    assert [f.sample for f in ahead.step(0.0, samples) if isinstance(f, Setpoint)] == [
        samples + 1 + lookahead
    ]


def test_lookahead_beyond_the_rc_update_delay_is_refused() -> None:
    assert config().max_lookahead_samples == (20 - 4 - 2) * 20
    with pytest.raises(ValueError, match=r"lookahead_samples must be <= \(n - r - m\) N"):
        config(lookahead_samples=281)
    assert config(r=18).max_lookahead_samples == 0
    with pytest.raises(ValueError, match="lookahead_samples"):
        config(r=18, lookahead_samples=1)
    with pytest.raises(ValueError, match="lookahead_samples"):
        config(lookahead_samples=-1)


def test_state_dict_with_lookahead_resumes_and_refuses_another_lookahead() -> None:
    reference = run(TrajectoryStreamer(config(rc_start_cycle=1, lookahead_samples=100)), delay_gain, 2000)
    first = TrajectoryStreamer(config(rc_start_cycle=1, lookahead_samples=100))
    head = run(first, delay_gain, 1234)
    saved = json.loads(json.dumps(first.state_dict()))
    resumed = TrajectoryStreamer(config(rc_start_cycle=1, lookahead_samples=100))
    resumed.load_state_dict(saved)
    known = {f.sample: f.position_m for f in head if isinstance(f, Setpoint)}
    setpoints = [known[k] for k in range(1234)]
    tail: list[Frame] = []
    for k in range(1234, 2000):
        setpoints.append(known[k])
        out = resumed.step(delay_gain(setpoints), k)
        known.update({f.sample: f.position_m for f in out if isinstance(f, Setpoint)})
        tail.extend(out)
    assert head + tail == reference
    with pytest.raises(ValueError, match="lookahead_samples 100, not 0"):
        TrajectoryStreamer(config(rc_start_cycle=1)).load_state_dict(saved)
