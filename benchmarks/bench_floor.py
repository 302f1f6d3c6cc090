"""The floor of the control path: rc-hil's real-time topology in bare zenoh-python, no rc-hil code.

Run: ``.venv/bin/python -m benchmarks.bench_floor --ts 0.0005 --duration 60 --rt-priority 10`` (real time)
or ``--mode lockstep --samples 20000``, or ``--mode timer`` (a lone sleeper, below). Prints one JSON object.

Processes (each its own Python interpreter, as in ``rc-hil up``):

- a router: ``zenoh.open`` in router mode on a free loopback port (discovery only; the others are peers);
- a ticker (the drive's place): sleeps to each absolute deadline ``start + k·Ts``, latches whatever
  commands arrived (a drive latches its input at the cycle boundary), counts a *missed slot* for each of
  the two drives whose command for sample k-1 is not there, then publishes two 64-byte feedback frames
  (A, B) stamped with the nominal sample instant in ``time.time_ns()`` nanoseconds;
- two responders (the controller's and the disturbance service's place): block on a FIFO for their
  drive's feedback and answer each with one 64-byte command carrying the same sequence number.

QoS as rc-hil's control streams: express, ``Priority.REAL_TIME``, ``CongestionControl.BLOCK``, reliable;
Zenoh runtimes with one worker thread each (``protocols.zenoh_bus.DEFAULT_RUNTIME``'s value). With
``--rt-priority P`` the ticker runs SCHED_FIFO P+3 and the responders P+2, as ``rc-hil up`` does.

Figures, defined as rc-hil's (``docs/performance.md``): missed slots (of 2 per sample), the wake-up
lateness of the ticker (p50/p99/max and the sample of the max), the *answer latency* measured by each
responder as the time from the feedback's nominal sample instant to its command put, and the CPU of
each process over the ticking window (user + system, all threads, % of one core). Lockstep: the ticker
waits (blocking) for both answers to sample k - depth before it publishes sample k; the figure is
samples per second. ``--lockstep-depth 1`` (the default) is a strict round trip per sample; depth 2 is
what rc-hil's emulator does, whose feedback k+1 does not depend on the answer to k (a latched command
shows in the feedback after next), so two samples are in flight.

``--mode timer`` runs the ticker's wait alone: one process at the ticker's priority sleeping to each
deadline, no Zenoh and no peers. Its lateness is the stall the box adds to any loop (the longest, the
count above 2 Ts), with the host's steal and the process's own run delay in the worst one's 50 ms window:
steal says the virtual CPU itself was taken away, run delay that this kernel kept the process waiting.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = (
    "(rx: (worker_threads: 1), tx: (worker_threads: 1), net: (worker_threads: 1), "
    "acc: (worker_threads: 1), app: (worker_threads: 1))"
)
FRAME = struct.Struct("<IQ52x")  # seq, stamp_ns, padding: 64 bytes
FEEDBACK_KEYS = {"A": "floor/drive/A/feedback", "B": "floor/drive/B/feedback"}
COMMAND_KEYS = {"A": "floor/drive/A/command", "B": "floor/drive/B/command"}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _realtime(priority: int) -> bool:
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(priority, 99)))
    except (PermissionError, OSError):
        return False
    return True


def _session(mode: str, port: int) -> Any:
    os.environ.setdefault("ZENOH_RUNTIME", RUNTIME)
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    if mode == "router":
        config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    else:
        config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        config.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    return zenoh.open(config)


def _publisher(session: Any, key: str) -> Any:
    import zenoh

    return session.declare_publisher(
        key,
        priority=zenoh.Priority.REAL_TIME,
        congestion_control=zenoh.CongestionControl.BLOCK,
        express=True,
        reliability=zenoh.Reliability.RELIABLE,
    )


def role_router(port: int) -> int:
    session = _session("router", port)
    print("ready", flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    session.close()
    return 0


def role_responder(port: int, axis: str, priority: int) -> int:
    import zenoh

    rt = _realtime(priority)
    session = _session("peer", port)
    inbox = session.declare_subscriber(FEEDBACK_KEYS[axis], zenoh.handlers.FifoChannel(1 << 14))
    out = _publisher(session, COMMAND_KEYS[axis])
    while not out.matching_status:
        time.sleep(0.005)
    print("ready", flush=True)
    latencies: list[int] = []
    cpu_first = cpu_last = 0.0
    answered = 0
    while True:
        sample = inbox.recv()
        payload = sample.payload.to_bytes()
        seq, stamp_ns = FRAME.unpack(payload)
        if seq == 0xFFFFFFFF:  # the ticker's end marker
            break
        out.put(FRAME.pack(seq, 0))
        latencies.append(time.time_ns() - stamp_ns)
        if answered == 0:
            cpu_first = time.process_time()
        answered += 1
        cpu_last = time.process_time()
    session.close()
    latencies.sort()
    n = len(latencies)
    print(
        json.dumps(
            {
                "axis": axis,
                "realtime": rt,
                "answered": answered,
                "cpu_s": cpu_last - cpu_first,
                "latency_p50_us": latencies[n // 2] / 1e3 if n else None,
                "latency_p99_us": latencies[min(n - 1, int(0.99 * n))] / 1e3 if n else None,
                "latency_max_us": latencies[-1] / 1e3 if n else None,
            }
        ),
        flush=True,
    )
    return 0


def role_ticker(port: int, period_ns: int, samples: int, priority: int, lockstep_depth: int) -> int:
    import zenoh

    rt = _realtime(priority)
    session = _session("peer", port)
    subs = {a: session.declare_subscriber(COMMAND_KEYS[a], zenoh.handlers.FifoChannel(1 << 14)) for a in "AB"}
    pubs = {a: _publisher(session, FEEDBACK_KEYS[a]) for a in "AB"}
    for pub in pubs.values():
        while not pub.matching_status:
            time.sleep(0.005)
    time.sleep(0.2)  # the responders' command publishers find our subscribers too
    newest = {"A": -1, "B": -1}
    missed = 0
    lateness: list[int] = []
    marks: list[tuple[int, int]] = []  # window_mark() every TIMER_WINDOW_SAMPLES, as the lone sleeper
    cpu0 = time.process_time()
    t0 = time.monotonic_ns()
    start_ns = t0 + period_ns
    wall_start_ns = time.time_ns() + period_ns
    pack = FRAME.pack
    monotonic_ns = time.monotonic_ns
    pub_a, pub_b = pubs["A"].put, pubs["B"].put
    for k in range(samples):
        if lockstep_depth:
            for axis in "AB":
                while newest[axis] < k - lockstep_depth:
                    seq = FRAME.unpack(subs[axis].recv().payload.to_bytes())[0]
                    newest[axis] = max(newest[axis], seq)
        else:
            deadline_ns = start_ns + k * period_ns
            now_ns = monotonic_ns()
            if now_ns < deadline_ns:
                time.sleep((deadline_ns - now_ns) / 1e9)
            lateness.append(monotonic_ns() - deadline_ns)
            if k % TIMER_WINDOW_SAMPLES == 0:
                marks.append(window_mark())
            for axis in "AB":
                sub = subs[axis]
                while (sample := sub.try_recv()) is not None:
                    seq = FRAME.unpack(sample.payload.to_bytes())[0]
                    if seq > newest[axis]:
                        newest[axis] = seq
                if k > 0 and newest[axis] < k - 1:
                    missed += 1
        stamp_ns = wall_start_ns + k * period_ns
        pub_a(pack(k, stamp_ns))
        pub_b(pack(k, stamp_ns))
    elapsed_s = (time.monotonic_ns() - t0) / 1e9
    cpu_s = time.process_time() - cpu0
    for pub in pubs.values():
        pub.put(pack(0xFFFFFFFF, 0))
    time.sleep(0.1)
    session.close()
    if lateness:
        marks.append(window_mark())
        stalls = timer_figures(lateness, marks, period_ns, TIMER_WINDOW_SAMPLES, CLOCK_TICKS)
    else:  # lockstep: no deadlines
        stalls = dict.fromkeys(_LATENESS_FIGURES)
    print(
        json.dumps(
            {
                "realtime": rt,
                "elapsed_s": elapsed_s,
                "samples_per_s": samples / elapsed_s,
                "cpu_s": cpu_s,
                "missed_slots": missed,
                **stalls,
                "samples": samples,
            }
        ),
        flush=True,
    )
    return 0


#: Samples per window of the lone sleeper's host-steal and run-delay readings (50 ms at 2 kHz).
TIMER_WINDOW_SAMPLES = 100
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
_LATENESS_FIGURES = ("lateness_p50_us", "lateness_p99_us", "lateness_max_us", "lateness_max_sample")


def steal_ticks() -> int:
    """The CPUs' steal time since boot (``/proc/stat``, clock ticks): time the hypervisor ran something
    else. OSError / IndexError / ValueError where the file or its field is missing."""
    with open("/proc/stat", "rb") as stat:
        return int(stat.readline().split()[8])


def window_mark() -> tuple[int, int]:
    """(host steal ticks, this process's run delay in ns): how long it waited, runnable, for a CPU of
    this kernel (``/proc/self/schedstat``)."""
    with open("/proc/self/schedstat", "rb") as schedstat:
        return steal_ticks(), int(schedstat.read().split()[1])


def role_timer(period_ns: int, samples: int, priority: int) -> int:
    """A lone sleeper: the ticker's wait for each deadline with nothing else (no Zenoh, no peers).

    Its lateness is what the box itself adds to any real-time loop. Per window of
    ``TIMER_WINDOW_SAMPLES`` it reads the host's steal and its own run delay, so the report can say
    whether the kernel kept the process from a CPU (run delay) or the CPU itself was gone (steal)."""
    rt = _realtime(priority)
    lateness: list[int] = []
    marks: list[tuple[int, int]] = []
    monotonic_ns = time.monotonic_ns
    sleep = time.sleep
    start_ns = monotonic_ns() + period_ns
    for k in range(samples):
        deadline_ns = start_ns + k * period_ns
        now_ns = monotonic_ns()
        if now_ns < deadline_ns:
            sleep((deadline_ns - now_ns) / 1e9)
        lateness.append(monotonic_ns() - deadline_ns)
        if k % TIMER_WINDOW_SAMPLES == 0:
            marks.append(window_mark())
    marks.append(window_mark())
    figures = timer_figures(lateness, marks, period_ns, TIMER_WINDOW_SAMPLES, CLOCK_TICKS)
    print(json.dumps({"realtime": rt, **figures}), flush=True)
    return 0


def timer_figures(
    lateness_ns: list[int],
    marks: list[tuple[int, int]],
    period_ns: int,
    window_samples: int,
    clock_ticks: int,
) -> dict[str, Any]:
    """The lone sleeper's figures from its wake-up lateness per sample and its ``(steal ticks, run delay
    ns)`` readings, taken after the wakes of samples 0, W, 2W, ... and once at the end."""
    ordered = sorted(lateness_ns)
    n = len(ordered)
    worst = max(range(n), key=lateness_ns.__getitem__)
    # The worst wake ends the wait that began at the wake before it: the window holding both.
    window = max(worst - 1, 0) // window_samples
    (steal0, delay0), (steal1, delay1) = marks[window], marks[window + 1]
    return {
        "samples": n,
        "lateness_p50_us": ordered[n // 2] / 1e3,
        "lateness_p99_us": ordered[min(n - 1, int(0.99 * n))] / 1e3,
        "lateness_max_us": ordered[-1] / 1e3,
        "lateness_max_sample": worst,
        "stalls_over_2ts": sum(1 for late in lateness_ns if late > 2 * period_ns),
        "worst_window_steal_ms": (steal1 - steal0) * 1e3 / clock_ticks,
        "worst_window_run_delay_us": (delay1 - delay0) / 1e3,
        "steal_ms": (marks[-1][0] - marks[0][0]) * 1e3 / clock_ticks,
    }


def run_timer(ts_s: float, samples: int, rt_priority: int = 0) -> dict[str, Any]:
    """The lone sleeper at the ticker's priority (``rt_priority + 3``); its figures as one dict."""
    proc = _spawn("timer", str(round(ts_s * 1e9)), str(samples), str(rt_priority + 3 if rt_priority else 0))
    try:
        out, _ = proc.communicate(timeout=samples * ts_s * 2 + 30)
    finally:
        if proc.poll() is None:
            proc.kill()
    figures = json.loads(out.strip().splitlines()[-1])
    return {"mode": "timer", "ts_s": ts_s, "rt_priority": rt_priority, **figures}


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def _spawn(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "benchmarks.bench_floor", "--role", *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def _expect_ready(proc: subprocess.Popen[str], what: str) -> None:
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if line != "ready":
        raise RuntimeError(f"{what}: expected 'ready', got {line!r}")


def run_floor(
    ts_s: float, samples: int, rt_priority: int = 0, lockstep: bool = False, lockstep_depth: int = 1
) -> dict[str, Any]:
    """Run the floor once; the ticker's, responders' and router's figures as one dict.

    ``lockstep_depth``: lockstep only, the samples in flight (1: a strict round trip per sample).
    """
    if lockstep and lockstep_depth < 1:
        raise ValueError(f"lockstep_depth: must be >= 1, got {lockstep_depth}")
    port = free_port()
    period_ns = round(ts_s * 1e9)
    router = _spawn("router", str(port))
    procs = [router]
    try:
        _expect_ready(router, "router")
        responders = {
            a: _spawn("responder", str(port), a, str(rt_priority + 2 if rt_priority else 0)) for a in "AB"
        }
        procs += responders.values()
        for axis, proc in responders.items():
            _expect_ready(proc, f"responder {axis}")
        router_cpu0 = _cpu_s(router.pid)
        ticker = _spawn(
            "ticker",
            str(port),
            str(period_ns),
            str(samples),
            str(rt_priority + 3 if rt_priority else 0),
            str(lockstep_depth if lockstep else 0),
        )
        procs.append(ticker)
        out, _ = ticker.communicate(timeout=samples * ts_s * 5 + 60)
        router_cpu_s = _cpu_s(router.pid) - router_cpu0
        tick = json.loads(out.strip().splitlines()[-1])
        answers = {}
        for axis, proc in responders.items():
            text, _ = proc.communicate(timeout=20)
            answers[axis] = json.loads(text.strip().splitlines()[-1])
    finally:
        for proc in procs:
            if proc.poll() is None:
                if proc.stdin is not None:
                    proc.stdin.close()
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    proc.kill()
    elapsed = tick["elapsed_s"]
    cpu = {
        "ticker": 100 * tick["cpu_s"] / elapsed,
        "responder_a": 100 * answers["A"]["cpu_s"] / elapsed,
        "responder_b": 100 * answers["B"]["cpu_s"] / elapsed,
        "router": 100 * router_cpu_s / elapsed,
    }
    latencies = sorted((answers[a]["latency_p99_us"] or 0.0) for a in "AB")
    return {
        "mode": "lockstep" if lockstep else "realtime",
        **({"lockstep_depth": lockstep_depth} if lockstep else {}),
        "ts_s": ts_s,
        "rt_priority": rt_priority,
        "realtime_policy": bool(tick["realtime"]),
        **{k: v for k, v in tick.items() if k not in ("cpu_s", "realtime")},
        "missed_slots_pct": 100 * tick["missed_slots"] / (2 * samples),
        "latency_p50_us": max(answers[a]["latency_p50_us"] or 0.0 for a in "AB"),
        "latency_p99_us": latencies[-1],
        "latency_max_us": max(answers[a]["latency_max_us"] or 0.0 for a in "AB"),
        "cpu_pct": cpu,
        "cpu_loop_pct": cpu["ticker"] + cpu["responder_a"] + cpu["responder_b"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--role", nargs="+", help=argparse.SUPPRESS)
    parser.add_argument(
        "--mode",
        choices=("realtime", "lockstep", "timer"),
        default="realtime",
        help="timer: a lone sleeper, no Zenoh (the box's own stalls)",
    )
    parser.add_argument("--ts", type=float, default=0.0005, help="sample period, s (0.0005)")
    parser.add_argument("--duration", type=float, default=20.0, help="real time: seconds to run (20)")
    parser.add_argument("--samples", type=int, default=None, help="samples (overrides --duration)")
    parser.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO base priority (0 = off)")
    parser.add_argument(
        "--lockstep-depth", type=int, default=1, help="lockstep: samples in flight (1 = strict round trip)"
    )
    args = parser.parse_args(argv)
    if args.role:
        role, *rest = args.role
        if role == "router":
            return role_router(int(rest[0]))
        if role == "responder":
            return role_responder(int(rest[0]), rest[1], int(rest[2]))
        if role == "ticker":
            return role_ticker(int(rest[0]), int(rest[1]), int(rest[2]), int(rest[3]), int(rest[4]))
        if role == "timer":
            return role_timer(int(rest[0]), int(rest[1]), int(rest[2]))
        parser.error(f"unknown role {role!r}")
    samples = args.samples or round(args.duration / args.ts)
    load_before = os.getloadavg()[0]
    if args.mode == "timer":
        timer = run_timer(args.ts, samples, args.rt_priority)
        print(json.dumps({**timer, "load_before": load_before, "load_after": os.getloadavg()[0]}, indent=2))
        return 0
    result = run_floor(
        args.ts,
        samples,
        args.rt_priority,
        lockstep=args.mode == "lockstep",
        lockstep_depth=args.lockstep_depth,
    )
    result["load_before"] = load_before
    result["load_after"] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
