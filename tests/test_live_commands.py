"""Live commands (issue 20): scripts, the in-process runner, and a real rig operated over Zenoh queries."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from protocols.bus import Bus, Inbox
from protocols.control import send_command
from protocols.frames import CycleFrame, DriveState, ErrorCode, KnotFrame, ProtocolError
from protocols.keys import Axis, KeyKind, RigKeys
from protocols.node import NodeOptions
from protocols.zenoh_bus import ZenohBus
from services.experiments.scripted import operator_script, run_operator_experiment
from services.launcher.inproc import load_setup, simulate
from services.launcher.run_config import RunConfig, TimingMode, Transport
from services.launcher.script import ScriptCommand, load_script
from services.operator_cli import rig_status
from services.rc_trajectory.viapoints import default_via_points
from tests.faults_harness import RunHarness
from tests.helpers import free_port, rc_hil
from tests.test_streamer_commands import exact_control_points

WAIT_S = 60.0
KEYS = RigKeys("bench")  # the fault harness's rig


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


SCRIPT = """
[[command]]
cycle = 2
service = "trajectory"
command = "rc"
args = { on = true }

[[command]]
cycle = 6
service = "trajectory"
command = "rc"
args = { on = false }

[[command]]
cycle = 8
service = "trajectory"
command = "rc"
args = { on = true }

