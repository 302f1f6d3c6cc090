"""The whole loop through drive bridges: emulator (LinUDP, both axes) <- two bridges -> Zenoh <- rc-hil up.

Every part is its own OS process, as against a real drive: ``rc-hil router``, ``rc-hil emulator
--linudp-port-a/-b`` (the drives, on loopback UDP), ``rc-hil bridge linudp --axis A`` and ``--axis B``, and
``rc-hil up --no-emulator --connect`` (controller, disturbance, trajectory, monitor). Real time, so the
loop runs at Ts = 2 ms (not 0.5 ms) with drive watchdogs of 2 s: this 2-core box is shared. Measured
here: it passes at load averages up to ~8; at 12-18 (other engineers' suites) scheduling stalls of
30-150 ms skip bridge cycles, lose via-points and can fault the drive (I2t, stroke), and it may fail.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from protocols import ControlWord, DriveCommand, DriveState, ErrorCode, StatusWord
from services.bridge.core import LINK_LOST_ERROR_CODE, BridgeConfig, BridgeCore
from services.bridge.endpoint import DriveReading

TS_S = 0.002
KNOT_SPAN_S = 0.1
CYCLES = 4
WATCHDOG_SAMPLES = 1000  # 2 s at 2 ms: stalls of 0.5 s were seen on this box under load

BENCH_TOML = f"""\
period_ns = {round(TS_S * 1e9)}

# The drive's own position-stream PD (plant_emulator.linudp_face: ~20 Hz, critically damped) is set for a
# 1 kg axis; the default bench became 3.5 kg for the paper's T = 0.05 s divergence, on which that PD is
# underdamped and RC through the bridges' latency diverges at T = 0.1 s. This test is about the bridges.
[axis]
moving_mass_kg = 1.0

[drive_a]
watchdog_samples = {WATCHDOG_SAMPLES}

[drive_b]
watchdog_samples = {WATCHDOG_SAMPLES}

# The load is a spring only: drive B's emulated damper is itself a current loop through bridge B, and its
# velocity, differenced across the seq gaps a stall leaves, turned it into a destabilising push.
[disturbance.load]
model = "spring_damper"
stiffness_n_per_m = 500.0
damping_n_s_per_m = 0.0
"""


RUN = int(ControlWord.SWITCH_ON | ControlWord.VOLTAGE_ENABLE | ControlWord.QUICK_STOP_N)
RUN |= int(ControlWord.ENABLE_OPERATION | ControlWord.ABORT_N)


def reading(position_counts: int) -> DriveReading:
    state = int(DriveState.OPERATION_ENABLED)
    return DriveReading(int(StatusWord.OPERATION_ENABLED), state, 0, 0, position_counts, 0, 0)


def test_bridge_seq_counts_cycles_so_the_trajectory_keeps_real_time() -> None:
    core = BridgeCore(BridgeConfig(lost_after_samples=5))
    published = []
    # Cycles 0..9: the drive misses cycles 3 and 4, the node overruns past cycles 7 and 8.
    for k in range(10):
        if k in (7, 8):
            continue
        if k == 9:
            core.skip(2)
        core.demand()
        fb = core.on_reading(None if k in (3, 4) else reading(k), t_ns=k)
        if fb is not None:
            published.append(fb.seq)
    assert published == [0, 1, 2, 5, 6, 9]
    assert core.counters()["skipped"] == 2 and core.counters()["missed_replies"] == 2
    # A command may answer only a published seq: 8 was never published, 6 is on time, 9 newest.
    core.on_command(DriveCommand(seq=10, control_word=RUN, demand_current_ma=1))
    assert core.counters()["rejected"] == 1
    core.on_command(DriveCommand(seq=9, control_word=RUN, demand_current_ma=2))
    assert core.demand().demand_current_ma == 2 and core.counters()["late"] == 0


def test_drive_link_lost_is_the_named_error_code() -> None:
    assert LINK_LOST_ERROR_CODE == ErrorCode.DRIVE_LINK_LOST == 0xB001
    core = BridgeCore(BridgeConfig(lost_after_samples=2))
    for k in range(2):
        core.on_reading(None, k)
    fb = core.on_reading(reading(0), 2)
    assert fb is not None and fb.error_code == ErrorCode.DRIVE_LINK_LOST and fb.state == DriveState.ERROR


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def rc_hil(*argv: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *argv]


class Processes:
    """Children of one test, each in its own process group, always ended (SIGTERM, then SIGKILL)."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.children: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        log = (self.logs / f"{name}.log").open("wb")
        child = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        self.children[name] = child
        return child

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    def stop_all(self) -> None:
        for child in self.children.values():
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10.0
        for child in self.children.values():
            try:
                child.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait(timeout=5.0)


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    logs = tmp_path / "logs"
    logs.mkdir()
    group = Processes(logs)
    try:
        yield group
    finally:
        group.stop_all()


