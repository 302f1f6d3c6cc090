"""Data (issue 8): a 30 s real-time soak of the whole loop through ``rc-hil up`` (``benchmarks/soak.py``).

The 10-minute figure is ``.venv/bin/python -m benchmarks.soak --duration 600``. Here: no gaps on any key
of the recording, ``summary.json`` complete with a pid per process, the recording readable with a feedback
row per sample, and every process's resident memory under ``MAX_RSS_MIB`` (sampled once a second from
``/proc/<pid>/status``; printed with ``pytest -s``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import soak

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess, pytest.mark.timeout(240)]

DURATION_S = 30.0
MAX_RSS_MIB = 1024.0  # a bound that catches a runaway leak in 30 s; the soak script reports the figures


def test_a_30_s_real_time_soak_loses_no_data_and_memory_stays_bounded(tmp_path: Path) -> None:
    report = soak.soak(DURATION_S, tmp_path / "run", "realtime", max_rss_mib=MAX_RSS_MIB)
    report.print()
    assert not report.problems, report.problems
    samples = report.summary["timing"]["samples"]
    assert samples == round(DURATION_S / 0.0005)
    assert set(report.memory) >= set(soak.SERVICES)
