"""TrajectoryStreamer.step_many: the frames and state of one step() per feedback, a knot piece at a time."""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocols.frames import Frame, Setpoint
from services.rc_trajectory.bspline import BSplineFilter
from services.rc_trajectory.streamer import StreamerConfig, TrajectoryStreamer, default_via_points

TS_S = 5e-4


@st.composite
def scenarios(draw: st.DrawFn) -> dict[str, Any]:
    """A streamer configuration, a feedback sequence with gaps and repeats, and events between batches."""
    degree = draw(st.sampled_from([1, 3, 5]))
    m = (degree + 1) // 2
    n = draw(st.integers(m + 1, 7))
    r = draw(st.integers(0, n - m))
    n_per = draw(st.sampled_from([1, 5, 16, 20]))  # below and above the filter's block evaluation
    config = StreamerConfig(
        via_points_m=default_via_points(n),
        degree=degree,
        knot_span_s=n_per * TS_S,
        ts_s=TS_S,
        r=r,
        gain=draw(st.sampled_from([0.5, 1.0, 1.9])),
        rc_start_cycle=draw(st.sampled_from([0, 1, None])),
        initial_position_m=draw(st.sampled_from([0.0, None])),
        divergence_bound_m=0.001,
        lookahead_samples=draw(st.integers(0, max(0, (n - r - m) * n_per))),
    )
    samples = 4 * n * n_per + draw(st.integers(0, 3 * n_per))
    seq = draw(st.integers(0, 3))
    seqs = []
    while len(seqs) < samples:
        kind = draw(st.sampled_from(["next"] * 12 + ["gap", "repeat", "old"]))
        if kind == "gap":
            seq += draw(st.integers(1, 2 * n_per))
        elif kind == "repeat" and seqs:
            seq = seqs[-1]
        elif kind == "old" and seqs:
            seq = max(0, seqs[-1] - draw(st.integers(1, 5)))
        seqs.append(seq)
        seq = max(seq, max(seqs)) + 1
    cuts = draw(st.lists(st.integers(1, samples - 1), max_size=12))
    events = draw(
        st.lists(
            st.tuples(
                st.integers(1, samples - 1),
                st.sampled_from(["fault", "recovered", "gain", "rc_off", "rc_on", "reset", "via_points"]),
            ),
            max_size=6,
        )
    )
    return {"config": config, "seqs": seqs, "cuts": cuts, "events": events}


def apply(streamer: TrajectoryStreamer, event: str) -> str:
    """One event between two batches; what came of it (a refusal names itself)."""
    try:
        if event == "fault":
            streamer.report_fault("error code 0x0001")
        elif event == "recovered":
            streamer.report_recovered()
        elif event == "gain":
            return str(streamer.schedule("gain", 0.7))
        elif event in ("rc_off", "rc_on"):
            return str(streamer.schedule("rc", event == "rc_on"))
        elif event == "reset":
            return str(streamer.schedule("reset"))
        else:
            via = [v * 1.01 for v in streamer.via_points.tolist()]
            return str(streamer.schedule("via_points", via))
    except ValueError as exc:
        return f"refused: {exc}"
    return "done"


def measured(seq: int, setpoints: dict[int, float]) -> float:
    """The axis lags its set-point by a little and a ripple (so RC has errors to learn)."""
    ripple = 2e-4 * math.sin(0.37 * seq)
    return 0.97 * setpoints.get(seq, 0.05) + ripple


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_step_many_gives_the_frames_and_state_of_single_steps(scenario: dict[str, Any]) -> None:
    config, seqs = scenario["config"], scenario["seqs"]
    single, batched = TrajectoryStreamer(config), TrajectoryStreamer(config)
    events: dict[int, list[str]] = {}
    for at, event in scenario["events"]:
        events.setdefault(at, []).append(event)
    bounds = sorted({0, len(seqs), *scenario["cuts"], *events})
    setpoints: dict[int, float] = {}
    for start, stop in itertools.pairwise(bounds):
        for event in events.get(start, []):
            assert apply(single, event) == apply(batched, event)
        positions = []
        expected: list[Frame] = []
        for seq in seqs[start:stop]:  # the closed loop: each feedback follows the set-points before it
            position = measured(seq, setpoints)
            positions.append(position)
            for frame in single.step(position, seq):
                expected.append(frame)
                if type(frame) is Setpoint:
                    setpoints.setdefault(frame.sample, frame.position_m)
        assert batched.step_many(seqs[start:stop], positions) == expected
        assert batched.state_dict() == single.state_dict()
    assert batched.counters == single.counters
    assert batched.cycle_history == single.cycle_history


def test_a_clean_run_goes_a_knot_piece_at_a_time(monkeypatch: pytest.MonkeyPatch) -> None:
    """In batches of 50 over a clean run, nearly every sample takes the steady path (else the test above
    would check little of it)."""
    via = default_via_points(20)
    config = StreamerConfig(via_points_m=via, knot_span_s=0.05, ts_s=TS_S, rc_start_cycle=1)
    streamer = TrajectoryStreamer(config, frequency_response=None)
    steady_samples = []
    original = TrajectoryStreamer._steady

    def counting(self: TrajectoryStreamer, seq: int, measured: list[float], frames: list[Frame]) -> None:
        steady_samples.append(len(measured))
        original(self, seq, measured, frames)

    monkeypatch.setattr(TrajectoryStreamer, "_steady", counting)
    samples = 3 * config.period_samples
    for start in range(0, samples, 50):
        seqs = list(range(start, start + 50))
        streamer.step_many(seqs, [0.05 + 0.01 * math.sin(s / 300) for s in seqs])
    assert sum(steady_samples) > 0.95 * samples
    assert streamer.counters == {"duplicate_feedback": 0, "lost_feedback": 0, "missed_via_points": 0}


def test_step_many_refuses_lists_of_different_length() -> None:
    streamer = TrajectoryStreamer(StreamerConfig(via_points_m=default_via_points(8)))
    with pytest.raises(ValueError, match="differ in length"):
        streamer.step_many([0, 1], [0.0])


def test_step_many_names_a_position_that_is_not_finite() -> None:
    streamer = TrajectoryStreamer(StreamerConfig(via_points_m=default_via_points(8), knot_span_s=0.01))
    streamer.step_many(list(range(100)), [0.0] * 100)
    with pytest.raises(ValueError, match="feedback_position_m must be finite"):
        streamer.step_many([100, 101, 102], [0.0, math.nan, 0.0])


@pytest.mark.parametrize("n_per", [5, 20])
def test_take_is_step_repeated(n_per: int) -> None:
    """BSplineFilter.take / take_with_slopes: the values and derivatives of step() within a knot block."""
    stepped, taken = BSplineFilter(3, n_per, 0.1), BSplineFilter(3, n_per, 0.1)
    stepped.step(), taken.step()
    for knot, point in enumerate([0.2, 0.5, -0.1, 0.3]):
        stepped.push(point), taken.push(point)
        values, slopes = [], []
        for _ in range(n_per):
            values.append(stepped.step())
            slopes.append(stepped.derivative_per_knot())
        first = taken.step()  # starts the block
        assert taken.block_remaining == n_per - 1
        rest, rest_slopes = (taken.take(n_per - 1), []) if knot % 2 else taken.take_with_slopes(n_per - 1)
        assert [first, *rest] == values
        if not knot % 2:
            assert rest_slopes == slopes[1:]
        assert taken.block_remaining == 0
        assert taken.derivative_per_knot() == stepped.derivative_per_knot()
        assert taken.state_dict() == stepped.state_dict()
    with pytest.raises(ValueError, match="rest of this knot block"):
        taken.take(1)
