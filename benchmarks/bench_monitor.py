"""CPU use of the monitor on a synthetic 2 kHz stream of every key (target: < 25 % of one core).

Run ``.venv/bin/python -m benchmarks.bench_monitor`` (``--seconds 10`` by default). Measurements:

1. ``core``: in this process, the stream as the monitor receives it (the control frames in the record
   batches their publishers send, ``protocols.bus.publisher_for`` on an in-memory bus, made before the
   run) paced in real time at 1/Ts through ``MonitorCore.step`` (decode, accounting, batching) into
   ``RerunSink`` (file + hosted gRPC server). CPU = process CPU time (all threads, Rerun's included) over
   wall time; the pacing loop's own cost is included, so it is an upper bound.
2. ``zenoh``: ``rc-hil router`` and ``rc-hil monitor`` as separate processes; this process publishes the
   same stream over Zenoh the way the services do (``protocols.bus.publisher_for``: each control frame
   on its key, and batched on its record key, which is what the monitor subscribes to). CPU = the monitor
   process's utime + stime (``/proc/<pid>/stat``) over the
   publishing time; the frame counts come from its ``summary.json``.
3. ``chunks`` (untimed, may run on a busy box): the same stream through ``MonitorCore`` into ``RerunSink``
   on a simulated clock (``t = k * Ts``, unpaced): the file's chunks and rows per chunk, read back with
   Rerun's reader, and the live stream's (one chunk per block the core emits). ``core`` and ``zenoh``
   also report the chunks of the file they wrote.
4. ``zenoh-floor``: the same, with a child that only takes every message of the monitored keys from the
   protocols inbox: the cost of receiving the stream in Python at all, which the monitor cannot go below.

Per sample the stream holds feedback A and B, set-point A, commands A and B and the drives' timing rows (7
frames); a knot frame every
N = T/Ts samples (T = 0.25 s), a cycle frame every n = 20 knots, and 6 health frames every 0.5 s.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from benchmarks.bench_loop import process_cpu_s
from protocols import (
    Axis,
    ControlWord,
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    DriveState,
    DriveTiming,
    HealthFrame,
    KnotFrame,
    RigKeys,
    Setpoint,
    decode_any,
)
from protocols.bus import InprocBus, publisher_for
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus
from services.monitor.core import MonitorConfig, MonitorCore
from services.monitor.rerun_sink import RerunSink, default_blueprint

KEYS = RigKeys("bench")
SERVICES = ("emulator", "controller", "disturbance", "trajectory", "router", "launcher")
_SETTLE_S = 0.5


def synthetic_stream(
    samples: int, period_ns: int, knot_samples: int = 500, n: int = 20
) -> list[list[tuple[str, bytes]]]:
    """Encoded frames of each sample, in publication order."""
    rng = np.random.default_rng(0)
    noise = rng.integers(-3, 4, size=samples)
    operate = int(ControlWord.operate())
    health_every = max(1, round(0.5e9 / period_ns))
    out = []
    for k in range(samples):
        t_ns = k * period_ns
        position = int(50_000 * np.sin(2 * np.pi * k / (n * knot_samples))) + int(noise[k])
        frames: list[tuple[str, object]] = [
            (
                KEYS.feedback(Axis.A),
                DriveFeedback(k, t_ns, 0x37, DriveState.OPERATION_ENABLED, 0, 0, position, 800, 810),
            ),
            (
                KEYS.feedback(Axis.B),
                DriveFeedback(k, t_ns, 0x37, DriveState.OPERATION_ENABLED, 0, 0, position, -90, -95),
            ),
            (KEYS.setpoint(Axis.A), Setpoint(k + 1, position * 1e-6, 0.01, k // (n * knot_samples), True)),
            (KEYS.command(Axis.A), DriveCommand(k, operate, 810, None)),
            (KEYS.command(Axis.B), DriveCommand(k, operate, -95, None)),
            (KEYS.timing(Axis.A), DriveTiming(k, 20_000 + int(noise[k]) * 1000, False, 0)),
            (KEYS.timing(Axis.B), DriveTiming(k, 21_000, False, 0)),
        ]
        if k % knot_samples == 0:
            cycle, knot = divmod(k // knot_samples, n)
            frames.append(
                (KEYS.knot(Axis.A), KnotFrame(cycle, knot, k, 0.05, 0.0499, 1e-4, knot, 0.05, 0.0501, True))
            )
            if knot == n - 1:
                frames.append((KEYS.cycle(Axis.A), CycleFrame(cycle, 1e-4, 5e-5, 2e-4, True, True, "")))
        if k % health_every == 0:
            for service in SERVICES:
                counters = {"frames_in": k, "frames_out": k, "samples": k, "late_a": 0, "missed_a": 0}
                figures = {"latency_p50_us": 120.0, "latency_p99_us": 400.0, "latency_max_us": 900.0}
                frames.append(
                    (KEYS.health(service), HealthFrame(service, 1, t_ns, "running", counters, figures))
                )
        out.append([(key, frame.encode()) for key, frame in frames])
    return out


def publish(publisher: Any, key: str, payload: bytes) -> None:
    """``payload`` as its service publishes it: a drive's timing row is held for its record copy only."""
    if key.endswith("/timing"):
        publisher.hold(decode_any(payload))
    else:
        publisher.put(payload)


