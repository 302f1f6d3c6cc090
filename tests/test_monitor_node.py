"""Monitor node: records a stream to .rrd + summary.json, restarts into a new file of the same recording,
and runs as ``rc-hil monitor`` over real Zenoh against a fake publisher process."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from protocols import Axis, ControlWord, CycleFrame, DriveCommand, DriveFeedback, KnotFrame, RigKeys, Setpoint
from protocols.bus import InprocBus, InprocNetwork, publisher_for
from protocols.node import NodeOptions, StopFlag
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus
from services.monitor.core import MonitorConfig
from services.monitor.node import MonitorNodeConfig, run
from tests.helpers import SUMMARY_KEYS, free_port, rc_hil, rrd_rows

KEYS = RigKeys("bench")
TS_NS = 500_000
TRACE_FIELDS = {"sample", "setpoint_m", "position_m", "knot_cycle", "knot_index", "knot_error_m"}


def loop_frames(k: int, skip_feedback_a: frozenset[int] = frozenset()) -> list[tuple[str, bytes]]:
    frames: list[tuple[str, object]] = []
    if k not in skip_feedback_a:
        frames.append((KEYS.feedback(Axis.A), DriveFeedback(k, k * TS_NS, 0, 8, 0, 0, k, 10, 12)))
    frames += [
        (KEYS.feedback(Axis.B), DriveFeedback(k, k * TS_NS, 0, 8, 0, 0, k, -10, -12)),
        (KEYS.setpoint(Axis.A), Setpoint(k + 1, (k + 1) * 1e-6, 0.0, k // 400, k >= 400)),
        (KEYS.command(Axis.A), DriveCommand(k, int(ControlWord.operate()), 100, None)),
        (KEYS.command(Axis.B), DriveCommand(k, int(ControlWord.operate()), -100, None)),
    ]
    if k % 20 == 0:
        i = (k // 20) % 20
        frames.append((KEYS.knot(Axis.A), KnotFrame(k // 400, i, k, 0.1, 0.1, 0.0, i, 0.1, 0.1, k >= 400)))
    if k % 400 == 399:
        frames.append((KEYS.cycle(Axis.A), CycleFrame(k // 400, 1e-3, 5e-4, 2e-3, k >= 400, True, "")))
    return [(key, frame.encode()) for key, frame in frames]


def run_inproc(
    out_dir: Path, samples: range, skip: frozenset[int] = frozenset(), grpc_port: int | None = None
) -> dict:
    """Run the node on an in-memory bus in a thread, publish ``samples``, stop it, return the summary."""
    network = InprocNetwork()
    stop = StopFlag()
    config = MonitorNodeConfig(out_dir=out_dir, grpc_port=grpc_port, run_config={"degree": 3})
    thread = threading.Thread(
        target=run,
        args=(config,),
        kwargs={"bus": InprocBus("bench", network), "stop": stop, "install_signals": False},
        daemon=True,
    )
    thread.start()
    publisher_bus = InprocBus("bench", network)
    deadline = time.monotonic() + 10
    while "monitor" not in publisher_bus.alive_services():
        assert time.monotonic() < deadline, "monitor never became alive"
        time.sleep(0.01)
    publishers = {}
    for k in samples:
        for key, payload in loop_frames(k, skip):
            if key not in publishers:
                publishers[key] = publisher_for(publisher_bus, key)
            publishers[key].put(payload)
    for publisher in publishers.values():
        getattr(publisher, "flush", lambda: None)()
    stop.set("test")
    thread.join(timeout=20)
    assert not thread.is_alive()
    return json.loads((out_dir / "summary.json").read_text())


def test_node_records_everything_and_writes_the_summary(tmp_path: Path) -> None:
    summary = run_inproc(tmp_path, range(2000), skip=frozenset({500, 501}))
    assert summary.keys() >= SUMMARY_KEYS
    assert summary["config"]["degree"] == 3
    assert summary["config"]["monitor"]["out_dir"] == str(tmp_path)
    assert summary["streams"][KEYS.feedback(Axis.A)] == {"received": 1998, "gaps": 2, "gap_events": 1}
    assert summary["streams"][KEYS.command(Axis.B)] == {"received": 2000, "gaps": 0}
    assert [c["index"] for c in summary["cycles"]] == [0, 1, 2, 3, 4]
    assert summary["rejected_frames"] == 0
    assert summary["services"]["monitor"]["pid"] == os.getpid()
    assert summary["recordings"] == ["recording.rrd"]
    # trace.npz carries the fields of the launcher's RunTrace (docs/architecture.md).
    with np.load(tmp_path / summary["trace"]) as trace:
        assert set(trace.files) == TRACE_FIELDS
        expected = [k for k in range(1, 2000) if k not in (500, 501)]
        assert trace["sample"].tolist() == expected
        np.testing.assert_allclose(trace["setpoint_m"], np.array(expected) * 1e-6, rtol=0, atol=1e-18)
        np.testing.assert_allclose(trace["position_m"], np.array(expected) * 1e-6, rtol=0, atol=1e-18)
        assert trace["knot_index"].tolist() == [(k // 20) % 20 for k in range(0, 2000, 20)]
        assert trace["knot_cycle"].tolist() == [k // 400 for k in range(0, 2000, 20)]
        assert trace["knot_error_m"].shape == (100,)
    rows = rrd_rows(tmp_path / "recording.rrd")
    assert rows["axis_A/feedback/position_mm"] == 1998
    assert rows["axis_A/setpoint/position_mm"] == 2000
    assert rows["axis_A/knot/error_um"] == 100
    assert rows["axis_A/cycle/via_error_max_um"] == 5


def test_restarted_node_continues_the_same_recording_in_a_new_file(tmp_path: Path) -> None:
    first = run_inproc(tmp_path, range(1000))
    second = run_inproc(tmp_path, range(1000, 1500))
    assert second["recording_id"] == first["recording_id"]
    assert second["recordings"] == ["recording.rrd", "recording-2.rrd"]
    entries = [rr.chunk.RrdReader(tmp_path / name).recordings()[0] for name in second["recordings"]]
    assert {(e.application_id, e.recording_id) for e in entries} == {("rc-hil", first["recording_id"])}
    assert rrd_rows(tmp_path / "recording-2.rrd")["axis_A/feedback/position_mm"] == 500


def test_node_moves_the_live_stream_off_a_busy_port(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        summary = run_inproc(tmp_path, range(300), grpc_port=port)
    assert summary["live_stream"].startswith("rerun+http://127.0.0.1:")
    assert summary["live_stream"] != f"rerun+http://127.0.0.1:{port}/proxy"
    assert rrd_rows(tmp_path / "recording.rrd")["axis_A/setpoint/position_mm"] == 300


def test_node_config_is_validated(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="rig"):
        MonitorNodeConfig(out_dir=tmp_path, node=NodeOptions(rig="other"), monitor=MonitorConfig(rig="bench"))
    with pytest.raises(ValueError, match="grpc_port"):
        MonitorNodeConfig(out_dir=tmp_path, viewer="web", grpc_port=None)
    with pytest.raises(ValueError, match="samples"):
        MonitorNodeConfig(out_dir=tmp_path, samples=0)


def test_check_config_prints_the_effective_configuration(tmp_path: Path) -> None:
    result = rc_hil("monitor", "--out", str(tmp_path), "--check-config", "--ts", "0.001", check=True)
    config = json.loads(result.stdout)
    assert config["core"]["period_ns"] == 1_000_000
    assert config["out_dir"] == str(tmp_path)
    bad = rc_hil("monitor", "--ts", "-1", "--check-config")
    assert bad.returncode != 0
    assert "--ts" in bad.stderr
    assert config["live_rate_hz"] == 0.0  # every sample live by default
    thin = rc_hil("monitor", "--out", str(tmp_path), "--check-config", "--live-rate", "50", check=True)
    assert json.loads(thin.stdout)["live_rate_hz"] == 50.0
    bad_rate = rc_hil("monitor", "--live-rate", "-1", "--check-config")
    assert bad_rate.returncode != 0 and "live_rate_hz must be finite and >= 0" in bad_rate.stderr


def _stop(process: subprocess.Popen[bytes]) -> int | None:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            return process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)
            return None
    return process.returncode


@pytest.mark.multiprocess
def test_rc_hil_monitor_over_zenoh_counts_a_fake_publishers_stream(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    monitor_log = (tmp_path / "monitor.log").open("wb")
    monitor = subprocess.Popen(
        [
            sys.executable, "-m", "services.cli", "monitor",
            "--out", str(tmp_path / "run"), "--connect", endpoint, "--grpc-port", str(free_port()),
            "--samples", "3000",
        ],
        stdout=monitor_log,
        stderr=subprocess.STDOUT,
        env=env,
    )  # fmt: skip
    bus = None
    try:
        bus = ZenohBus.open(resolve_settings([endpoint]), "bench")
        deadline = time.monotonic() + 30
        while "monitor" not in bus.alive_services(timeout_s=0.5):
            assert monitor.poll() is None, (tmp_path / "monitor.log").read_text()
            assert time.monotonic() < deadline, "monitor never became alive"
        publishers = {}
        skipped = frozenset({1000, 2000, 2001})
        for k in range(3000):
            for key, payload in loop_frames(k, skipped):
                if key not in publishers:
                    publishers[key] = publisher_for(bus, key)
                publishers[key].put(payload)
            if k == 1500:
                publishers[KEYS.feedback(Axis.A)].put(b"\xc1garbage")
            if k % 20 == 0:
                time.sleep(0.001)  # real time would be 10 ms per 20 samples; this is faster
        for publisher in publishers.values():
            getattr(publisher, "flush", lambda: None)()
        # The last feedback A was sample 2999: the monitor stops by itself (--samples 3000).
        assert monitor.wait(timeout=60) == 0, (tmp_path / "monitor.log").read_text()
    finally:
        if bus is not None:
            bus.close()
        _stop(monitor)
        _stop(router)
        monitor_log.close()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary.keys() >= SUMMARY_KEYS
    streams = summary["streams"]
    assert streams[KEYS.feedback(Axis.B)] == {"received": 3000, "gaps": 0}
    assert streams[KEYS.feedback(Axis.A)]["received"] == 2997
    assert streams[KEYS.feedback(Axis.A)]["gaps"] == 3
    assert streams[KEYS.feedback(Axis.A)]["rejected"] == {"malformed": 1}
    assert summary["rejected_frames"] == 1
    assert streams[KEYS.command(Axis.A)] == {"received": 3000, "gaps": 0}
    assert summary["stop_reason"] == "samples"
    rows = rrd_rows(tmp_path / "run" / "recording.rrd")
    assert rows["axis_A/feedback/position_mm"] == 2997
    assert rows["axis_B/command/demand_current_a"] == 3000


def _start_monitor(out_dir: Path, endpoint: str, log: Path) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "services.cli", "monitor", "--out", str(out_dir), "--connect", endpoint]
    with log.open("ab") as out:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(
            [*argv, "--grpc-port", str(free_port())], stdout=out, stderr=subprocess.STDOUT
        )


def _wait_alive(bus: ZenohBus, process: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + 30
    while "monitor" not in bus.alive_services(timeout_s=0.5):
        assert process.poll() is None, log.read_text()
        assert time.monotonic() < deadline, "monitor never became alive"


@pytest.mark.multiprocess
def test_monitor_killed_leaves_a_readable_rrd_and_its_restart_continues_the_recording(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    run_dir, log = tmp_path / "run", tmp_path / "monitor.log"
    first = _start_monitor(run_dir, endpoint, log)
    second = None
    bus = None
    try:
        bus = ZenohBus.open(resolve_settings([endpoint]), "bench")
        _wait_alive(bus, first, log)
        publishers = {}

        def publish(samples: range) -> None:
            for k in samples:
                for key, payload in loop_frames(k):
                    if key not in publishers:
                        publishers[key] = publisher_for(bus, key)
                    publishers[key].put(payload)
                if k % 20 == 0:
                    time.sleep(0.001)
            for publisher in publishers.values():
                getattr(publisher, "flush", lambda: None)()

        publish(range(2000))
        time.sleep(1.5)  # the monitor's on-disk file may trail by up to a second: this is that promise
        first.kill()
        first.wait(timeout=10)
        rows = rrd_rows(run_dir / "recording.rrd")
        assert rows["axis_A/feedback/position_mm"] == 2000
        second = _start_monitor(run_dir, endpoint, log)
        _wait_alive(bus, second, log)
        publish(range(2000, 3000))
        assert _stop(second) == 0, log.read_text()
    finally:
        if bus is not None:
            bus.close()
        _stop(first)
        if second is not None:
            _stop(second)
        _stop(router)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["recordings"] == ["recording.rrd", "recording-2.rrd"]
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")  # the killed monitor's file
        (first_entry,) = rr.chunk.RrdReader(run_dir / "recording.rrd").recordings()
    assert summary["recording_id"] == first_entry.recording_id
    assert rrd_rows(run_dir / "recording-2.rrd")["axis_A/feedback/position_mm"] == 1000
    assert summary["streams"][KEYS.feedback(Axis.A)] == {"received": 1000, "gaps": 0}
