"""run_all's quiet-box rule: a timing row is "noisy" when the hypervisor took CPU time during it."""

from __future__ import annotations

import time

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