def as_monitored(stream: list[list[tuple[str, bytes]]]) -> list[list[tuple[str, bytes]]]:
    """Per sample, the messages the monitor receives for it: record batches of the control keys (sent
    by ``publisher_for``'s recording publishers, 20 rows or 20 ms), the other keys' frames as they are."""
    out: list[list[tuple[str, bytes]]] = []
    with InprocBus() as bus:
        inbox = bus.inbox(list(KEYS.monitored()))
        publishers: dict[str, Any] = {}
        for frames in stream:
            for key, payload in frames:
                publisher = publishers.get(key) or publishers.setdefault(key, publisher_for(bus, key))
                publish(publisher, key, payload)
            out.append([(m.key, m.payload) for m in iter(lambda: inbox.recv(0), None)])
        for publisher in publishers.values():
            getattr(publisher, "flush", lambda: None)()
        out[-1] += [(m.key, m.payload) for m in iter(lambda: inbox.recv(0), None)]
    return out


def paced(stream: list[list[tuple[str, bytes]]], period_ns: int, handle) -> float:
    """Hand every sample's frames to ``handle`` at its due time; returns the wall time used (s)."""
    start = time.monotonic_ns()
    for k, frames in enumerate(stream):
        due = start + k * period_ns
        now = time.monotonic_ns()
        if due - now > 1_000_000:
            time.sleep((due - now - 500_000) * 1e-9)
        for key, payload in frames:
            handle(key, payload)
    return (time.monotonic_ns() - start) * 1e-9


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def bench_pacing(stream: list[list[tuple[str, bytes]]], period_ns: int, out_dir: Path) -> dict[str, float]:
    """The pacing loop alone (a handler that does nothing): the part of ``core`` that is not the monitor."""

    def handle(key: str, payload: bytes) -> None:
        return None

    cpu0 = time.process_time()
    wall = paced(stream, period_ns, handle)
    cpu = time.process_time() - cpu0
    return {"wall_s": wall, "cpu_s": cpu, "cpu_percent": 100 * cpu / wall}


def bench_core(stream: list[list[tuple[str, bytes]]], period_ns: int, out_dir: Path) -> dict[str, float]:
    frames = sum(len(f) for f in stream)
    stream = as_monitored(stream)
    core = MonitorCore()
    sink = RerunSink(
        out_dir / "recording.rrd",
        recording_id="bench",
        period_ns=period_ns,
        grpc_port=free_port(),
        blueprint=default_blueprint(),
    )

    def handle(key: str, payload: bytes) -> None:
        blocks = core.step(key, payload, time.monotonic_ns())
        if blocks:
            sink.write(blocks)

    cpu0 = time.process_time()
    wall = paced(stream, period_ns, handle)
    sink.write(core.close())
    sink.flush(blocking=True)
    cpu = time.process_time() - cpu0  # the run's CPU; the compaction at close is reported apart
    closed = time.monotonic()
    sink.close()
    close_s = time.monotonic() - closed
    chunks = chunk_stats(out_dir / "recording.rrd")
    return {
        "wall_s": wall,
        "cpu_s": cpu,
        "cpu_percent": 100 * cpu / wall,
        "frames_per_s": frames / wall,
        "messages_per_s": sum(len(m) for m in stream) / wall,
        "rows_per_s": sink.rows_written / wall,
        "send_columns_calls_per_s": sink.blocks_written / wall,
        "gaps": core.accounting.gaps_total,
        "rejected": core.accounting.rejected_total,
        "close_and_compact_s": close_s,
        "file_chunks": chunks["chunks"],
        "file_rows_per_chunk_mean": chunks["rows_per_chunk_mean"],
    }


def replay(stream: list[list[tuple[str, bytes]]], period_ns: int, handle) -> None:
    """Hand every sample's frames to ``handle(key, payload, t_ns)`` at once, on a simulated clock
    (``t_ns = k * Ts``): the monitor's time-bounded flushing sees the run's real timing, the wall clock
    does not matter, so the chunking it produces is exact and the same on any box."""
    for k, frames in enumerate(stream):
        t_ns = k * period_ns
        for key, payload in frames:
            handle(key, payload, t_ns)


