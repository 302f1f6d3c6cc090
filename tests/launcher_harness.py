"""Real ``rc-hil up`` launchers for tests: start one on its own rig and free port, follow its children.

Children are read from ``/proc/<launcher>/task/*/children`` and checked by pid in ``/proc`` (a zombie
counts as gone: it runs nothing and only waits to be reaped).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.helpers import free_port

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


def up_argv(out: Path, rig: str, router_listen: str, cycles: int = 200) -> list[str]:
    """``rc-hil up`` in lockstep with 50 ms knots on rig ``rig``, its router on ``router_listen``."""
    argv = ["up", "--mode", "lockstep", "--cycles", str(cycles), "--knot-span", "0.05", "--rig", rig]
    return [*argv, "--router-listen", router_listen, "--grpc-port", "0", "--out", str(out)]


def start_up(
    tmp_path: Path, rig: str, cycles: int = 200, router_listen: str | None = None
) -> tuple[subprocess.Popen[bytes], Path]:
    """Start :func:`up_argv` (a free router port by default); the launcher and its run directory.

    Its output goes to ``<tmp_path>/<rig>.log``.
    """
    out = tmp_path / rig
    listen = router_listen if router_listen is not None else f"tcp/127.0.0.1:{free_port()}"
    argv = up_argv(out, rig, listen, cycles)
    log = (tmp_path / f"{rig}.log").open("wb")
    launcher = subprocess.Popen([sys.executable, "-m", "services.cli", *argv], stdout=log, stderr=log)
    log.close()
    return launcher, out


def kill_leftovers(pids: set[int]) -> None:
    """SIGKILL whichever of ``pids`` still runs (clean-up after a failed assertion)."""
    for pid in pids:
        if running(pid):
            os.kill(pid, signal.SIGKILL)


def stop(launcher: subprocess.Popen[bytes], pids: set[int]) -> None:
    """End ``launcher`` and what it started, however the test went."""
    if launcher.poll() is None:
        launcher.kill()
        launcher.wait()
    kill_leftovers(pids)
