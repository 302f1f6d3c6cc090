"""Timing statistics of the nodes (pure: values are passed in, no clock is read here).

:class:`DurationHistogram` keeps a distribution of durations cheaply enough to add one every sample;
:class:`AnswerLatency` is the real-time loop's latency figure, measured where a command is made.
"""

from __future__ import annotations

import ctypes
from array import array

import numpy as np


class DurationHistogram:
    """Distribution of non-negative durations in two tiers of fixed bins: O(1) to add, cheap percentiles.

    Fine bins of ``fine_ns`` cover ``[0, fine_range_ns)``, coarse bins of ``coarse_ns`` cover
    ``[fine_range_ns, coarse_range_ns)``; longer durations land in the last bin. Percentiles are the upper
    edge of the bin they fall in (so at most one bin width pessimistic), capped at the exact maximum.

    Parameters
    ----------
    fine_ns, fine_range_ns
        Width and extent of the fine tier (default 1 µs up to 10 ms).
    coarse_ns, coarse_range_ns
        Width and extent of the coarse tier (default 100 µs up to 1 s).
    """

    def __init__(
        self,
        fine_ns: int = 1_000,
        fine_range_ns: int = 10_000_000,
        coarse_ns: int = 100_000,
        coarse_range_ns: int = 1_000_000_000,
    ) -> None:
        if not 0 < fine_ns <= fine_range_ns:
            raise ValueError(f"fine_ns: must be in (0, fine_range_ns], got {fine_ns}")
        if not (coarse_ns > 0 and fine_range_ns < coarse_range_ns):
            raise ValueError(f"coarse_ns, coarse_range_ns: invalid ({coarse_ns}, {coarse_range_ns})")
        self._fine_ns = fine_ns
        self._fine_range_ns = fine_range_ns
        self._coarse_ns = coarse_ns
        self._n_fine = fine_range_ns // fine_ns
        n_coarse = -(-(coarse_range_ns - fine_range_ns) // coarse_ns)
        # An array.array, not an ndarray: an item increment a sample is ~4x cheaper than on a numpy
        # scalar, and percentiles read it without a copy (np.frombuffer): converting a list of ~20,000
        # bins held the GIL ~1 ms every health period, a stall of the emulator's loop thread.
        self._bins = array("q", bytes(8 * (self._n_fine + n_coarse + 1)))
        self._last = len(self._bins) - 1
        self._top = -1  # highest bin used: percentiles add up only the bins below it
        self._count = 0
        self._max_ns = 0
        self._sum_ns = 0

    @property
    def count(self) -> int:
        """Durations added so far."""
        return self._count

    @property
    def max_ns(self) -> int:
        """Largest duration added (0 if none)."""
        return self._max_ns

    @property
    def mean_ns(self) -> float:
        """Mean of the durations added (0.0 if none)."""
        return self._sum_ns / self._count if self._count else 0.0

    def add(self, duration_ns: int) -> None:
        """Add one duration; negative values count as 0."""
        value = duration_ns if duration_ns > 0 else 0
        if value < self._fine_range_ns:
            index = value // self._fine_ns
        else:
            index = min(self._n_fine + (value - self._fine_range_ns) // self._coarse_ns, self._last)
        self._bins[index] += 1
        self._count += 1
        self._sum_ns += value
        if value > self._max_ns:
            self._max_ns = value
            if index > self._top:
                self._top = index

    def merge(self, other: DurationHistogram) -> None:
        """Add every duration of ``other`` (a histogram of the same bins) to this one."""
        if (other._fine_ns, other._fine_range_ns, other._coarse_ns, len(other._bins)) != (
            self._fine_ns,
            self._fine_range_ns,
            self._coarse_ns,
            len(self._bins),
        ):
            raise ValueError("merge: the two histograms have different bins")
        used = other._top + 1
        if used > 0:
            mine = np.frombuffer(self._bins, dtype=np.int64, count=used)
            mine += np.frombuffer(other._bins, dtype=np.int64, count=used)
        self._count += other._count
        self._sum_ns += other._sum_ns
        self._max_ns = max(self._max_ns, other._max_ns)
        self._top = max(self._top, other._top)

    def reset(self) -> None:
        """Empty it again, in place: zeroes only the bins used (a new histogram allocates and zeroes
        ~160 KB, ~0.15 ms with the GIL held, a stall of a loop thread waiting for it)."""
        used = self._top + 1
        if used > 0:
            address, _ = self._bins.buffer_info()
            ctypes.memset(address, 0, used * self._bins.itemsize)
        self._top = -1
        self._count = 0
        self._max_ns = 0
        self._sum_ns = 0

    def _upper_edge_ns(self, index: int) -> int:
        if index >= self._last:
            return self._max_ns  # the overflow bin has no upper edge
        if index < self._n_fine:
            return (index + 1) * self._fine_ns
        return self._fine_range_ns + (index - self._n_fine + 1) * self._coarse_ns

    def percentile_ns(self, q: float) -> float:
        """Upper edge of the bin holding the ``q``-quantile, ``0 < q <= 1``; capped at the maximum."""
        return self._percentiles_ns((q,))[0]

    def _percentiles_ns(self, qs: tuple[float, ...]) -> list[float]:
        for q in qs:
            if not 0.0 < q <= 1.0:
                raise ValueError(f"q: must be in (0, 1], got {q}")
        if self._count == 0:
            return [0.0] * len(qs)
        # Only the bins up to the largest value: ~500 for a 0.5 ms latency, not all ~20,000 (the whole
        # cumulative sum took ~0.1 ms of the GIL per percentile call).
        used = np.frombuffer(self._bins, dtype=np.int64, count=self._top + 1)
        cumulative = np.cumsum(used)
        ranks = np.ceil(np.asarray(qs) * self._count)
        indices = np.searchsorted(cumulative, ranks)
        return [float(min(self._upper_edge_ns(int(i)), self._max_ns)) for i in indices]

    def summary_us(self, prefix: str) -> dict[str, float]:
        """``{prefix}_p50_us``, ``{prefix}_p99_us`` and ``{prefix}_max_us`` (empty while no value)."""
        if self._count == 0:
            return {}
        p50, p99 = self._percentiles_ns((0.5, 0.99))
        return {
            f"{prefix}_p50_us": p50 / 1e3,
            f"{prefix}_p99_us": p99 / 1e3,
            f"{prefix}_max_us": self._max_ns / 1e3,
        }


class WindowedHistogram:
    """The durations of a run and of its latest window, for a loop thread that adds one every sample.

    :attr:`add` puts a duration in the current window only (one histogram add a sample, not one each for
    the run and the window); :meth:`roll`, from the thread that publishes the figures, starts the next
    window and merges the finished one into the run's histogram. A value added by the loop while a roll
    swaps the windows may be lost (one at most), as with any unlocked figure of a loop.
    """

    __slots__ = ("_run", "_spare", "_window", "add")

    def __init__(self) -> None:
        self._run = DurationHistogram()
        self._window = DurationHistogram()
        self._spare = DurationHistogram()  # the next window's, already empty: a roll allocates nothing
        self.add = self._window.add

    @property
    def count(self) -> int:
        """Durations added so far (the run's and the current window's)."""
        return self._run.count + self._window.count

    @property
    def max_ns(self) -> int:
        """Largest duration added so far."""
        return max(self._run.max_ns, self._window.max_ns)

    def roll(self, prefix: str, window_prefix: str) -> dict[str, float]:
        """End the window: ``{prefix}_*`` of the whole run and ``{window_prefix}_*`` of the window
        (:meth:`DurationHistogram.summary_us`; none for a window without values)."""
        window, self._window = self._window, self._spare
        self.add = self._window.add
        self._run.merge(window)
        figures = {**self._run.summary_us(prefix), **window.summary_us(window_prefix)}
        window.reset()
        self._spare = window
        return figures


#: A feedback stamp this close to the answering node's wall clock is a real-time (wall-clock) stamp;
#: lockstep stamps are ``k·Ts`` (decades away), a real drive's its own wall clock.
WALL_CLOCK_WINDOW_NS = 3_600 * 1_000_000_000


class AnswerLatency:
    """The answer latency of a control-path node: feedback sample instant -> put of its command.

    The drive stamps each feedback frame with its nominal sample instant in wall-clock nanoseconds
    (``DriveFeedback.timestamp_ns``); the node that answers takes the wall clock right after its put. The
    figure so covers the drive's wake-up lateness, its publishing, the transport and the answer, and
    needs no waiting on the drive's side (a drive latches its input at the cycle boundary and never sees
    when a command arrived). Stamps outside :data:`WALL_CLOCK_WINDOW_NS` (lockstep's ``k·Ts``) are not
    wall-clock instants and are skipped.

    Where the node also gives the instant it received the frame, the latency is split in two:
    ``answer_processing`` (received -> put: the node's own decode, step and encode) and the rest, which is
    the drive's side and the transport (``answer_latency`` minus it).
    """

    __slots__ = ("_latency", "_processing")

    def __init__(self) -> None:
        self._latency = WindowedHistogram()
        self._processing = DurationHistogram()

    def note(self, stamp_ns: int, put_ns: int, received_ns: int | None = None) -> None:
        """Add one answer: ``stamp_ns`` of the feedback answered, ``put_ns`` when its command was put,
        ``received_ns`` when the node received the feedback (wall clock, all three)."""
        age_ns = put_ns - stamp_ns
        if -WALL_CLOCK_WINDOW_NS < age_ns < WALL_CLOCK_WINDOW_NS:
            self._latency.add(age_ns)
            if received_ns is not None:
                self._processing.add(put_ns - received_ns)

    @property
    def count(self) -> int:
        """Answers measured so far."""
        return self._latency.count

    def figures(self) -> dict[str, float]:
        """``answer_latency_{p50,p99,max}_us`` over the run, ``answer_latency_recent_*`` since the last
        call and ``answer_processing_*`` over the run (empty while nothing was measured)."""
        return {
            **self._latency.roll("answer_latency", "answer_latency_recent"),
            **self._processing.summary_us("answer_processing"),
        }