def chunk_stats(path: Path) -> dict[str, float]:
    """Chunks of the recording in ``path`` (read back with Rerun's own reader) and their rows.

    Static chunks (series styles, the recording's name) are counted apart: they carry no time rows.
    """
    rows = [c.num_rows for c in rr.chunk.RrdReader(path).stream() if not c.is_static]
    statics = sum(1 for c in rr.chunk.RrdReader(path).stream() if c.is_static)
    array = np.asarray(rows or [0])
    return {
        "chunks": len(rows),
        "static_chunks": statics,
        "rows": int(array.sum()),
        "rows_per_chunk_mean": float(array.mean()),
        "rows_per_chunk_median": float(np.median(array)),
        "chunks_under_100_rows": int(np.count_nonzero(array < 100)),
        "file_mib": path.stat().st_size / 2**20,
    }


def bench_chunks(stream: list[list[tuple[str, bytes]]], period_ns: int, out_dir: Path) -> dict[str, float]:
    """The recording the monitor writes for the stream (no timing: a simulated clock, unpaced): the
    file's chunks read back, and the live stream's (one chunk per block the core emits)."""
    stream = as_monitored(stream)
    core = MonitorCore(MonitorConfig(period_ns=period_ns))
    path = out_dir / "chunks.rrd"
    sink = RerunSink(path, recording_id="bench", period_ns=period_ns, blueprint=default_blueprint())

    def handle(key: str, payload: bytes, t_ns: int) -> None:
        blocks = core.step(key, payload, t_ns)
        if blocks:
            sink.write(blocks)

    replay(stream, period_ns, handle)
    sink.write(core.close())
    sink.close()
    return {
        **chunk_stats(path),
        "live_chunks": sink.blocks_written,
        "live_rows_per_chunk_mean": sink.rows_written / max(1, sink.blocks_written),
    }


def _peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def drain_only(endpoint: str) -> int:
    """Child of ``zenoh-floor``: the protocols inbox on the monitored keys, taking messages, nothing else."""
    bus = ZenohBus.open(resolve_settings([endpoint]), "bench")
    inbox = bus.inbox(list(KEYS.monitored()))
    bus.declare_alive("monitor")
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    received = 0
    while not stop:  # the monitor's way of taking messages: drain without blocking, then nap 2 ms
        while inbox.recv(0) is not None:
            received += 1
        time.sleep(0.002)
    bus.close()
    print(received)
    return 0


def _publish_to(
    child_argv: list[str],
    endpoint: str,
    stream: list[list[tuple[str, bytes]]],
    period_ns: int,
    log_path: Path,
) -> tuple[float, float, float, str]:
    """Start ``child_argv`` (a monitor), wait until it is alive, publish ``stream``.

    Returns wall time and child CPU time in seconds, the child's peak RSS in MiB, and its output.
    """
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--listen", endpoint], stdout=subprocess.DEVNULL
    )
    log = log_path.open("wb")
    child = subprocess.Popen(child_argv, stdout=log, stderr=subprocess.STDOUT)
    bus = None
    try:
        bus = ZenohBus.open(resolve_settings([endpoint]), "bench")
        deadline = time.monotonic() + 60
        while "monitor" not in bus.alive_services(timeout_s=0.5):
            if child.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("monitor did not come up: " + log_path.read_text())
        publishers = {}
        for frames in stream:
            for key, _ in frames:
                if key not in publishers:
                    publishers[key] = publisher_for(bus, key)

        def handle(key: str, payload: bytes) -> None:
            publish(publishers[key], key, payload)

        cpu0 = process_cpu_s(child.pid)
        wall = paced(stream, period_ns, handle)
        for publisher in publishers.values():
            getattr(publisher, "flush", lambda: None)()
        time.sleep(_SETTLE_S)  # the last frames reach the monitor before the CPU reading
        cpu1 = process_cpu_s(child.pid)
        if cpu0 is None or cpu1 is None:
            raise RuntimeError(f"the monitor (pid {child.pid}) exited during the measurement")
        cpu = cpu1 - cpu0
        peak_rss_mb = _peak_rss_mb(child.pid)
        child.send_signal(signal.SIGTERM)
        child.wait(timeout=30)
    finally:
        if bus is not None:
            bus.close()
        for process in (child, router):
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
        log.close()
    return wall, cpu, peak_rss_mb, log_path.read_text()


