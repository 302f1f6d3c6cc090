"""Duration histogram of the emulator node against numpy's exact percentiles."""

from __future__ import annotations

import numpy as np
import pytest

from plant_emulator.timing import DurationHistogram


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
