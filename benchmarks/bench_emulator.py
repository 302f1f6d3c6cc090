"""Plant emulator figures: pure step cost, and real-time / lockstep timing over real Zenoh on loopback.

Run: ``.venv/bin/python -m benchmarks.bench_emulator [--seconds 5]``. Prints one JSON object.

The Zenoh part starts an embedded router on a free port, ``rc-hil emulator`` as a separate process, and
answers every feedback pair from this process (drive sequencing, a PD current for A, zero for B), so
the figures include a real command path: wake-up jitter, feedback-published ->
command-received latency, late and missed commands.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from plant_emulator.config import EmulatorConfig
from plant_emulator.emulator import PlantEmulator
from protocols.bus import StreamClass
from protocols.frames import ControlWord, DriveCommand, DriveFeedback
from protocols.keys import Axis, RigKeys
from protocols.router import RouterSettings, open_router
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus
from services.drive.sequencer import DriveSequencer

ROOT = Path(__file__).resolve().parents[1]
KEYS = RigKeys("bench")


def step_cost_us(substeps: int, samples: int = 20_000) -> float:
    """Mean wall time of one ``PlantEmulator.step`` with both drives enabled and commanded."""
    emulator = PlantEmulator(EmulatorConfig(substeps=substeps))
    operate = int(ControlWord.operate())
    commands = [
        {Axis.A: [DriveCommand(k - 1, operate, 500, None)], Axis.B: [DriveCommand(k - 1, operate, 0, None)]}
        if k
        else {}
        for k in range(samples)
    ]
    start = time.perf_counter()
    for k in range(samples):
        emulator.step(commands[k], k * 500_000)
    return (time.perf_counter() - start) / samples * 1e6


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _answer(bus: ZenohBus, stop: threading.Event) -> None:
    inbox = bus.inbox([KEYS.feedback(Axis.A), KEYS.feedback(Axis.B)])
    publishers = {axis: bus.publisher(KEYS.command(axis), StreamClass.CONTROL) for axis in (Axis.A, Axis.B)}
    sequencers = {Axis.A: DriveSequencer(), Axis.B: DriveSequencer()}
    previous_m = 0.0
    try:
        while not stop.is_set():
            message = inbox.recv(0.2)
            if message is None:
                continue
            axis = Axis.A if message.key == KEYS.feedback(Axis.A) else Axis.B
            frame = DriveFeedback.decode(message.payload)
            word = sequencers[axis].control_word(frame.state)
            current = 0
            if axis is Axis.A and DriveSequencer.current_allowed(frame.state):
                # PD towards 50 mm on the position of A: keeps the axis inside the stroke.
                q_m = frame.position_counts * 1e-6
                force_n = 400.0 * (0.05 - q_m) - 20.0 * (q_m - previous_m) / 500e-6
                previous_m = q_m
                current = round(force_n / 17.0 * 1000)
            publishers[axis].put(DriveCommand(frame.seq, word, current, None).encode())
    finally:
        inbox.close()


def zenoh_run(mode: str, seconds: float, config: str | None = None) -> dict[str, Any]:
    """Run ``rc-hil emulator --mode MODE`` for ``seconds`` of samples against this process's answers."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_router(RouterSettings((endpoint,)))
    stop = threading.Event()
    try:
        with ZenohBus.open(resolve_settings([endpoint]), "bench") as bus:
            thread = threading.Thread(target=_answer, args=(bus, stop), daemon=True)
            thread.start()
            samples = round(seconds / 500e-6)
            args = ["--connect", endpoint, "--mode", mode, "--samples", str(samples)]
            if config is not None:
                args += ["--config", config]
            started = time.monotonic()
            result = subprocess.run(
                [sys.executable, "-m", "services.cli", "emulator", *args],
                capture_output=True,
                text=True,
                timeout=120 + 10 * seconds,
                cwd=ROOT,
                check=True,
            )
            elapsed_s = time.monotonic() - started
            stop.set()
            thread.join(timeout=5.0)
    finally:
        router.close()
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    summary["wall_s_including_startup"] = round(elapsed_s, 2)
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds", type=float, default=5.0, help="Duration of each Zenoh run (sample time)."
    )
    parser.add_argument("--config", default=None, help="Emulator TOML passed to rc-hil emulator --config.")
    args = parser.parse_args()
    with open("/proc/loadavg") as handle:
        load = handle.read().split()[:3]
    report = {
        "load_average_1_5_15": load,
        "step_cost_us": {str(n): round(step_cost_us(n), 1) for n in (5, 10, 20)},
        "realtime": zenoh_run("realtime", args.seconds, args.config),
        "lockstep": zenoh_run("lockstep", args.seconds, args.config),
    }
    print(json.dumps(report, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
