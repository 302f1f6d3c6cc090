"""The live stream's envelope (services.monitor.thinning) against a per-bucket reference written plainly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.monitor.columns import BlockKind, ColumnBlock
from services.monitor.thinning import bucket_samples, thin_block


def reference_envelope(sample: np.ndarray, values: np.ndarray, bucket: int) -> list[int]:
    """Row indices kept: per bucket of ``sample // bucket``, the first row holding its minimum and the
    first holding its maximum, in row order."""
    keep: set[int] = set()
    buckets: dict[int, list[int]] = {}
    for row, k in enumerate(sample.tolist()):
        buckets.setdefault(k // bucket, []).append(row)
    for rows in buckets.values():
        vals = [values[r] for r in rows]
        keep.add(rows[vals.index(min(vals))])
        keep.add(rows[vals.index(max(vals))])
    return sorted(keep)


def test_bucket_is_samples_per_live_period() -> None:
    assert bucket_samples(500_000, 50.0) == 40  # 2 kHz shown as 50 buckets a second
    assert bucket_samples(2_000_000, 50.0) == 10
    assert bucket_samples(500_000, 0.0) == 1  # 0: every sample
    assert bucket_samples(500_000, 5000.0) == 1  # above the sample rate: every sample
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="live_rate_hz"):
            bucket_samples(500_000, bad)
    with pytest.raises(ValueError, match="period_ns"):
        bucket_samples(0, 50.0)


@settings(max_examples=300, deadline=None)
@given(
    start=st.integers(0, 10_000),
    rows=st.integers(1, 400),
    bucket=st.integers(1, 40),
    levels=st.integers(1, 6),
    data=st.data(),
)
def test_the_envelope_keeps_each_buckets_minimum_and_maximum_rows(
    start: int, rows: int, bucket: int, levels: int, data: st.DataObject
) -> None:
    # Few distinct values, so ties (a bucket whose minimum or maximum comes twice) are common.
    values = np.array(data.draw(st.lists(st.integers(0, levels), min_size=rows, max_size=rows)), dtype=float)
    sample = np.arange(start, start + rows, dtype=np.int64)
    cycle = sample // 100
    block = ColumnBlock("axis_A/feedback/position_m", BlockKind.SCALARS, sample, values, cycle)
    thinned = thin_block(block, bucket)
    keep = reference_envelope(sample, values, bucket)
    if 2 * len({k // bucket for k in sample.tolist()}) >= rows:
        assert thinned is block  # nothing to gain: sent as it is
        return
    np.testing.assert_array_equal(thinned.sample, sample[keep])
    np.testing.assert_array_equal(thinned.values, values[keep])
    np.testing.assert_array_equal(thinned.cycle, cycle[keep])
    assert thinned.entity == block.entity and thinned.rows <= 2 * len({k // bucket for k in sample})


def test_a_one_sample_spike_survives_and_a_2khz_block_shrinks_twentyfold() -> None:
    sample = np.arange(1500, dtype=np.int64)  # 0.75 s at 2 kHz
    values = np.sin(sample * 2e-3)
    values[777] = 5.0  # a one-sample fault spike
    thinned = thin_block(ColumnBlock("x", BlockKind.SCALARS, sample, values), bucket_samples(500_000, 50.0))
    assert 777 in thinned.sample.tolist() and thinned.values.max() == 5.0
    buckets = -(-1500 // 40)
    assert buckets <= thinned.rows <= 2 * buckets  # at most a minimum and a maximum per bucket
    assert np.all(np.diff(thinned.sample) > 0)


def test_slow_vector_text_and_nan_blocks_go_as_they_are() -> None:
    sample = np.arange(0, 4000, 100, dtype=np.int64)  # a row every 100 samples: one per bucket of 20
    slow = ColumnBlock("axis_A/knot/error_m", BlockKind.SCALARS, sample, np.ones(sample.size))
    assert thin_block(slow, 20) is slow
    dense = np.arange(200, dtype=np.int64)
    vector = ColumnBlock("axis_A/control_points/change_m", BlockKind.SCALARS, dense, np.ones((200, 20)))
    assert thin_block(vector, 20) is vector
    text = ColumnBlock(
        "events", BlockKind.TEXT, dense, np.array(["x"] * 200, dtype=object), levels=np.array(["INFO"] * 200)
    )
    assert thin_block(text, 20) is text
    gappy = np.ones(200)
    gappy[5] = np.nan
    with_nan = ColumnBlock("x", BlockKind.SCALARS, dense, gappy)
    assert thin_block(with_nan, 20) is with_nan
    full = ColumnBlock("x", BlockKind.SCALARS, dense, np.ones(200))
    assert thin_block(full, 1) is full
