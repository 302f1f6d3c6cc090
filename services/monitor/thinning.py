"""Peak-detect thinning of the live stream: the file keeps every sample, a viewer gets the envelope.

At 2 kHz the per-sample series are ~26,000 rows a second; a viewer on a thin link (``--live-rate``) can
get instead, per bucket of ``bucket`` samples, only the smallest and the largest value with the sample
each came from, like an oscilloscope's peak-detect mode: a one-sample spike stays visible, and the line
between them is what a plot a few hundred pixels wide would draw anyway. Pure numpy: no Rerun, no clock.
"""

from __future__ import annotations

import math

import numpy as np

from services.monitor.columns import BlockKind, ColumnBlock

__all__ = ["DEFAULT_LIVE_RATE_HZ", "bucket_samples", "thin_block"]

#: Envelope buckets a second of the live stream by default: 0, every sample, one recording stream for
#: file and gRPC server. An envelope takes a second stream (each block sent twice): +2-3 % of a core in
#: the monitor at 2 kHz (bench_monitor zenoh: 16.3-18.5 % against 14.9-15.7 %) for 20x fewer live rows
#: at 50 buckets a second, which did not make a software-rendered page keep up (bench_viewer).
DEFAULT_LIVE_RATE_HZ = 0.0


def bucket_samples(period_ns: int, live_rate_hz: float) -> int:
    """Samples per envelope bucket for ``live_rate_hz`` buckets a second at sample period ``period_ns``.

    ``live_rate_hz`` 0 (or a rate at or above the sample rate) gives 1: no thinning.
    """
    if isinstance(period_ns, bool) or not isinstance(period_ns, int) or period_ns <= 0:
        raise ValueError(f"period_ns must be an integer > 0, got {period_ns!r}")
    if not math.isfinite(live_rate_hz) or live_rate_hz < 0:
        raise ValueError(f"live_rate_hz must be finite and >= 0, got {live_rate_hz!r}")
    if live_rate_hz == 0:
        return 1
    return max(1, int(1e9 / (period_ns * live_rate_hz)))


def thin_block(block: ColumnBlock, bucket: int) -> ColumnBlock:
    """The block's envelope: per bucket (``sample // bucket``) the rows of its minimum and its maximum.

    Rows stay in sample order, a bucket whose minimum and maximum are one row gives that row once, and
    buckets are fixed by the sample index so that consecutive blocks line up. Blocks that would not get
    smaller (at most two rows per bucket: the slow series), vector and text blocks, and blocks holding a
    NaN (where ``min``/``max`` would not pick a row) are returned as they are.
    """
    rows = block.rows
    if bucket <= 1 or rows <= 2 or block.kind is not BlockKind.SCALARS or block.values.ndim != 1:
        return block
    ids = block.sample // bucket
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    if 2 * starts.size >= rows:
        return block
    values = block.values
    if np.isnan(values).any():
        return block
    counts = np.diff(np.r_[starts, rows])
    segment = np.repeat(np.arange(starts.size), counts)
    lows = np.minimum.reduceat(values, starts)
    highs = np.maximum.reduceat(values, starts)
    keep = np.union1d(  # sorted, each row once
        _first_per_bucket(values == lows[segment], segment),
        _first_per_bucket(values == highs[segment], segment),
    )
    return ColumnBlock(
        block.entity,
        block.kind,
        block.sample[keep],
        values[keep],
        cycle=None if block.cycle is None else block.cycle[keep],
        levels=None,
    )


def _first_per_bucket(hits: np.ndarray, segment: np.ndarray) -> np.ndarray:
    """The first row of each bucket (``segment``: each row's bucket) where ``hits`` is true."""
    rows = np.flatnonzero(hits)
    return rows[np.r_[True, segment[rows][1:] != segment[rows][:-1]]]
