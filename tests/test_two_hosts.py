"""Across machines (issue 21): a router per host, routers linked, the drive side apart from the control side.

Two network namespaces joined by a veth pair stand for the drive host (the emulator, where the drives are
wired) and the control host (monitor, disturbance, controller, trajectory); each runs its own router, the
control host's router links to the drive host's over the veth (``tests/netns_harness.py``). The commands
are the recipe in docs/real-drive.md ("Across machines"); every process is stopped by pid and both
namespaces are removed however a test ends. Skipped, with the reason, where namespaces cannot be made.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks.run_all import StealMeter
from protocols.credentials import CREDENTIALS_FILE_SUFFIX, ENV_CREDENTIALS
from protocols.frames import DriveState, ErrorCode
from services.launcher.run_config import RunConfig, TimingMode
from services.launcher.up import service_arguments, write_run_config
from tests.helpers import host_noise, rc_hil
from tests.netns_harness import (
    DRIVE_ROUTER,
    LOCAL_ROUTER,
    Host,
    TwoHosts,
    start_probe,
    start_split_rig,
    two_hosts_or_skip,
)

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess, pytest.mark.timeout(170)]


def up_options(rig: str, out: Path) -> list[str]:
    """The run options both hosts are given (they must agree): lockstep, 3 periods of 20 knots of 0.1 s,
    RC from period 1."""
    argv = ["--mode", "lockstep", "--cycles", "3", "--knot-span", "0.1", "--rc-start", "1"]
    return [*argv, "--rig", rig, "--grpc-port", "0", "--out", str(out)]


def test_split_rig_in_lockstep_converges_and_the_far_monitor_records_every_frame(tmp_path: Path) -> None:
    rig = "split"
    with two_hosts_or_skip(tmp_path) as hosts:
        # The recipe: on the drive host the emulator and a router listening on the link ...
        drive_out, control_out = tmp_path / "drive-run", tmp_path / "control-run"
        # ... on the control host the rest, its own router on loopback linked to the drive host's.
        start_split_rig(hosts, up_options(rig, drive_out), up_options(rig, control_out))
        codes = {
            name: wait_exit(hosts, host, name, 150.0) for host, name in (("control", "up"), ("drive", "up"))
        }
        assert codes == {"up": 0} or set(codes.values()) == {0}, (
            f"{codes}\ncontrol:\n{hosts.control.log('up')}\ndrive:\n{hosts.drive.log('up')}"
        )
    summary = json.loads((control_out / "summary.json").read_text())
    total = summary["config"]["total_samples"]
    assert total == 3 * 20 * 200 + 2 * 200  # three periods and the knot delay m = 2 (p = 3)
    assert summary["timing"]["samples"] == total
    # Every frame of the drive host, and every command going back to it, reached the far monitor.
    for key in ("drive/A/feedback", "drive/B/feedback", "drive/A/command", "drive/B/command"):
        entry = dict(summary["streams"][f"hil/{rig}/{key}"])
        # Lockstep re-publishes sample 0 every 0.1 s until both its commands came back (by design:
        # peers subscribe after going alive); across the hop the first answer may take longer than that.
        repeats = entry.pop("duplicates", 0)
        assert entry == {"received": total, "gaps": 0}, (key, entry)
        assert repeats == 0 if key.endswith("command") else repeats <= 10, (key, repeats)
    assert summary["rejected_frames"] == 0 and summary["stable"] is True
    errors = [c["via_error_max_m"] for c in summary["cycles"]]
    assert [c["index"] for c in summary["cycles"]] == [0, 1, 2]
    assert errors[2] < errors[0] / 10, errors  # RC from period 1: the via-point error falls
    drive_summary = json.loads((drive_out / "summary.json").read_text())
    assert set(drive_summary["services"]) == {"router", "emulator"}
    assert set(summary["services"]) >= {"router", "monitor", "disturbance", "controller", "trajectory"}


def wait_exit(hosts: TwoHosts, host: str, name: str, timeout_s: float) -> int:
    popen = getattr(hosts, host).processes[name]
    try:
        return popen.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise AssertionError(
            f"{host} {name} still running after {timeout_s} s:\n{getattr(hosts, host).log(name)}"
        ) from None


TS_S = 0.002
WATCHDOG_SAMPLES = 20  # the bench default: no command for 20 samples (40 ms) latches COMMAND_WATCHDOG


def by_hand_arguments(
    rig: str, out: Path, router: str, mode: TimingMode = TimingMode.REALTIME
) -> dict[str, list[str]]:
    """Each service's command line as ``rc-hil up`` builds it: real time at Ts = 2 ms, 0.1 s knots (a
    period of 1000 samples, 2 s), RC from period 1, every node a client of its own host's router."""
    config = RunConfig(
        out_dir=out,
        mode=mode,
        cycles=None,
        duration_s=3600.0,  # the test stops it
        ts_s=TS_S,
        knot_span_s=0.1,
        rc_start_cycle=1,
        router_listen=router,
        grpc_port=0,
        rig=rig,
        zenoh_mode="client",
        rt_priority="auto",
    )
    write_run_config(config)
    return service_arguments(config)


