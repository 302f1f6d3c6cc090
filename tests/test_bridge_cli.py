"""``rc-hil bridge linudp``: configuration check and a real process against the emulator's LinUDP face."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from plant_emulator.config import EmulatorConfig
from plant_emulator.emulator import PlantEmulator
from plant_emulator.linudp_face import LinUdpFace, LinUdpFaceConfig, run_realtime
from protocols import Axis, DriveFeedback
from protocols.node import NodeOptions
from protocols.router import RouterSettings, open_router
from protocols.zenoh_bus import ZenohBus

BRIDGE = [sys.executable, "-m", "services.cli", "bridge", "linudp"]


def test_check_config_prints_the_effective_configuration() -> None:
    args = [*BRIDGE, "--drive-address", "192.0.2.7", "--command-mode", "position-stream", "--ts-us", "1000"]
    result = subprocess.run([*args, "--check-config"], capture_output=True, text=True, timeout=60, check=True)
    config = json.loads(result.stdout)
    assert config["service"] == "bridge-a"
    assert config["period_s"] == pytest.approx(0.001)
    assert config["endpoint"]["link"] == {
        "drive_host": "192.0.2.7",
        "drive_port": 49360,
        "master_host": "0.0.0.0",
        "master_port": 41136,
        "timeout_s": pytest.approx(0.001),
    }
    assert config["endpoint"]["mode"] == config["bridge"]["mode"] == "position-stream"


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [("--command-mode", "torque", "torque"), ("--demand-current-channel", "5", "demand_current_channel")],
)
def test_bad_options_are_named(flag: str, value: str, message: str) -> None:
    args = [*BRIDGE, "--drive-address", "127.0.0.1", flag, value, "--check-config"]
    result = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert message in result.stderr


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.multiprocess
def test_bridge_process_serves_feedback_and_exits_on_sigint() -> None:
    router_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = open_router(RouterSettings((router_endpoint,)))
    emulator = PlantEmulator(EmulatorConfig(period_ns=2_000_000))
    face = LinUdpFace(LinUdpFaceConfig(ports={Axis.A: 0}))
    face.open()
    stop = threading.Event()
    stepping = threading.Thread(target=run_realtime, args=(emulator, face, stop), daemon=True)
    stepping.start()
    bus = ZenohBus.open(NodeOptions(connect=(router_endpoint,)).session_settings(env={}))
    inbox = bus.inbox([bus.keys.feedback(Axis.A)])
    host, port = face.address(Axis.A)
    args = [
        *BRIDGE,
        "--drive-address", host, "--drive-port", str(port),
        "--master-host", "127.0.0.1", "--master-port", "0", "--ts-us", "2000", "--connect", router_endpoint,
    ]  # fmt: skip
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seqs = []
        deadline = time.monotonic() + 30
        while len(seqs) < 20 and time.monotonic() < deadline:
            message = inbox.recv(0.5)
            if message is not None:
                seqs.append(DriveFeedback.decode(message.payload).seq)
        assert len(seqs) == 20, "no feedback from the bridge process"
        assert seqs == sorted(seqs)
        process.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        _out, err = process.communicate(timeout=10)
        assert process.returncode == 0, err
        assert time.monotonic() - t0 < 2.5
    finally:
        if process.poll() is None:
            process.kill()
        process.communicate(timeout=5)
        inbox.close()
        bus.close()
        stop.set()
        stepping.join(timeout=5)
        face.close()
        router.close()