[[command]]
cycle = 8
service = "trajectory"
command = "gain"
args = { kp = 0.5 }
"""


def test_a_script_is_read_in_cycle_order(tmp_path: Path) -> None:
    script = load_script(write(tmp_path / "s.toml", SCRIPT))
    assert [(c.cycle, c.command) for c in script] == [(2, "rc"), (6, "rc"), (8, "rc"), (8, "gain")]
    assert script[3].request_args() == {"kp": 0.5, "cycle": 8}  # the trajectory schedules by cycle itself
    assert ScriptCommand(3, "controller", "acknowledge").request_args() == {}


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[[command]]\ncycle = -1\nservice = 'trajectory'\ncommand = 'rc'", "cycle must be an integer >= 0"),
        ("[[command]]\ncycle = 1\nservice = 'a/b'\ncommand = 'rc'", "service"),
        ("[[command]]\ncycle = 1\nservice = 'trajectory'", "command must be a non-empty string"),
        ("[[command]]\ncycle = 1\nservice = 't'\ncommand = 'rc'\nwhen = 3", "unknown field 'when'"),
        ("[[command]]\ncycle = 1\nservice = 't'\ncommand = 'rc'\nargs = { cycle = 2 }", "cycle field"),
        ("title = 'x'", "unknown top-level key"),
        ("[[command", "not TOML"),
    ],
)
def test_a_bad_script_is_refused_naming_the_problem(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        load_script(write(tmp_path / "bad.toml", text))
    with pytest.raises(ValueError, match="does not exist"):
        load_script(tmp_path / "missing.toml")


def inproc_config(tmp_path: Path, script: Path, cycles: int = 12) -> RunConfig:
    return RunConfig(
        out_dir=tmp_path / "run",
        mode=TimingMode.LOCKSTEP,
        transport=Transport.INPROC,
        cycles=cycles,
        ts_s=0.002,
        knot_span_s=0.1,
        rc_start_cycle=100,  # only the script switches RC on
        script_file=script,
    )


def test_in_process_script_switches_rc_on_off_and_lowers_the_gain_at_its_cycles(tmp_path: Path) -> None:
    config = inproc_config(tmp_path, write(tmp_path / "s.toml", SCRIPT))
    result = simulate(load_setup(config), config.total_samples, script=config.script())
    errors = [c.via_error_max_m for c in result.cycles]
    active = [c.rc_active for c in result.cycles]
    assert active == [False, False, True, True, True, True, False, False, True, True, True, True]
    no_rc = errors[1]
    assert errors[5] < 0.01 * no_rc  # learned in cycles 2..5: off at 6 leaves cycle 5 untouched
    # Off at 6 takes the correction away: cycle 7 is the no-RC loop again (to the plant's settling).
    assert errors[7] == pytest.approx(no_rc, rel=1e-3)
    # On again at 8 with Kp = 0.5: it learns again, more slowly than with Kp = 1 in cycles 2..
    assert errors[11] < 0.2 * no_rc
    assert errors[9] > errors[3]
    taken = [(e.command, e.effective_cycle, json.loads(e.args_json)) for e in result.commands]
    assert taken == [
        ("rc", 2, {"on": True, "cycle": 2}),
        ("rc", 6, {"on": False, "cycle": 6}),
        ("rc", 8, {"on": True, "cycle": 8}),
        ("gain", 8, {"kp": 0.5, "cycle": 8}),
    ]


def test_in_process_script_refusal_stops_the_run(tmp_path: Path) -> None:
    bad = write(
        tmp_path / "s.toml",
        "[[command]]\ncycle = 1\nservice = 'trajectory'\ncommand = 'gain'\nargs = {kp = -2}",
    )
    config = inproc_config(tmp_path, bad)
    with pytest.raises(ValueError, match="argument 'kp': must be > 0"):
        simulate(load_setup(config), config.total_samples, script=config.script())


# --------------------------------------------------------------------------------------------- over Zenoh
def client(rig: str, endpoint: str) -> Bus:
    options = NodeOptions.from_cli(rig, [endpoint], None, "client")
    return ZenohBus.open(options.session_settings(), rig)


def ctl(endpoint: str, rig: str, *words: str) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "services.cli", "ctl", *words, "--rig", rig, "--connect", endpoint]
    return subprocess.run(argv, capture_output=True, text=True, timeout=WAIT_S)


def wait_state(bus: Bus, keys: RigKeys, state: str) -> bool:
    """Whether drive A reports ``state`` within WAIT_S (from ``rc-hil status``'s snapshot)."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        drives = rig_status(bus, keys)["drives"]
        if drives.get("A", {}).get("state") == state:
            return True
    return False


def wait_cycle(inbox: Inbox, cycle: int, seen: list[CycleFrame]) -> None:
    deadline = time.monotonic() + WAIT_S
    while not any(f.cycle >= cycle for f in seen):
        assert time.monotonic() < deadline, f"no cycle frame {cycle} within {WAIT_S} s"
        message = inbox.recv(0.5)
        if message is not None:
            with contextlib.suppress(ProtocolError):
                seen.append(CycleFrame.decode(message.payload))


def test_a_running_rig_takes_live_commands_at_their_boundaries(tmp_path: Path) -> None:
    rig = "live"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    script = write(tmp_path / "s.toml", SCRIPT.split("[[command]]\ncycle = 6")[0])  # RC on at 2 only
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "services.cli", "up", "--mode", "lockstep", "--ts", "0.002"]
    argv += ["--knot-span", "0.1", "--cycles", "200", "--rc-start", "100", "--script", str(script)]
    argv += ["--rig", rig, "--router-listen", endpoint, "--grpc-port", "0", "--out", str(out)]
    log = (tmp_path / "up.log").open("w")
    launcher = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, text=True)
    keys = RigKeys(rig)
    try:
        deadline = time.monotonic() + WAIT_S
        bus: Bus | None = None
        while bus is None:
            assert launcher.poll() is None, (tmp_path / "up.log").read_text()
            try:
                bus = client(rig, endpoint)
            except Exception:
                assert time.monotonic() < deadline, "no router"
                time.sleep(0.2)
        cycles = bus.inbox([keys.cycle(Axis.A)])
        knots = bus.inbox([keys.knot(Axis.A)])
        seen: list[CycleFrame] = []
        wait_cycle(cycles, 0, seen)

        # Bad requests: refused with the reason, nothing changes.
        before = json.loads(send_command(bus, keys, "trajectory", "config").data_json)["live"]
        for service, command, args, reason in (
            ("trajectory", "gain", {"kp": float("nan")}, "must be finite"),
            ("trajectory", "gain", {"kp": -1}, "must be > 0"),
            ("trajectory", "via-points", {"via_points_m": [0.01, 0.02]}, "n = 20"),
            ("trajectory", "rc", {"on": True, "cycle": 0}, "already out"),
            ("controller", "acknowledge", {}, "no fault to acknowledge"),
        ):
            reply = send_command(bus, keys, service, command, args)
            assert not reply.taken and reason in reply.message, (command, reply.message)
        refused = ctl(endpoint, rig, "trajectory", "warp")  # the CLI: exit 1 and the reason
        assert refused.returncode == 1 and "unknown command 'warp'" in refused.stdout, refused.stdout
        after = json.loads(send_command(bus, keys, "trajectory", "config").data_json)["live"]
        assert after["gain"] == before["gain"] == 1.0 and after["via_points_m"] == before["via_points_m"]
        assert not any(c["command"] in ("gain", "via_points") for c in after["pending_changes"])
        gone = ctl(endpoint, rig, "nobody", "config", "--timeout", "1")
        assert gone.returncode == 3 and "no reply from 'nobody'" in gone.stderr

        # Reset while RC learns: every update of the reset cycle starts from p* again.
        wait_cycle(cycles, 3, seen)
        reset = ctl(endpoint, rig, "trajectory", "reset", "--json")
        assert reset.returncode == 0, reset.stdout + reset.stderr
        reset_cycle = json.loads(reset.stdout)["effective_cycle"]
        # Kp = 0.5 from the next boundary, by the one-argument shorthand.
        gain = ctl(endpoint, rig, "trajectory", "gain", "0.5", "--json")
        assert gain.returncode == 0, gain.stdout + gain.stderr
        gain_cycle = json.loads(gain.stdout)["effective_cycle"]
        assert gain_cycle >= reset_cycle
        wait_cycle(cycles, max(reset_cycle + 1, gain_cycle), seen)
        live = json.loads(send_command(bus, keys, "trajectory", "config").data_json)["live"]
        assert live["gain"] == 0.5
        ideal = np.asarray(live["ideal_control_points_m"])
        np.testing.assert_allclose(
            ideal, exact_control_points(np.asarray(default_via_points(20))), atol=1e-12
        )

        # Quick stop and resume drive A (the drive reports QUICK_STOP, then operates again). The stop lasts
        # over three periods: RC holds its update meanwhile (the axis stands still, its errors would wind
        # the control points up and trip the divergence stop), and resumes after it.
        stopped_after = max(f.cycle for f in seen)
        stopped = send_command(bus, keys, "controller", "quick-stop")
        assert stopped.taken and "quick stop from sample" in stopped.message
        again = send_command(bus, keys, "controller", "quick-stop")
        assert not again.taken and "already quick-stopped" in again.message
        assert wait_state(bus, keys, "QUICK_STOP")
        wait_cycle(cycles, stopped_after + 4, seen)
        resumed_after = max(f.cycle for f in seen)
        resumed = send_command(bus, keys, "controller", "resume")
        assert resumed.taken and "operation enabled again" in resumed.message
        assert wait_state(bus, keys, "OPERATION_ENABLED")

        # New via-points from a file (the same n, inside the stroke), and the status snapshot for scripts.
        via_file = write(
            tmp_path / "via.csv", "\n".join(str(0.9 * v + 0.005) for v in default_via_points(20))
        )
        moved = ctl(endpoint, rig, "trajectory", "via-points", "--via-points", str(via_file), "--json")
        assert moved.returncode == 0, moved.stdout + moved.stderr
        moved_cycle = json.loads(moved.stdout)["effective_cycle"]
        status = rc_hil("status", "--once", "--json", "--rig", rig, "--connect", endpoint, timeout_s=WAIT_S)
        assert status.returncode == 0, status.stderr
        snapshot = json.loads(status.stdout)
        assert {"emulator", "controller", "disturbance", "trajectory", "monitor"} <= set(snapshot["services"])
        assert (
            snapshot["drives"]["A"]["state"] == "OPERATION_ENABLED"
            and "via_error_max_m" in snapshot["last_cycle"]
        )
        wait_cycle(cycles, moved_cycle, seen)
        live = json.loads(send_command(bus, keys, "trajectory", "config").data_json)["live"]
        np.testing.assert_allclose(live["via_points_m"], [0.9 * v + 0.005 for v in default_via_points(20)])

        # RC off once it has learned the new via-points for two cycles: the correction goes, the error
        # returns towards the no-RC level from the boundary on.
        wait_cycle(cycles, moved_cycle + 2, seen)
        off = send_command(bus, keys, "trajectory", "rc", {"on": False})
        assert off.taken, off.message
        off_cycle = off.effective_cycle
        wait_cycle(cycles, off_cycle + 1, seen)

        updates: list[KnotFrame] = []
        while (message := knots.recv(0.0)) is not None:
            updates.append(KnotFrame.decode(message.payload))
        bus.close()
        launcher.send_signal(signal.SIGINT)  # as Ctrl-C: every service stops, the monitor writes the summary
        assert launcher.wait(timeout=WAIT_S) == 130, (tmp_path / "up.log").read_text()
    finally:
        if launcher.poll() is None:
            launcher.terminate()
            launcher.wait(timeout=WAIT_S)
        log.close()
    in_reset = [k for k in updates if k.cycle == reset_cycle and k.updated_index >= 0]
    assert in_reset and all(
        k.control_point_before_m == pytest.approx(ideal[k.updated_index]) for k in in_reset
    )
    before_reset = [k for k in updates if k.cycle == reset_cycle - 1 and k.updated_index >= 0]
    assert any(abs(k.control_point_before_m - ideal[k.updated_index]) > 1e-6 for k in before_reset)
    summary = json.loads((out / "summary.json").read_text())
    active = {c["index"]: c["rc_active"] for c in summary["cycles"]}
    held = [c for c in range(2, off_cycle) if not active[c]]
    marks = {"reset": reset_cycle, "quick stop": stopped_after, "resume": resumed_after, "rc off": off_cycle}
    why = (marks, [(c["index"], c["rc_active"], c["stable"]) for c in summary["cycles"]], summary["commands"])
    assert sorted(active) == list(range(len(active))), why
    assert not active[0] and not active[1] and not any(active[c] for c in active if c >= off_cycle), why
    # Held: the periods of the quick stop, one run of them, from the stop's period to the first clean one.
    assert held == list(range(held[0], held[-1] + 1)) and len(held) >= 3, why
    assert stopped_after < held[0] <= stopped_after + 2 and held[-1] <= resumed_after + 3, why
    assert summary["stable"], summary["stability_reason"]
    trajectory = summary["services"]["trajectory"]
    assert trajectory["drive_holds"] >= 1 and trajectory["drive_faults"] == 0, trajectory
    error = {c["index"]: c["via_error_max_m"] for c in summary["cycles"]}
    assert error[off_cycle + 1] > 3 * error[off_cycle - 1], (off_cycle, error)  # the learned part is gone
    commands = [(c["service"], c["command"]) for c in summary["commands"]]
    assert commands[0] == ("trajectory", "rc") and summary["commands"][0]["effective_cycle"] == 2
    assert ("trajectory", "reset") in commands and ("controller", "quick-stop") in commands
    assert ("trajectory", "via-points") in commands
    # Knot targets follow the new via-points from their cycle on, never within a cycle before it.
    old_via, new_via = default_via_points(20), [0.9 * v + 0.005 for v in default_via_points(20)]
    assert all(k.target_m == pytest.approx(old_via[k.knot]) for k in updates if k.cycle < moved_cycle)
    in_moved = [k for k in updates if k.cycle == moved_cycle]
    assert in_moved and all(k.target_m == pytest.approx(new_via[k.knot]) for k in in_moved)
    assert all(c["operator"] for c in summary["commands"])