def bench_zenoh_floor(
    stream: list[list[tuple[str, bytes]]], period_ns: int, out_dir: Path
) -> dict[str, float]:
    """CPU of merely receiving the stream through the protocols inbox (no decoding, no Rerun)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [sys.executable, "-m", "benchmarks.bench_monitor", "--drain-only", endpoint]
    wall, cpu, rss, out = _publish_to(argv, endpoint, stream, period_ns, out_dir / "floor.log")
    received = int(out.strip().splitlines()[-1])
    return {
        "wall_s": wall,
        "cpu_s": cpu,
        "cpu_percent": 100 * cpu / (wall + _SETTLE_S),
        "frames_received": received,
        "peak_rss_mib": rss,
    }


def bench_zenoh(stream: list[list[tuple[str, bytes]]], period_ns: int, out_dir: Path) -> dict[str, float]:
    """``rc-hil monitor`` as its own process, fed over Zenoh through an embedded router."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_dir = out_dir / "zenoh"
    argv = [sys.executable, "-m", "services.cli", "monitor", "--out", str(run_dir), "--connect", endpoint]
    argv += ["--grpc-port", str(free_port()), *MONITOR_OPTIONS]
    wall, cpu, rss, _ = _publish_to(argv, endpoint, stream, period_ns, out_dir / "monitor.log")
    summary = json.loads((run_dir / "summary.json").read_text())
    streams = summary["streams"]
    monitor = summary["services"]["monitor"]
    own = {k for k in streams if k == KEYS.health("monitor")}
    return {
        "wall_s": wall,
        "cpu_s": cpu,
        "cpu_percent": 100 * cpu / (wall + _SETTLE_S),
        "frames_sent": sum(len(f) for f in stream),
        "frames_received": sum(s["received"] for k, s in streams.items() if k not in own),
        "frames_per_s": sum(len(f) for f in stream) / wall,
        "rows_per_s": monitor["rows_written"] / wall,
        "send_columns_calls_per_s": monitor["blocks_written"] / wall,
        "gaps": sum(s["gaps"] for s in streams.values()),
        "rejected": summary["rejected_frames"],
        "peak_rss_mib": rss,
        **{
            f"file_{k}": v
            for k, v in chunk_stats(run_dir / "recording.rrd").items()
            if k.startswith(("chunks", "rows_per"))
        },
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="Stream length in seconds of real time.")
    parser.add_argument("--ts", type=float, default=0.0005, help="Sample period Ts in seconds.")
    parser.add_argument("--only", choices=tuple(BENCHES), help="Run one measurement only.")
    parser.add_argument("--live-rate", type=float, help="The zenoh run's monitor --live-rate (its default).")
    parser.add_argument("--drain-only", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.live_rate is not None:
        MONITOR_OPTIONS.extend(["--live-rate", repr(args.live_rate)])
    if args.drain_only:
        return drain_only(args.drain_only)
    period_ns = round(args.ts * 1e9)
    samples = round(args.seconds / args.ts)
    stream = synthetic_stream(samples, period_ns, knot_samples=max(1, round(0.25e9 / period_ns)))
    print(f"stream: {samples} samples at {1e9 / period_ns:.0f} Hz, {sum(len(f) for f in stream)} frames")
    with tempfile.TemporaryDirectory(prefix="bench_monitor_") as tmp:
        for name, (bench, what) in BENCHES.items():
            if args.only not in (None, name):
                continue
            result = bench(stream, period_ns, Path(tmp))
            print(f"\n[{name}] {what}")
            for key, value in result.items():
                text = f"{value:12.1f}" if isinstance(value, float) else f"{value:12d}"
                print(f"  {key:26s} {text}")
            if name in ("core", "zenoh"):
                verdict = "OK" if result["cpu_percent"] < 25 else "ABOVE TARGET"
                print(f"  monitor CPU {result['cpu_percent']:.1f} % of one core (target < 25 %): {verdict}")
    return 0


#: Extra ``rc-hil monitor`` options of the ``zenoh`` run (``--live-rate``).
MONITOR_OPTIONS: list[str] = []

BENCHES = {
    "chunks": (bench_chunks, "the recording's chunks and rows per chunk (simulated clock, not timed)"),
    "pacing": (bench_pacing, "the pacing loop alone (included in [core])"),
    "core": (bench_core, "MonitorCore + RerunSink (file + gRPC server) in this process"),
    "zenoh-floor": (bench_zenoh_floor, "receiving only: protocols inbox, no decode, no Rerun (own process)"),
    "zenoh": (bench_zenoh, "rc-hil monitor in its own process, over Zenoh (router + publisher here)"),
}


if __name__ == "__main__":
    sys.exit(main())