def wait_for_line(group: Processes, name: str, text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in group.log(name):
            return
        if group.children[name].poll() is not None:
            raise AssertionError(f"{name} exited:\n{group.log(name)}")
        time.sleep(0.05)
    raise AssertionError(f"{name} did not print {text!r} in {timeout_s} s:\n{group.log(name)}")


@pytest.mark.slow
@pytest.mark.multiprocess
def test_up_without_emulator_converges_through_two_linudp_bridges(
    processes: Processes, tmp_path: Path
) -> None:
    # Position-stream: drive A's own position loop runs inside the emulated drive, as on a real drive, so
    # scheduling stalls of the shared box delay set-points only. In current mode the loop itself runs
    # through the bridge and a stall holds a current for its length: tried here, runs hit the stroke
    # limit after 20-500 ms stalls (see the README); current mode through the bridge is covered by
    # tests/test_bridge_emulator.py's closed loop.
    drive_control = "position-stream"
    router = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    bench = tmp_path / "bench.toml"
    bench.write_text(BENCH_TOML)
    ports = {"A": free_port(socket.SOCK_DGRAM), "B": free_port(socket.SOCK_DGRAM)}
    connect = ["--connect", router]
    processes.start("router", rc_hil("router", "--listen", router))
    processes.start(
        "emulator",
        rc_hil(
            "emulator",
            *connect,
            "--config",
            str(bench),
            "--command-mode",
            drive_control,
            "--linudp-port-a",
            str(ports["A"]),
            "--linudp-port-b",
            str(ports["B"]),
        ),
    )
    wait_for_line(processes, "emulator", "linudp face ready", 60.0)
    for axis, port in ports.items():
        mode = drive_control if axis == "A" else "current"  # the disturbance drive always takes currents
        processes.start(
            f"bridge-{axis}",
            rc_hil(
                "bridge",
                "linudp",
                *connect,
                "--axis",
                axis,
                "--drive-address",
                "127.0.0.1",
                "--drive-port",
                str(port),
                "--master-host",
                "127.0.0.1",
                "--master-port",
                "0",
                "--ts-us",
                str(TS_S * 1e6),
                "--command-mode",
                mode,
                "--command-timeout-samples",
                str(WATCHDOG_SAMPLES),
                "--lost-after-samples",
                str(WATCHDOG_SAMPLES),
            ),
        )
    out = tmp_path / "run"
    # rc-hil up waits (bounded by --drive-wait) for both bridges' feedback before starting anything.
    up = processes.start(
        "up",
        rc_hil(
            "up",
            "--no-emulator",
            *connect,
            "--drive-control",
            drive_control,
            "--drive-wait",
            "60",
            "--mode",
            "realtime",
            "--config",
            str(bench),
            "--ts",
            repr(TS_S),
            "--knot-span",
            repr(KNOT_SPAN_S),
            "--cycles",
            str(CYCLES),
            "--rc-start",
            "1",
            "--out",
            str(out),
            "--grpc-port",
            "0",
        ),
    )
    try:
        code = up.wait(timeout=300)
    except subprocess.TimeoutExpired:
        pytest.fail(f"rc-hil up did not finish:\n{processes.log('up')}")
    assert code == 0, processes.log("up")
    for name in ("emulator", "bridge-A", "bridge-B"):
        assert processes.children[name].poll() is None, f"{name} died:\n{processes.log(name)}"
    summary = json.loads((out / "summary.json").read_text())
    cycles = summary["cycles"]
    errors_um = [round(c["via_error_max_m"] * 1e6, 1) for c in cycles]
    rms_um = [round(c["via_error_rms_m"] * 1e6, 1) for c in cycles]
    print(f"via error per cycle [um]: max {errors_um}, rms {rms_um}")
    assert [c["index"] for c in cycles][:CYCLES] == list(range(CYCLES)), errors_um
    assert not cycles[0]["rc_active"] and cycles[CYCLES - 1]["rc_active"]
    assert summary["stable"] is True, summary["stability_reason"]
    # RC off leaves the drive's lag and its static error against the spring: several mm at T = 0.1 s.
    assert rms_um[0] > 1000.0, rms_um
    # Margins for a loaded box. In memory at this Ts the RMS falls 4.3 mm -> 15 um in 4 cycles; here the
    # bridges' cycle jitter and skipped cycles (a 2 ms sample at ~0.3 m/s is 0.6 mm) set a floor of
    # 0.4-4 mm depending on the load: RC must cut the RMS by 40 % at its best cycle and keep it down.
    assert min(rms_um[1:CYCLES]) < 0.6 * rms_um[0], rms_um
    assert rms_um[CYCLES - 1] < 0.7 * rms_um[0], rms_um
    # The largest via error of one cycle is one knot's: a single stalled bridge cycle sets it (CI saw
    # max 4.7 -> 5.9 -> 2.2 -> 5.3 mm while the RMS fell 1.8 -> 0.6 mm), so it is compared at RC's best
    # cycle; the RMS bounds above check that the error stays down.
    assert min(errors_um[1:CYCLES]) < errors_um[0], errors_um
    for service in ("controller", "disturbance", "trajectory", "monitor"):
        assert service in summary["services"], sorted(summary["services"])
    for name in ("bridge-a", "bridge-b"):  # the bridges' health reaches the run summary too
        health = summary["services"][name]
        assert health["frames_out"] > 0 and health["drive_replies"] > 0, health
        print(name, health["figures"], {k: health[k] for k in ("drive_timeouts", "skipped_cycles")})


@pytest.mark.multiprocess
def test_up_without_emulator_fails_clearly_when_no_drive_answers(tmp_path: Path) -> None:
    started = time.monotonic()
    result = subprocess.run(
        rc_hil(
            "up",
            "--no-emulator",
            "--drive-wait",
            "2",
            "--router-listen",
            f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}",
            "--out",
            str(tmp_path / "run"),
            "--grpc-port",
            "0",
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert "no drive feedback on hil/bench/drive/A/feedback, hil/bench/drive/B/feedback" in result.stderr
    assert "rc-hil bridge linudp" in result.stderr
    assert time.monotonic() - started < 60.0