def test_the_operator_experiment_writes_its_replayable_script_results_and_plot(tmp_path: Path) -> None:
    base = RunConfig(
        out_dir=tmp_path, transport=Transport.INPROC, cycles=6, rc_start_cycle=1, ts_s=0.002, knot_span_s=0.1
    )
    experiment = run_operator_experiment(base, tmp_path)
    # RC on at 1, off at 1 + round(0.6 * 5) = 4, on again at 6 with Kp = 0.5; 5 more cycles after that.
    assert [(c["command"], c["effective_cycle"]) for c in experiment.commands] == [
        ("rc", 1),
        ("rc", 4),
        ("rc", 6),
        ("gain", 6),
    ]
    assert experiment.rc_active == [False, True, True, True, False, False, True, True, True, True, True]
    errors = experiment.via_error_max_m
    no_rc = errors[1]  # cycle 0 holds the start-up transient
    assert errors[3] < 0.05 * no_rc and errors[5] > 0.5 * no_rc and errors[10] < 0.2 * errors[5]
    script, result, figure = experiment.files
    assert load_script(script) == operator_script(1, 6)  # the file replays as `rc-hil up --script`
    assert json.loads(result.read_text())["commands"] == experiment.commands
    assert figure.stat().st_size > 10_000 and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_live_acknowledge_brings_a_faulted_drive_back_without_a_restart(tmp_path: Path) -> None:
    """Drive B's command watchdog trips while the disturbance is stopped (SIGSTOP); once it runs again,
    `disturbance acknowledge` clears the fault and the drive operates again, the same process throughout."""
    with RunHarness(tmp_path / "run", lockstep_timeout_s=0.02) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.HEALTH))
        run.start_loop(observer)
        running = observer.wait_feedback(
            lambda r: r.seq > 1000 and r.state == DriveState.OPERATION_ENABLED, WAIT_S, "running", axis=Axis.B
        )
        pid = run.group.processes["disturbance"].pid
        bus = client("bench", run.endpoint)
        try:
            os.kill(pid, signal.SIGSTOP)
            try:
                fault = observer.wait_feedback(
                    lambda r: r.seq > running.seq and r.state == DriveState.ERROR,
                    WAIT_S,
                    "watchdog",
                    axis=Axis.B,
                )
            finally:
                os.kill(pid, signal.SIGCONT)
            assert fault.error_code == ErrorCode.COMMAND_WATCHDOG
            # The disturbance sees the latched fault in its feedback before it can acknowledge it.
            deadline = time.monotonic() + WAIT_S
            while not (reply := send_command(bus, KEYS, "disturbance", "acknowledge")).taken:
                assert time.monotonic() < deadline, reply.message
                time.sleep(0.05)
            assert "fault acknowledge from sample" in reply.message
            back = observer.wait_feedback(
                lambda r: r.seq > fault.seq and r.state == DriveState.OPERATION_ENABLED,
                WAIT_S,
                "back",
                axis=Axis.B,
            )
            assert back.error_code == 0
            health = observer.wait_health(
                "disturbance", lambda h: h.counters.get("fault_acknowledges_sent", 0) >= 1, WAIT_S, "ack"
            )
            assert health.pid == pid and health.status == "running"  # no restart
        finally:
            bus.close()
