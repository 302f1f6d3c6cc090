"""Cost of the wire contract: frame encode/decode per type, and Zenoh round trips per QoS choice.

Run ``.venv/bin/python -m benchmarks.bench_protocols`` (``--quick`` for a short run). It prints

1. encode and decode time per frame type (best of 5 repeats of timeit, in µs per call);
2. a two-process ping-pong over an embedded router on a free loopback port: this process publishes a
   ``DriveCommand`` on the command key, a child process answers each with a ``DriveFeedback``; round
   trip p50/p99 for several publisher QoS settings, with and without a concurrent flood of monitor
   (knot) frames, plus how many of the flood frames arrived (DROP vs BLOCK for the monitor stream).
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
import timeit
from collections.abc import Callable
from pathlib import Path

import zenoh

from protocols import (
    Axis,
    ControlWord,
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    DriveState,
    HealthFrame,
    HealthStatus,
    KnotFrame,
    Setpoint,
    decode_any,
)
from protocols.bus import StreamClass
from protocols.router import RouterSettings, open_router
from protocols.session import resolve_settings
from protocols.zenoh_bus import DEFAULT_QOS, QosSettings, ZenohBus

ROOT = Path(__file__).resolve().parents[1]


def _self(*args: str) -> list[str]:
    """This benchmark as a child process in another role (run from the root: ``-m`` finds the package)."""
    return [sys.executable, "-m", "benchmarks.bench_protocols", *args]


P = zenoh.Priority
CC = zenoh.CongestionControl

QOS_CHOICES: dict[str, QosSettings] = {
    "zenoh-default (DATA, DROP, batched)": QosSettings(P.DATA, CC.DROP, express=False),
    "REAL_TIME, BLOCK, batched": QosSettings(P.REAL_TIME, CC.BLOCK, express=False),
    "REAL_TIME, BLOCK, express (chosen)": DEFAULT_QOS[StreamClass.CONTROL],
}
MONITOR_CHOICES: dict[str, QosSettings] = {
    "monitor DATA_LOW, DROP": QosSettings(P.DATA_LOW, CC.DROP, express=True),
    "monitor DATA_LOW, BLOCK (chosen)": DEFAULT_QOS[StreamClass.MONITOR],
}


def sample_frames() -> dict[str, object]:
    return {
        "DriveFeedback": DriveFeedback(
            123456, 1_700_000_000_000_000_000, 0x1013, DriveState.OPERATION_ENABLED, 0, 0, -123456, 1500, 1520
        ),
        "DriveCommand": DriveCommand(123456, int(ControlWord.operate()), -1500),
        "Setpoint": Setpoint(123457, 0.0123456789, -0.25, 12, True),
        "KnotFrame": KnotFrame(12, 3, 123456, 0.01, 0.0099, 1e-4, 5, 0.0101, 0.0102, True),
        "CycleFrame": CycleFrame(12, 1e-4, 5e-5, 2e-4, True, True, ""),
        "HealthFrame": HealthFrame(
            "controller",
            4242,
            1_700_000_000_000_000_000,
            HealthStatus.RUNNING,
            {
                "frames_in": 123456,
                "frames_out": 123455,
                "rejected_frames": 0,
                "late_inputs": 3,
                "missing_inputs": 1,
            },
            {"latency_p50_us": 120.5, "latency_p99_us": 410.0},
        ),
    }


def best_us(fn: Callable[[], object], number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def bench_codec(number: int) -> None:
    print(f"frame codec (best of 5 x {number} calls, CPython {sys.version.split()[0]})")
    print(f"  {'frame':<14}{'bytes':>6}{'encode us':>11}{'decode us':>11}{'decode_any':>11}{'enc+dec':>9}")
    for name, frame in sample_frames().items():
        data = frame.encode()  # type: ignore[attr-defined]
        cls = type(frame)
        enc = best_us(frame.encode, number)  # type: ignore[attr-defined]
        dec = best_us(lambda cls=cls, data=data: cls.decode(data), number)
        any_ = best_us(lambda data=data: decode_any(data), number)
        print(f"  {name:<14}{len(data):>6}{enc:>11.2f}{dec:>11.2f}{any_:>11.2f}{enc + dec:>9.2f}")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def pong(endpoint: str, qos_name: str, mode: str) -> None:
    """Child: answer every command with a feedback frame on the same QoS; count knot frames."""
    qos = {StreamClass.CONTROL: QOS_CHOICES[qos_name], StreamClass.MONITOR: DEFAULT_QOS[StreamClass.MONITOR]}
    bus = ZenohBus.open(resolve_settings([endpoint], None, mode, env={}), "bench", qos)
    try:
        keys = bus.keys
        commands = bus.inbox([keys.command(Axis.A)])
        knots = bus.inbox([keys.knot(Axis.A)])
        reply = bus.publisher(keys.feedback(Axis.A), StreamClass.CONTROL)
        knot_count = [0]

        def drain() -> None:
            while knots.recv(None) is not None:
                knot_count[0] += 1

        threading.Thread(target=drain, daemon=True).start()
        bus.declare_alive("pong")
        while True:
            message = commands.recv(None)
            if message is None:
                break
            command = DriveCommand.decode(message.payload)
            if command.seq == END_SEQ:  # end marker: report the knot count in timestamp_ns, then stop
                reply.put(DriveFeedback(END_SEQ, knot_count[0], 0, 0, 0, 0, 0, 0, 0).encode())
                break
            reply.put(DriveFeedback(command.seq, time.time_ns(), 0x1013, 8, 0, 0, -1234, 1500, 1520).encode())
    finally:
        bus.close()


def flood(endpoint: str, monitor_name: str, rate_hz: int) -> None:
    """Child: publish knot frames at ``rate_hz`` in 2 ms bursts until stdin closes; print the count."""
    qos = {
        StreamClass.CONTROL: DEFAULT_QOS[StreamClass.CONTROL],
        StreamClass.MONITOR: MONITOR_CHOICES[monitor_name],
    }
    bus = ZenohBus.open(resolve_settings([endpoint], None, "peer", env={}), "bench", qos)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    sent = 0
    try:
        publisher = bus.publisher(bus.keys.knot(Axis.A), StreamClass.MONITOR)
        knot = sample_frames()["KnotFrame"].encode()  # type: ignore[attr-defined]
        burst = max(1, rate_hz // 500)
        next_t = time.monotonic()
        while not stop.is_set():
            for _ in range(burst):
                publisher.put(knot)
            sent += burst
            next_t += 0.002
            stop.wait(max(0.0, next_t - time.monotonic()))
        time.sleep(0.2)  # let the last batch leave: closing a session drops frames still batched
    finally:
        bus.close()
        print(sent, flush=True)


END_SEQ = 0xFFFF_FFFF


def ping_pong(
    endpoint: str, qos_name: str, monitor_name: str | None, n: int, rate_hz: int, mode: str
) -> tuple[float, float, int, str]:
    """One run: (p50 us, p99 us, lost round trips, knot delivery text)."""
    child = subprocess.Popen(_self("--pong", endpoint, qos_name, mode), cwd=ROOT)
    flooder = None
    bus = ZenohBus.open(
        resolve_settings([endpoint], None, mode, env={}),
        "bench",
        {**DEFAULT_QOS, StreamClass.CONTROL: QOS_CHOICES[qos_name]},
    )
    try:
        keys = bus.keys
        replies = bus.inbox([keys.feedback(Axis.A)])
        command = bus.publisher(keys.command(Axis.A), StreamClass.CONTROL)
        deadline = time.monotonic() + 20
        while "pong" not in bus.alive_services(0.5):
            if time.monotonic() > deadline:
                raise RuntimeError("pong process did not come up")
        while True:  # until the pong's subscriber is matched: first reply
            command.put(DriveCommand(0, 0, 0).encode())
            if replies.recv(0.05) is not None:
                break
        while replies.recv(0.05) is not None:
            pass
        if monitor_name:
            flooder = subprocess.Popen(
                _self("--flood", endpoint, monitor_name, str(rate_hz)),
                cwd=ROOT,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
            )
            time.sleep(1.0)  # let the flood reach its steady rate before measuring
        rtts: list[float] = []
        lost = 0
        for seq in range(1, n + 1):
            t0 = time.perf_counter_ns()
            command.put(DriveCommand(seq, 0, 0).encode())
            while True:
                message = replies.recv(1.0)
                if message is None:
                    lost += 1
                    break
                if DriveFeedback.decode(message.payload).seq == seq:
                    rtts.append((time.perf_counter_ns() - t0) / 1000)
                    break
        sent_knots = -1
        if flooder is not None:
            out, _ = flooder.communicate("", timeout=20)
            sent_knots = int(out.strip() or -1)
            time.sleep(0.5)  # let the last knots drain to the pong
        command.put(DriveCommand(END_SEQ, 0, 0).encode())
        received_knots = -1
        while (message := replies.recv(5.0)) is not None:
            frame = DriveFeedback.decode(message.payload)
            if frame.seq == END_SEQ:
                received_knots = frame.timestamp_ns
                break
    finally:
        bus.close()
        for proc in (child, flooder):
            if proc is None:
                continue
            try:
                proc.wait(timeout=10)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
    q = statistics.quantiles(rtts, n=100)
    flood_text = f"{received_knots}/{sent_knots}" if monitor_name else ""
    return q[49], q[98], lost, flood_text


RUNS: list[tuple[str, str, str | None, str]] = [
    # (label, control QoS, monitor QoS of a concurrent knot flood or None, session mode)
    ("control zenoh-default, peer", "zenoh-default (DATA, DROP, batched)", None, "peer"),
    ("control REAL_TIME BLOCK batched, peer", "REAL_TIME, BLOCK, batched", None, "peer"),
    ("control chosen, peer", "REAL_TIME, BLOCK, express (chosen)", None, "peer"),
    ("control chosen, client (via router)", "REAL_TIME, BLOCK, express (chosen)", None, "client"),
    (
        "control zenoh-default + flood, monitor DROP",
        "zenoh-default (DATA, DROP, batched)",
        "monitor DATA_LOW, DROP",
        "peer",
    ),
    (
        "control chosen + flood, monitor DROP",
        "REAL_TIME, BLOCK, express (chosen)",
        "monitor DATA_LOW, DROP",
        "peer",
    ),
    (
        "control chosen + flood, monitor BLOCK (chosen)",
        "REAL_TIME, BLOCK, express (chosen)",
        "monitor DATA_LOW, BLOCK (chosen)",
        "peer",
    ),
]


def bench_zenoh(n: int, rate_hz: int, repeats: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(RouterSettings((endpoint,)))
    results: dict[str, list[tuple[float, float, int, str]]] = {label: [] for label, *_ in RUNS}
    try:
        print(
            f"\nZenoh ping-pong: 2 processes + embedded router on {endpoint}; {n} round trips per run, "
            f"{repeats} interleaved rounds, {os.cpu_count()} CPUs; flood: 3rd process, {rate_hz} knots/s"
        )
        for _ in range(repeats):  # interleaved, so a load change on the shared box hits every setting alike
            for label, control, monitor, mode in RUNS:
                results[label].append(ping_pong(endpoint, control, monitor, n, rate_hz, mode))
    finally:
        router.close()
    print(f"  {'setting':<50}{'p50 us (runs)':>24}{'p99 us (runs)':>28}  lost  knots arrived/sent")
    for label, runs in results.items():
        p50 = "/".join(f"{r[0]:.0f}" for r in runs)
        p99 = "/".join(f"{r[1]:.0f}" for r in runs)
        knots = " ".join(r[3] for r in runs)
        print(f"  {label:<50}{p50:>24}{p99:>28}  {sum(r[2] for r in runs):>4}  {knots}")
    print("  medians:")
    for label, runs in results.items():
        print(
            f"  {label:<50} p50 {statistics.median(r[0] for r in runs):7.0f} us"
            f"  p99 {statistics.median(r[1] for r in runs):7.0f} us"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer iterations")
    parser.add_argument("--pong", nargs=3, metavar=("ENDPOINT", "QOS", "MODE"), help=argparse.SUPPRESS)
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds of every setting")
    parser.add_argument("--flood", nargs=3, metavar=("ENDPOINT", "QOS", "RATE"), help=argparse.SUPPRESS)
    parser.add_argument("--codec-only", action="store_true", help="only the frame codec costs")
    parser.add_argument("--flood-rate", type=int, default=20_000, help="monitor frames per second")
    args = parser.parse_args()
    if args.pong:
        pong(*args.pong)
        return 0
    if args.flood:
        flood(args.flood[0], args.flood[1], int(args.flood[2]))
        return 0
    bench_codec(2_000 if args.quick else 20_000)
    if not args.codec_only:
        bench_zenoh(300 if args.quick else 2_000, args.flood_rate, 1 if args.quick else args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
