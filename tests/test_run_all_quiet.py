"""run_all's quiet-box rule (a timing row is "noisy" when the hypervisor took CPU time during it) and
bench_loop's CPU readings per process and per thread."""

from __future__ import annotations

import os
import time
from pathlib import Path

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
