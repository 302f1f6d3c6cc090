"""``--rt-priority``: parsing, the per-service offsets, and what a process really gets from the kernel."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from protocols.realtime import AUTO_BASE_PRIORITY, RtPriority, make_realtime, realtime_permitted
from services.launcher.run_config import RunConfig, TimingMode
from services.launcher.up import LaunchError, resolve_rt_priority, service_arguments

ROOT = Path(__file__).resolve().parents[1]
IS_ROOT = os.geteuid() == 0


def test_parse_accepts_auto_off_and_priorities_and_names_the_option_otherwise() -> None:
    assert RtPriority.parse("auto") == RtPriority(AUTO_BASE_PRIORITY, auto=True)
    assert RtPriority.parse("off") == RtPriority.parse("0") == RtPriority.parse(0) == RtPriority()
    assert RtPriority.parse(" 12 ") == RtPriority(12)
    for bad in ("-1", "100", "fast", "1.5"):
        with pytest.raises(ValueError, match="rt_priority"):
            RtPriority.parse(bad)
    for setting in (RtPriority.parse("auto"), RtPriority(7), RtPriority()):
        assert RtPriority.parse(setting.cli_value()) == setting


def test_services_get_the_base_plus_their_offset_answers_above_the_trajectory() -> None:
    setting = RtPriority(10)
    assert setting.for_service("emulator") == 13 == setting.for_service("bridge-a")
    assert setting.for_service("controller") == setting.for_service("disturbance") == 12
    assert setting.for_service("trajectory") == 11 and setting.for_service("monitor") == 10
    assert RtPriority(98).for_service("emulator") == 99, "capped at the top of the range"
    assert RtPriority().for_service("emulator") == 0


def _sleeper() -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])


@pytest.mark.skipif(not IS_ROOT, reason="SCHED_FIFO needs root or CAP_SYS_NICE")
def test_make_realtime_puts_every_thread_of_a_process_under_sched_fifo() -> None:
    child = _sleeper()
    try:
        assert make_realtime(child.pid, 11)
        for tid in os.listdir(f"/proc/{child.pid}/task"):
            assert os.sched_getscheduler(int(tid)) == os.SCHED_FIFO
            assert os.sched_getparam(int(tid)).sched_priority == 11
    finally:
        child.kill()
        child.wait()
    assert not make_realtime(child.pid, 11), "a process that is gone is not made real-time"
    assert realtime_permitted()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER, "the permission probe leaves this process as it was"


_UNPRIVILEGED = textwrap.dedent(
    """
    import json, logging, os, resource, sys
    from protocols.node import apply_rt_priority
    from protocols.realtime import RealtimeRefusedError, RtPriority, realtime_permitted
    # Imports first (the interpreter may live where nobody cannot read), then become nobody: no
    # CAP_SYS_NICE and no RLIMIT_RTPRIO.
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    os.setgroups([]); os.setgid(65534); os.setuid(65534)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    out = {"permitted": realtime_permitted(), "auto": apply_rt_priority("emulator", RtPriority.parse("auto"))}
    try:
        apply_rt_priority("emulator", RtPriority(10))
        out["explicit"] = "granted"
    except RealtimeRefusedError as exc:
        out["explicit"] = str(exc)
    out["policy"] = os.sched_getscheduler(0)
    print(json.dumps(out))
    """
)


@pytest.mark.skipif(not IS_ROOT, reason="dropping to an unprivileged user needs root")
def test_without_the_capability_auto_warns_once_and_an_explicit_priority_is_refused() -> None:
    result = subprocess.run(
        [sys.executable, "-c", _UNPRIVILEGED], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["permitted"] is False and out["auto"] == 0 and out["policy"] == os.SCHED_OTHER
    assert "CAP_SYS_NICE" in out["explicit"] and "--rt-priority 10" in out["explicit"]
    warnings = [line for line in result.stderr.splitlines() if "rt-priority auto" in line]
    assert len(warnings) == 1 and "CAP_SYS_NICE" in warnings[0]


def test_launcher_runs_lockstep_at_normal_priority_under_auto_and_tells_the_children(tmp_path: Path) -> None:
    lockstep = RunConfig(out_dir=tmp_path, mode=TimingMode.LOCKSTEP, rt_priority=RtPriority.parse("auto"))
    assert resolve_rt_priority(lockstep) == RtPriority()
    realtime = RunConfig(out_dir=tmp_path, mode=TimingMode.REALTIME, rt_priority=RtPriority.parse("auto"))
    resolved = resolve_rt_priority(realtime)
    assert resolved == (RtPriority(AUTO_BASE_PRIORITY) if realtime_permitted() else RtPriority())
    explicit = RunConfig(out_dir=tmp_path, mode=TimingMode.LOCKSTEP, rt_priority=RtPriority(20))
    if realtime_permitted():
        assert resolve_rt_priority(explicit) == RtPriority(20)
    else:
        with pytest.raises(LaunchError, match="CAP_SYS_NICE"):
            resolve_rt_priority(explicit)
    arguments = service_arguments(RunConfig(out_dir=tmp_path, rt_priority=RtPriority(20)))
    for name, argv in arguments.items():
        i = argv.index("--rt-priority")
        assert argv[i + 1] == "20", name