def test_split_rig_in_real_time_goes_safe_when_the_link_is_cut_and_recovers_after_an_acknowledge(
    tmp_path: Path,
) -> None:
    rig = "splitrt"
    taken = StealMeter()  # the hypervisor's share of the CPUs over the real-time part
    with two_hosts_or_skip(tmp_path) as hosts:
        drive_args = by_hand_arguments(rig, tmp_path / "drive-run", DRIVE_ROUTER)
        control_args = by_hand_arguments(rig, tmp_path / "control-run", LOCAL_ROUTER)
        realtime = ["--rt-priority", "auto"]  # each router is on the control path, as the services are
        hosts.drive.router("router", ["--listen", DRIVE_ROUTER, *realtime])
        hosts.control.router("router", ["--listen", LOCAL_ROUTER, "--connect", DRIVE_ROUTER, *realtime])
        probe = start_probe(hosts.drive, "probe", tmp_path / "probe.jsonl", rig, DRIVE_ROUTER)
        probe.wait_for(lambda e: e["type"] == "ready", 30.0, "the probe on the drive host")
        for name in ("monitor", "disturbance", "controller", "trajectory"):
            hosts.control.rc_hil(name, control_args[name])
        # The control host's services, seen alive from the drive host: the link carries their health.
        for name in ("monitor", "disturbance", "controller", "trajectory"):
            probe.wait_for(
                lambda e, n=name: e["type"] == "health" and e["service"] == n, 60.0, f"{name} health"
            )
        hosts.drive.rc_hil("emulator", drive_args["emulator"])

        def state(axis: str, wanted: DriveState, after: int = 0, timeout_s: float = 30.0) -> int:
            index, _ = probe.wait_for(
                lambda e: e["type"] == "state" and e["axis"] == axis and e["state"] == wanted,
                timeout_s,
                f"drive {axis} {wanted.name}",
                after,
            )
            return index

        running = max(state("A", DriveState.OPERATION_ENABLED), state("B", DriveState.OPERATION_ENABLED))
        # Real time holds across the hop: over two periods (4 s) nearly every command slot is met.
        _, before = probe.wait_for(
            lambda e: (
                e["type"] == "health" and e["service"] == "emulator" and e["counters"]["samples"] >= 2500
            ),
            60.0,
            "two periods of real time",
            running,
        )
        counters = before["counters"]
        slots = 2 * counters["samples"]
        noise = host_noise(taken)
        if noise is None:
            assert counters["missed_a"] + counters["missed_b"] <= 0.05 * slots, counters
        # A fault here names its cause (drive, seq, state, error code) and the host's share of the CPUs.
        early = [
            (e["axis"], e["seq"], e["state"], e["error_code"]) for e in probe.poll() if e["type"] == "state"
        ]
        assert counters["faults_a"] == 0 and counters["faults_b"] == 0, (counters, early, noise)
        assert probe.poll()[-1]["type"] != "state" or probe.poll()[-1]["state"] != DriveState.ERROR

        # Pull the cable for 1 s: no command reaches the drives, whose watchdogs latch, current zero.
        cut = len(probe.poll())
        hosts.link_down()
        cut_at = time.monotonic()
        fault_a = state("A", DriveState.ERROR, cut, 5.0)
        fault_b = state("B", DriveState.ERROR, cut, 5.0)
        safe_within_s = time.monotonic() - cut_at
        time.sleep(max(0.0, 1.0 - (time.monotonic() - cut_at)))  # the outage itself, not a wait for an event
        hosts.link_up()
        events = probe.poll()
        for index in (fault_a, fault_b):
            assert events[index]["error_code"] == ErrorCode.COMMAND_WATCHDOG, events[index]
            assert events[index]["current_ma"] == 0 == events[index]["demand_current_ma"], events[index]
        assert safe_within_s < 1.0, safe_within_s  # safe while the link was still down
        _, counted = probe.wait_for(
            lambda e: (
                e["type"] == "health"
                and e["service"] == "emulator"
                and e["counters"]["faults_a"] >= 1
                and e["counters"]["faults_b"] >= 1
            ),
            30.0,
            "the faults counted",
            cut,
        )
        # Latched: nothing moves the drives again until an acknowledge (the controllers restarted with
        # --acknowledge-fault, as an operator would after checking the bench).
        back = len(probe.poll())
        hosts.control.stop(["controller", "disturbance"])
        hosts.control.rc_hil("controller", [*control_args["controller"], "--acknowledge-fault"])
        hosts.control.rc_hil("disturbance", [*control_args["disturbance"], "--acknowledge-fault"])
        state("A", DriveState.OPERATION_ENABLED, back, 60.0)
        state("B", DriveState.OPERATION_ENABLED, back, 60.0)
        operating = len(probe.poll())
        _, recovered = probe.wait_for(
            lambda e: e["type"] == "health" and e["service"] == "emulator",
            30.0,
            "health after the recovery",
            operating,
        )
        _, after = probe.wait_for(
            lambda e: (
                e["type"] == "health"
                and e["service"] == "emulator"
                and e["counters"]["samples"] >= recovered["counters"]["samples"] + 1500
            ),
            60.0,
            "three seconds of loop after the recovery",
            operating,
        )
        # Which drive state each change after the acknowledge reached, with its error code: a second fault
        # names its cause in the failure message.
        changes = [
            (e["axis"], e["seq"], e["state"], e["error_code"])
            for e in probe.poll()[back:]
            if e["type"] == "state"
        ]
        assert after["counters"]["faults_a"] == counted["counters"]["faults_a"], (after["counters"], changes)
        assert after["counters"]["faults_b"] == counted["counters"]["faults_b"], (after["counters"], changes)
        assert not any(
            e["type"] == "state" and e["state"] == DriveState.ERROR for e in probe.poll()[operating:]
        )
        acknowledged = probe.health("controller")[-1]
        assert acknowledged["counters"]["fault_acknowledges_sent"] >= 1, acknowledged
        trajectory = probe.health("trajectory")[-1]
        assert trajectory["counters"]["drive_faults"] >= 1 and trajectory["status"] == "running", trajectory
        for host in (hosts.drive, hosts.control):
            for name in host.processes:
                assert host.alive(name), f"{name} exited:\n{host.log(name)}"
    if noise is not None:  # all of the above held; only the miss bound before the cut was not measured
        pytest.skip(noise)


