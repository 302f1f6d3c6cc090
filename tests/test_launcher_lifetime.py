"""No process outlives its launcher: ``rc-hil up`` and ``rc-hil experiment`` killed or stopped as real
processes leave nothing behind (issue 19).

Children are collected from ``/proc/<launcher>/task/*/children`` before the launcher goes, and checked by
pid in ``/proc`` after (a zombie counts as gone: it runs nothing and only waits to be reaped by init).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from faults_harness import free_port

from services.rc_trajectory.frequency_response import save_frequency_response

pytestmark = [
    pytest.mark.multiprocess,
    pytest.mark.slow,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc"),
]

UP_SERVICES = 6
"""Children of a running ``rc-hil up``: router, monitor, disturbance, controller, trajectory, emulator."""
GONE_WITHIN_S = 2.0


def children(pid: int) -> set[int]:
    """Pids of the direct children of process ``pid`` (every thread's list)."""
    found: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found.update(int(p) for p in (task / "children").read_text().split())
        except OSError:
            continue  # the thread ended while we looked
    return found


def running(pid: int) -> bool:
    """Whether ``pid`` is a process that still runs (not gone, not a zombie)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_for_children(launcher: subprocess.Popen[bytes], count: int, timeout_s: float) -> set[int]:
    """Wait until ``launcher`` has ``count`` running children; their pids."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert launcher.poll() is None, f"launcher exited with {launcher.returncode} during start-up"
        pids = {p for p in children(launcher.pid) if running(p)}
        if len(pids) >= count:
            return pids
        time.sleep(0.05)
    raise AssertionError(
        f"launcher had {sorted(children(launcher.pid))} children, not {count}, after {timeout_s} s"
    )


def still_running_after(pids: set[int], timeout_s: float) -> set[int]:
    """The pids still running once ``timeout_s`` has passed (returns early when none is)."""
    deadline = time.monotonic() + timeout_s
    alive = {p for p in pids if running(p)}
    while alive and time.monotonic() < deadline:
        time.sleep(0.02)
        alive = {p for p in alive if running(p)}
    return alive


def start_up(tmp_path: Path, rig: str, cycles: int = 200) -> tuple[subprocess.Popen[bytes], Path]:
    out = tmp_path / rig
    argv = ["up", "--mode", "lockstep", "--cycles", str(cycles), "--knot-span", "0.05", "--rig", rig]
    argv += ["--router-listen", f"tcp/127.0.0.1:{free_port()}", "--grpc-port", "0", "--out", str(out)]
    log = (tmp_path / f"{rig}.log").open("wb")
    launcher = subprocess.Popen([sys.executable, "-m", "services.cli", *argv], stdout=log, stderr=log)
    log.close()
    return launcher, out


def _kill_leftovers(pids: set[int]) -> None:
    for pid in pids:
        if running(pid):
            os.kill(pid, signal.SIGKILL)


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
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        _kill_leftovers(pids)


def test_sigterm_of_up_takes_the_orderly_shutdown(tmp_path: Path) -> None:
    launcher, out = start_up(tmp_path, "lifetime-term")
    pids: set[int] = set()
    try:
        pids = wait_for_children(launcher, UP_SERVICES, 120.0)
        launcher.send_signal(signal.SIGTERM)
        assert launcher.wait(timeout=60) == 130  # the same path as Ctrl-C
        assert not {p for p in pids if running(p)}
        summary = json.loads((out / "summary.json").read_text())  # the monitor drained and wrote it
        assert summary["config"]["rig"] == "lifetime-term"
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        _kill_leftovers(pids)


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
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        _kill_leftovers(pids)
