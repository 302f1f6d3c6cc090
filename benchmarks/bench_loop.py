"""The whole loop as a user runs it: ``rc-hil up`` (router + five service processes), timed from outside.

Run: ``.venv/bin/python -m benchmarks.bench_loop --mode realtime --ts 0.0005 --duration 10`` or
``--mode lockstep --cycles 2``. Prints one JSON object.

Each run starts ``python -m services.cli up`` on a free router port with ``--grpc-port 0`` in a temporary
run directory, samples the CPU time (``utime + stime`` of ``/proc/<pid>/stat``) of each of its children
every 0.2 s while the emulator runs, and reads the run's ``summary.json``: samples, late and missing
commands, feedback->command latency, the emulator's wake-up jitter and samples/s, and the monitor's
gaps on every key. CPU % is of one core, over the window in which the emulator ran (start-up excluded).
The load average of the box is recorded with every run, since the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")
SERVICES = ("router", "emulator", "controller", "disturbance", "trajectory", "monitor")
_POLL_S = 0.2


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def _service_of(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    words = [a.decode(errors="replace") for a in argv]
    if "services.cli" in words:
        i = words.index("services.cli")
        if i + 1 < len(words) and words[i + 1] in SERVICES:
            return words[i + 1]
    return None


def process_cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) process ``pid`` used so far; ``None`` once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    if fields[0] in ("Z", "X"):
        return None  # exited (not yet reaped)
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14, 15)


def thread_cpu_s(pid: int) -> dict[str, float] | None:
    """CPU seconds (user + system) of process ``pid`` per thread name, threads of one name summed
    (Zenoh's runtimes are ``rx-0``, ``tx-0``, ``net-0``, ``acc-0``; Python's threads are all ``python``);
    ``None`` once the process is gone."""
    per_name: dict[str, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    for tid in tids:
        try:
            name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            fields = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the thread ended between the listing and the read
        per_name[name] = per_name.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / CLK_TCK
    return per_name


def _percent_by_thread(
    first: Mapping[str, tuple[float, dict[str, float]]], last: Mapping[str, tuple[float, dict[str, float]]]
) -> dict[str, dict[str, float]]:
    """Each service's threads' CPU between its first and last sample, % of a core (>= 0.1 % shown)."""
    out = {}
    for service, (t1, threads1) in last.items():
        t0, threads0 = first[service]
        if t1 - t0 > 1.0:
            shares = {
                name: round(100.0 * (cpu - threads0.get(name, 0.0)) / (t1 - t0), 1)
                for name, cpu in threads1.items()
            }
            out[service] = {name: share for name, share in sorted(shares.items()) if share >= 0.1}
    return out


def run_up(
    mode: str,
    ts_s: float,
    *,
    duration_s: float | None = None,
    cycles: int | None = None,
    knot_span_s: float | None = None,
    extra: Sequence[str] = (),
    env: Mapping[str, str] | None = None,
    timeout_s: float = 600.0,
) -> dict[str, Any]:
    """One ``rc-hil up`` run; its timing, stream and CPU figures."""
    with tempfile.TemporaryDirectory(prefix="rc-hil-bench-") as tmp:
        out = Path(tmp) / "run"
        argv = [sys.executable, "-m", "services.cli", "up", "--mode", mode, "--ts", repr(ts_s)]
        argv += ["--duration", repr(duration_s)] if duration_s is not None else ["--cycles", str(cycles or 1)]
        if knot_span_s is not None:
            argv += ["--knot-span", repr(knot_span_s)]
        argv += ["--out", str(out), "--grpc-port", "0", "--router-listen", f"tcp/127.0.0.1:{free_port()}"]
        argv += list(extra)
        load_before = os.getloadavg()[0]
        started = time.monotonic()
        proc = subprocess.Popen(
            argv,
            cwd=ROOT,
            env={**os.environ, **(env or {})},
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        first: dict[str, tuple[float, float]] = {}
        last: dict[str, tuple[float, float]] = {}
        first_threads: dict[str, tuple[float, dict[str, float]]] = {}
        last_threads: dict[str, tuple[float, dict[str, float]]] = {}
        pids: dict[str, int] = {}
        try:
            while proc.poll() is None:
                if time.monotonic() - started > timeout_s:
                    raise TimeoutError(f"rc-hil up did not finish within {timeout_s} s")
                for pid in _children(proc.pid):
                    if pid not in pids.values() and (name := _service_of(pid)) is not None:
                        pids[name] = pid
                emulator = pids.get("emulator")
                if emulator is not None and process_cpu_s(emulator) is not None:
                    now = time.monotonic()
                    for name, pid in pids.items():
                        cpu = process_cpu_s(pid)
                        if cpu is not None:
                            first.setdefault(name, (now, cpu))
                            last[name] = (now, cpu)
                        threads = thread_cpu_s(pid)
                        if threads is not None:
                            first_threads.setdefault(name, (now, threads))
                            last_threads[name] = (now, threads)
                time.sleep(_POLL_S)
            stderr = proc.stderr.read() if proc.stderr is not None else ""
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        summary_path = out / "summary.json"
        if proc.returncode != 0 or not summary_path.exists():
            raise RuntimeError(f"rc-hil up failed (status {proc.returncode}): {stderr[-2000:]}")
        summary = json.loads(summary_path.read_text())
    cpu_percent = {}
    for name, (t1, c1) in last.items():
        t0, c0 = first[name]
        if t1 - t0 > 1.0:
            cpu_percent[name] = round(100.0 * (c1 - c0) / (t1 - t0), 1)
    figures = figures_of(summary, cpu_percent, load_before, time.monotonic() - started)
    figures["cpu_percent_by_thread"] = _percent_by_thread(first_threads, last_threads)
    return figures


def figures_of(
    summary: Mapping[str, Any], cpu_percent: Mapping[str, float], load_before: float, wall_s: float
) -> dict[str, Any]:
    """The benchmark figures of one run's ``summary.json``."""
    timing = summary.get("timing", {})
    emulator = summary.get("services", {}).get("emulator", {})
    figures = emulator.get("figures", {})
    samples = int(timing.get("samples") or emulator.get("samples") or 0)
    late = int(timing.get("late_commands") or 0)
    missed = int(timing.get("missed_commands") or 0)
    streams = summary.get("streams", {})
    gaps = {key: entry.get("gaps", 0) for key, entry in streams.items()}
    latency = timing.get("latency_us") or {}
    services = summary.get("services", {})
    # The worst of the two answering services; answer_processing is their own part of it (feedback
    # received -> command put).
    answer, processing = (
        {
            q: max(
                (services.get(name, {}).get("figures", {}).get(f"{figure}_{q}_us") or 0.0)
                for name in ("controller", "disturbance")
            )
            or None
            for q in ("p50", "p99", "max")
        }
        for figure in ("answer_latency", "answer_processing")
    )
    return {
        "samples": samples,
        "late_commands": late,
        "missed_commands": missed,
        "late_missed_percent": 100.0 * (late + missed) / samples if samples else None,
        # A late command also missed its slot: the slots (two drives a sample) not latched on time.
        "missed_slots_percent": 100.0 * missed / (2 * samples) if samples else None,
        "faults": int(emulator.get("faults_a", 0)) + int(emulator.get("faults_b", 0)),
        "stable": summary.get("stable"),
        "stability_reason": summary.get("stability_reason"),
        "longest_stall_us": figures.get("jitter_max_us"),
        "longest_stall_sample": figures.get("jitter_max_sample"),
        "answer_latency_p50_us": answer["p50"],
        "answer_latency_p99_us": answer["p99"],
        "answer_latency_max_us": answer["max"],
        "answer_processing_p50_us": processing["p50"],
        "answer_processing_p99_us": processing["p99"],
        "answer_processing_max_us": processing["max"],
        "latency_p50_us": latency.get("p50"),
        "latency_p99_us": latency.get("p99"),
        "latency_max_us": latency.get("max"),
        "jitter_p99_us": figures.get("jitter_p99_us"),
        "jitter_max_us": figures.get("jitter_max_us"),
        "overruns": emulator.get("overruns"),
        # Emulated time lost to the emulator's own stalls (its schedule moved back: realtime_loop).
        "slipped_us": figures.get("slipped_us", 0.0),
        "lockstep_timeouts": emulator.get("lockstep_timeouts"),
        "samples_per_s": figures.get("samples_per_s"),
        "monitor_gaps_total": sum(gaps.values()),
        "monitor_keys": len(gaps),
        "monitor_gaps": {key: n for key, n in gaps.items() if n},
        "cpu_percent": cpu_percent,
        "load_avg_1m": round(max(load_before, os.getloadavg()[0]), 2),
        "wall_s": round(wall_s, 1),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--ts", type=float, default=0.0005, help="sample period Ts in s")
    parser.add_argument("--duration", type=float, default=None, help="seconds of trajectory time")
    parser.add_argument("--cycles", type=int, default=None, help="periods (instead of --duration)")
    parser.add_argument("--knot-span", type=float, default=None, help="knot span T in s (T/Ts whole)")
    parser.add_argument("extra", nargs="*", help="further rc-hil up options (after --)")
    args = parser.parse_args()
    duration = args.duration if args.duration is not None or args.cycles is not None else 10.0
    duration = None if args.cycles is not None else duration
    result = run_up(
        args.mode,
        args.ts,
        duration_s=duration,
        cycles=args.cycles,
        knot_span_s=args.knot_span,
        extra=args.extra,
    )
    print(json.dumps(result, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
