"""run_all's quiet-box rule (a timing row is "noisy" when the hypervisor took CPU time during it),
bench_loop's CPU readings per process and per thread, and the lone sleeper's figures (bench_floor)."""

from __future__ import annotations

import os
import time
from pathlib import Path

from benchmarks.bench_floor import run_timer, timer_figures
from benchmarks.bench_loop import process_cpu_s, thread_cpu_s
from benchmarks.run_all import QUIET_STEAL_PERCENT, StealMeter, _steal_quiet, _verdict, steal_s


def test_steal_is_read_from_proc_stat_and_grows_or_stays() -> None:
    first = steal_s()
    assert first is not None and first >= 0.0
    meter = StealMeter()
    time.sleep(0.05)
    percent = meter.percent()
    assert percent is not None and 0.0 <= percent <= 100.0
    assert steal_s() >= first


def test_a_row_is_noisy_when_steal_reaches_the_limit() -> None:
    assert _steal_quiet(None), "no /proc/stat: the load average alone decides"
    assert _steal_quiet(QUIET_STEAL_PERCENT / 2)
    assert not _steal_quiet(QUIET_STEAL_PERCENT)
    assert _verdict(True, _steal_quiet(5.0)) == "noisy"
    assert _verdict(False, _steal_quiet(0.0)) is False


def test_thread_cpu_is_read_per_thread_name_and_counts_what_the_thread_spent() -> None:
    main = Path("/proc/self/comm").read_text().strip()  # the main thread's name
    before = thread_cpu_s(os.getpid())
    assert before is not None and main in before, before
    deadline = time.thread_time() + 0.3
    while time.thread_time() < deadline:  # spend 0.3 s of CPU on this thread
        pass
    after = thread_cpu_s(os.getpid())
    assert after is not None
    assert after[main] - before[main] >= 0.25, (before, after)
    whole = process_cpu_s(os.getpid())
    assert whole is not None and sum(after.values()) <= whole + 0.05  # ended threads count in the whole only
    assert thread_cpu_s(2**22 + 12345) is None  # no such process


def test_the_lone_sleepers_worst_stall_is_charged_to_the_window_it_lies_in() -> None:
    period_ns, window = 500_000, 100
    lateness = [20_000] * 1000
    lateness[300] = 7_000_000  # its wait began after sample 299's wake: window 2 (samples 200-300)
    lateness[550] = 1_200_000
    # (steal ticks, run delay ns) after the wakes of samples 0, 100, ..., 900 and at the end
    marks = [(10, 0)] * 3 + [(12, 40_000)] * 8
    figures = timer_figures(lateness, marks, period_ns, window, clock_ticks=100)
    assert figures["lateness_max_us"] == 7000.0 and figures["lateness_max_sample"] == 300
    assert figures["stalls_over_2ts"] == 2
    assert figures["worst_window_steal_ms"] == 20.0 and figures["worst_window_run_delay_us"] == 40.0
    assert figures["steal_ms"] == 20.0
    assert figures["lateness_p50_us"] == 20.0 and figures["samples"] == 1000
    # The same stall one sample later lies in window 3, where nothing was taken.
    lateness[300], lateness[301] = 20_000, 7_000_000
    later = timer_figures(lateness, marks, period_ns, window, clock_ticks=100)
    assert later["lateness_max_sample"] == 301 and later["worst_window_steal_ms"] == 0.0


def test_the_lone_sleeper_runs_as_its_own_process_and_reports_every_figure() -> None:
    figures = run_timer(0.001, 300)  # 0.3 s, normal priority
    assert figures["mode"] == "timer" and figures["samples"] == 300 and figures["realtime"] is False
    assert 0.0 <= figures["lateness_p50_us"] <= figures["lateness_p99_us"] <= figures["lateness_max_us"]
    assert 0 <= figures["lateness_max_sample"] < 300 and 0 <= figures["stalls_over_2ts"] <= 300
    assert figures["worst_window_steal_ms"] >= 0.0 and figures["worst_window_run_delay_us"] >= 0.0
    assert figures["steal_ms"] >= figures["worst_window_steal_ms"]