PROBE_SESSION = """
import sys
from protocols.bus import StreamClass
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus
import zenoh
endpoint, rig, key, count = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
try:
    bus = ZenohBus.open(resolve_settings([endpoint], None, "client"), rig)
except zenoh.ZError as exc:
    print("refused:", exc)
    raise SystemExit(3)
with bus:
    if count:
        publisher = bus.publisher(key, StreamClass.CONTROL)
        publisher.wait_matched(10.0)
        for _ in range(count):
            publisher.put(b"\\xc1 not a frame")
        bus.alive_services(timeout_s=0.5)  # a round trip through the router: the puts went out first
print("connected")
"""


def session_in(
    host: Host, endpoint: str, rig: str, env: dict[str, str], key: str = "", count: int = 0
) -> int:
    """Open a client session in ``host`` with ``env``'s credentials (and put ``count`` bad frames on
    ``key``); its exit status: 0 connected, 3 refused."""
    result = subprocess.run(
        host.argv([sys.executable, "-c", PROBE_SESSION, endpoint, rig, key, str(count)]),
        capture_output=True,
        text=True,
        timeout=60,
        env={k: v for k, v in {**os.environ, **env}.items() if not k.startswith("RC_HIL_ZENOH_") or k in env},
        cwd=Path(__file__).resolve().parent.parent,
    )
    assert result.returncode in (0, 3), result.stdout + result.stderr
    return result.returncode


