"""Duration histogram of the emulator node against numpy's exact percentiles."""

from __future__ import annotations

import time

import numpy as np
import pytest

from protocols.timing import AnswerLatency, DurationHistogram, WindowedHistogram


@pytest.mark.parametrize("scale_ns", [50_000, 3_000_000, 40_000_000])
def test_percentiles_bracket_the_exact_ones_within_one_bin(scale_ns: int) -> None:
    rng = np.random.default_rng(5)
    values = rng.exponential(scale_ns, 20_000).astype(np.int64)
    hist = DurationHistogram()
    for value in values:
        hist.add(int(value))
    assert hist.count == values.size and hist.max_ns == values.max()
    assert hist.mean_ns == pytest.approx(values.mean())
    for q in (0.5, 0.9, 0.99, 1.0):
        exact = np.percentile(values, 100 * q, method="inverted_cdf")
        width = 1_000 if exact < 10_000_000 else 100_000
        got = hist.percentile_ns(q)
        assert exact <= got <= exact + width, (q, exact, got)
    summary = hist.summary_us("jitter")
    assert summary["jitter_max_us"] == values.max() / 1e3
    assert summary["jitter_p50_us"] <= summary["jitter_p99_us"] <= summary["jitter_max_us"]


def test_empty_negative_and_huge_values() -> None:
    hist = DurationHistogram()
    assert hist.summary_us("x") == {} and hist.percentile_ns(0.5) == 0.0
    hist.add(-5)
    hist.add(5_000_000_000)
    assert hist.percentile_ns(0.5) == 1_000.0
    assert hist.percentile_ns(1.0) == 5_000_000_000
    with pytest.raises(ValueError, match="q"):
        hist.percentile_ns(0.0)


def test_answer_latency_counts_wall_clock_stamps_only() -> None:
    latency = AnswerLatency()
    wall_ns = 1_765_000_000_000_000_000  # a wall-clock instant (2025)
    for age_us in (100, 200, 300):
        latency.note(wall_ns, wall_ns + age_us * 1_000)
    latency.note(5 * 500_000, wall_ns)  # a lockstep stamp k·Ts: not an instant on the wall clock
    assert latency.count == 3
    first = latency.figures()
    assert first["answer_latency_max_us"] == 300.0 and first["answer_latency_recent_max_us"] == 300.0
    latency.note(wall_ns, wall_ns + 50_000)
    second = latency.figures()
    assert second["answer_latency_max_us"] == 300.0, "the whole run keeps its maximum"
    assert second["answer_latency_recent_max_us"] == 50.0, "the recent window only what came since"
    assert set(latency.figures()) == {
        "answer_latency_p50_us",
        "answer_latency_p99_us",
        "answer_latency_max_us",
    }


def test_answer_processing_is_the_part_from_receipt_to_put() -> None:
    latency = AnswerLatency()
    wall_ns = 1_765_000_000_000_000_000
    for age_us, own_us in ((300, 40), (400, 60), (350, 250)):
        put_ns = wall_ns + age_us * 1_000
        latency.note(wall_ns, put_ns, put_ns - own_us * 1_000)
    latency.note(wall_ns, wall_ns + 900_000)  # no receipt instant: in the latency, not in the split
    figures = latency.figures()
    assert figures["answer_latency_max_us"] == 900.0
    assert figures["answer_processing_max_us"] == 250.0
    assert 40.0 <= figures["answer_processing_p50_us"] <= 61.0


def test_reset_empties_in_place_and_answer_windows_reuse_their_histograms() -> None:
    histogram = DurationHistogram()
    bins = histogram._bins
    for value in (10_000, 250_000, 3_000_000, 50_000_000):
        histogram.add(value)
    histogram.reset()
    assert (histogram.count, histogram.max_ns, histogram.mean_ns) == (0, 0, 0.0)
    assert histogram._bins is bins and not any(bins)  # zeroed in place, no new allocation
    histogram.add(120_000)
    assert histogram.summary_us("x") == {"x_p50_us": 120.0, "x_p99_us": 120.0, "x_max_us": 120.0}
    latency = AnswerLatency()
    now = time.time_ns()
    latency.note(now, now + 200_000)
    first = latency.figures()
    assert first["answer_latency_recent_max_us"] == 200.0
    latency.note(now, now + 300_000)
    second = latency.figures()
    assert second["answer_latency_recent_p50_us"] == 300.0 and second["answer_latency_max_us"] == 300.0
    assert "answer_latency_recent_p50_us" not in latency.figures()  # an empty window has no figure


def test_a_windowed_histogram_rolls_its_windows_into_the_run() -> None:
    """One add per value, and the run's figures are those of one histogram fed every value."""
    rng = np.random.default_rng(7)
    windowed, reference = WindowedHistogram(), DurationHistogram()
    for window in range(4):
        values = rng.integers(0, 30_000_000, size=200 + 50 * window)
        for value in values.tolist():
            windowed.add(value)
            reference.add(value)
        rolled = windowed.roll("run", "window")
        assert {k: v for k, v in rolled.items() if k.startswith("run_")} == reference.summary_us("run")
        assert rolled["window_max_us"] == max(values.tolist()) / 1e3
        assert windowed.count == reference.count and windowed.max_ns == reference.max_ns
    assert set(windowed.roll("run", "window")) == {"run_p50_us", "run_p99_us", "run_max_us"}
    with pytest.raises(ValueError, match="different bins"):
        DurationHistogram().merge(DurationHistogram(fine_ns=2_000))
