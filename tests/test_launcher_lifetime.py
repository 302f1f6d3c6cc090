"""No process outlives its launcher: ``rc-hil up`` and ``rc-hil experiment`` killed or stopped as real
processes leave nothing behind (issue 19).

Children are collected from ``/proc/<launcher>/task/*/children`` before the launcher goes, and checked by
pid in ``/proc`` after (``tests/launcher_harness.py``).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.launcher.processes import ProcessGroup
from services.launcher.up import sigterm_interrupts
from services.rc_trajectory.frequency_response import save_frequency_response
from tests.helpers import free_port
from tests.launcher_harness import (
    GONE_WITHIN_S,
    UP_SERVICES,
    children,
    running,
    start_up,
    still_running_after,
    stop,
    wait_for_children,
)

pytestmark = [
    pytest.mark.multiprocess,
    pytest.mark.slow,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc"),
]


def test_sigkill_of_up_leaves_no_service_behind(tmp_path: Path) -> None:
    launcher, _ = start_up(tmp_path, "lifetime-kill")
    pids: set[int] = set()
    try:
        pids = wait_for_children(launcher, UP_SERVICES, 120.0)
        pids |= children(launcher.pid)
        launcher.kill()
        launcher.wait(timeout=10)
        left = still_running_after(pids, GONE_WITHIN_S)
        assert not left, f"still running {GONE_WITHIN_S} s after SIGKILL of the launcher: {sorted(left)}"
    finally:
        stop(launcher, pids)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_of_up_takes_the_orderly_shutdown(tmp_path: Path, signum: int) -> None:
    rig = f"lifetime-{signal.Signals(signum).name.lower()}"
    launcher, out = start_up(tmp_path, rig)
    pids: set[int] = set()
    try:
        pids = wait_for_children(launcher, UP_SERVICES, 120.0)
        launcher.send_signal(
            signum
        )  # Ctrl-C reaches only the launcher: its children have sessions of their own
        assert launcher.wait(timeout=60) == 130
        assert not {p for p in pids if running(p)}  # each stopped by the launcher, in data-flow order
        summary = json.loads((out / "summary.json").read_text())  # the monitor drained and wrote it
        assert summary["config"]["rig"] == rig
    finally:
        stop(launcher, pids)


def test_sigkill_of_experiment_leaves_no_worker_behind(tmp_path: Path) -> None:
    # A given frequency response skips the measurement, so the two workers start at once.
    omega_rad_s = np.geomspace(3.0, 400.0, 24)
    response = 1.0 / (1.0 + 1j * omega_rad_s / 63.0)
    save_frequency_response(tmp_path / "g.csv", omega_rad_s, response)
    argv = ["experiment", "--degree", "3", "--knot-span", "0.25", "--gain", "1", "--gain", "0.5"]
    argv += ["--cycles", "40", "--workers", "2", "--frequency-response", str(tmp_path / "g.csv")]
    argv += ["--out", str(tmp_path / "experiment")]
    with (tmp_path / "experiment.log").open("wb") as log:
        launcher = subprocess.Popen([sys.executable, "-m", "services.cli", *argv], stdout=log, stderr=log)
    pids: set[int] = set()
    try:
        pids = wait_for_children(launcher, 2, 120.0)
        pids |= children(launcher.pid)
        launcher.kill()
        launcher.wait(timeout=10)
        left = still_running_after(pids, GONE_WITHIN_S)
        assert not left, f"workers still running {GONE_WITHIN_S} s after SIGKILL: {sorted(left)}"
    finally:
        stop(launcher, pids)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_signal_while_a_child_starts_leaves_it_known_to_the_orderly_shutdown(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, signum: int
) -> None:
    # Popen waits for the child's exec after the fork; the signal lands there, with the child running.
    real_popen = subprocess.Popen
    handlers = {n: signal.getsignal(n) for n in (signal.SIGINT, signal.SIGTERM)}

    def popen_then_signal(*args: object, **kwargs: object) -> subprocess.Popen[bytes]:
        popen = real_popen(*args, **kwargs)  # type: ignore[call-overload]
        signal.raise_signal(signum)
        return popen

    monkeypatch.setattr(subprocess, "Popen", popen_then_signal)
    group = ProcessGroup(tmp_path / "logs")
    with sigterm_interrupts(), pytest.raises(KeyboardInterrupt):
        group.start("router", ["router", "--listen", f"tcp/127.0.0.1:{free_port()}"])
    monkeypatch.undo()
    try:
        assert "router" in group.processes  # so the shutdown below stops it
        child = group.processes["router"]
        assert child.returncode() is None
    finally:
        codes = group.stop(timeout_s=10.0)
    assert not running(child.pid) and codes["router"] is not None
    assert {n: signal.getsignal(n) for n in handlers} == handlers  # the handlers are back