@pytest.mark.parametrize("tls", [False, True], ids=["password", "mutual-tls"])
def test_secure_split_rig_authenticated_link_acl_on_both_routers_and_strangers_refused(
    tmp_path: Path, tls: bool
) -> None:
    rig = "splitsec"
    secrets_dir = tmp_path / "secrets"
    drive_router, local_router = DRIVE_ROUTER, LOCAL_ROUTER
    if tls:  # every link TLS with a certificate of the split's CA, the routers' link too
        drive_router, local_router = (e.replace("tcp/", "tls/", 1) for e in (DRIVE_ROUTER, LOCAL_ROUTER))
    split = ["security", "split", "--out", str(secrets_dir), "--drive-router", drive_router, "--rig", rig]
    split += ["--tls"] if tls else []
    made = rc_hil(*split)
    assert made.returncode == 0, made.stderr

    def identity(host: str, service: str) -> dict[str, str]:
        path = secrets_dir / host / f"{service}{CREDENTIALS_FILE_SUFFIX}"
        return {ENV_CREDENTIALS: str(path), "RC_HIL_ZENOH_MODE": "client"}

    with two_hosts_or_skip(tmp_path) as hosts:
        mode = TimingMode.LOCKSTEP
        drive_args = by_hand_arguments(rig, tmp_path / "drive-run", drive_router, mode)
        control_args = by_hand_arguments(rig, tmp_path / "control-run", local_router, mode)
        hosts.drive.router("router", ["--config", str(secrets_dir / "drive" / "router.json5")])
        hosts.control.router("router", ["--config", str(secrets_dir / "control" / "router.json5")])
        probe = start_probe(
            hosts.drive, "probe", tmp_path / "probe.jsonl", rig, drive_router, identity("drive", "launcher")
        )
        probe.wait_for(lambda e: e["type"] == "ready", 30.0, "the probe on the drive host")
        for name in ("monitor", "disturbance", "controller", "trajectory"):
            hosts.control.rc_hil(name, control_args[name], identity("control", name))
        for name in ("monitor", "disturbance", "controller", "trajectory"):
            probe.wait_for(
                lambda e, n=name: e["type"] == "health" and e["service"] == n, 60.0, f"{name} health"
            )
        hosts.drive.rc_hil("emulator", drive_args["emulator"], identity("drive", "emulator"))
        # The loop runs through both access lists: the drive operates, the far monitor records.
        probe.wait_for(
            lambda e: (
                e["type"] == "state" and e["axis"] == "A" and e["state"] == DriveState.OPERATION_ENABLED
            ),
            60.0,
            "drive A in operation",
        )
        _, running = probe.wait_for(
            lambda e: (
                e["type"] == "health" and e["service"] == "emulator" and e["counters"]["samples"] >= 2000
            ),
            60.0,
            "2000 samples through the secured link",
        )
        probe.wait_for(
            lambda e: (
                e["type"] == "health" and e["service"] == "monitor" and e["counters"]["frames_in"] >= 1000
            ),
            60.0,
            "the far monitor recording",
        )
        assert running["counters"]["faults_a"] == 0 and running["counters"]["rejected_a"] == 0

        # Strangers are refused by either router: no credentials, or a wrong password.
        stranger = {"RC_HIL_ZENOH_USER": "monitor", "RC_HIL_ZENOH_PASSWORD": "not-the-password"}
        for host, endpoint in ((hosts.drive, drive_router), (hosts.control, local_router)):
            assert session_in(host, endpoint, rig, {}) == 3, host.namespace
            assert session_in(host, endpoint, rig, stranger) == 3, host.namespace
        # The drive router does not let the control host's link put what none of its services may:
        # bad frames on drive A's command key from the monitor's identity never reach the emulator,
        # the same from the controller's identity do (and are refused there, counted).
        command_a = f"hil/{rig}/drive/A/command"
        assert (
            session_in(hosts.control, local_router, rig, identity("control", "monitor"), command_a, 50) == 0
        )
        assert (
            session_in(hosts.control, local_router, rig, identity("control", "controller"), command_a, 1) == 0
        )
        _, refused = probe.wait_for(
            lambda e: (
                e["type"] == "health" and e["service"] == "emulator" and e["counters"]["rejected_a"] >= 1
            ),
            30.0,
            "the controller's bad frame at the emulator",
        )
        _, later = probe.wait_for(
            lambda e: (
                e["type"] == "health"
                and e["service"] == "emulator"
                and e["counters"]["samples"] > refused["counters"]["samples"] + 500
            ),
            30.0,
            "more samples",
        )
        assert later["counters"]["rejected_a"] == 1, later["counters"]
        # And the other way: the drive host's launcher identity may not command drive A either.
        assert session_in(hosts.drive, drive_router, rig, identity("drive", "launcher"), command_a, 50) == 0
        _, last = probe.wait_for(
            lambda e: (
                e["type"] == "health"
                and e["service"] == "emulator"
                and e["counters"]["samples"] > later["counters"]["samples"] + 500
            ),
            30.0,
            "more samples",
        )
        assert last["counters"]["rejected_a"] == 1, last["counters"]
