"""Every rc-hil benchmark in one run: one table (figure, target, measured, pass/fail), also written as JSON.

Run: ``.venv/bin/python -m benchmarks.run_all`` (60 s real-time runs) or ``--quick`` (~10 s runs);
``--out FILE`` for the JSON (default ``benchmarks/results/latest.json``, not committed),
``--markdown FILE`` to print a saved table as Markdown (``docs/performance.md`` holds the latest).

Every timing row is measured beside its floor in the same run and given as a ratio to it. The floor
(``bench_floor.py``) is rc-hil's real-time topology in bare zenoh-python: a ticker latching commands at
each cycle boundary and publishing two feedback frames, two responders answering each, the same QoS and
scheduling. Timing needs a quiet box: before each timing measurement the script waits (at most
``--settle`` s) for the 1-minute load average to fall below 0.5, prints the load beside every figure,
measures the CPU time the hypervisor took meanwhile (``steal``), and never calls a timing row "pass"
when the box was not quiet, by load or by steal (its verdict is then ``noisy``).

Rows (issue 17):

1. the floor and ``rc-hil up --mode realtime`` with its defaults (Ts = 500 µs, ``--rt-priority auto``),
   ``--duration`` s each: drive faults, stability, monitor gaps, missed command slots (of two per sample)
   against max(0.1 %, 2x the floor's), CPU of emulator + controller + disturbance against 1.5x the
   floor's three processes, the monitor (<= 10 % of a core) and the trajectory (<= 5 %), the longest
   stall (largest wake-up lateness of the drive, <= 2 Ts) and its sample, the answer latency
   (feedback stamp -> command put) beside the floor's, and whether the kernel logged RT throttling;
   before the floor, a lone sleeper (``bench_floor.py --mode timer``: the ticker's wait with no Zenoh)
   gives the stalls the box itself adds, with the host's steal in the worst one's window;
2. the same at Ts = 250 µs;
3. lockstep over Zenoh (normal priority, as ``auto`` runs it) against the floor's lockstep rate (>= 0.8x,
   i.e. within 1.25x), and as a report against the floor with two samples in flight, as the emulator
   keeps them (``bench_floor.py --lockstep-depth 2``);
4. lockstep in-process (``--transport inproc``) and the core numerics against scipy (no floor: ratios
   to scipy in the same run);
5. with ``--two-hosts`` (root, issue 21): the loop at Ts = 2 ms split across two network namespaces
   (a router per host, linked) beside the same loop on one host with its services clients of one router
   (``bench_two_hosts.py``): answer latency and missed slots, a report row (no target).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import BSpline

from benchmarks import bench_floor, bench_loop
from benchmarks.bench_bspline import best_of_interleaved, streaming_cost_us
from protocols.frames import ControlWord, DriveCommand, DriveFeedback, DriveState
from services.rc_trajectory.bspline import generate, periodic_control_points

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_OUT = ROOT / "benchmarks" / "results" / "latest.json"
QUIET_LOAD = 0.5
#: Most of the CPUs' time the hypervisor may take (``steal`` in /proc/stat) while a timing row is measured.
QUIET_STEAL_PERCENT = 1.0
MISS_LIMIT_PERCENT = 0.1
FLOOR_RT_PRIORITY = 10  # the base rc-hil up's auto gives the loop: the floor runs as the loop does
KNOT_SPAN_FOR_TS = {0.00025: 0.25, 0.0005: 0.25}


def _row(figure: str, target: str, measured: str, passed: bool | None, **detail: Any) -> dict[str, Any]:
    return {"figure": figure, "target": target, "measured": measured, "pass": passed, **detail}


def _fmt(value: float | None, digits: int = 0, unit: str = "") -> str:
    if value is None:
        return "n/a"
    return f"{value:,.{digits}f}{unit}"


def _ratio(value: float | None, floor: float | None) -> str:
    return "n/a" if value is None or not floor else f"{value / floor:.2f}x"


def _loop_cpu(run: dict[str, Any]) -> float:
    """CPU of the emulator, the controller and the disturbance (% of a core): the floor's three roles."""
    cpu = run["cpu_percent"]
    return sum(cpu.get(name, 0.0) for name in ("emulator", "controller", "disturbance"))


def settle(limit_s: float) -> float:
    """Wait (at most ``limit_s``) for the 1-minute load average to drop below :data:`QUIET_LOAD`."""
    deadline = time.monotonic() + limit_s
    while os.getloadavg()[0] >= QUIET_LOAD and time.monotonic() < deadline:
        time.sleep(5.0)
    return os.getloadavg()[0]


def steal_s() -> float | None:
    """CPU time the hypervisor has taken from this machine since boot, all CPUs (None: unreadable).

    A quiet load average does not make a quiet box in a virtual machine: in one run the bare floor
    missed 16.8 % of its slots at load 0.5 while the host took ~48 s of CPU from it within the hour.
    """
    try:
        return bench_floor.steal_ticks() / bench_floor.CLOCK_TICKS
    except (OSError, IndexError, ValueError):
        return None


class StealMeter:
    """The host's steal over one measurement, as a percentage of the CPUs' time."""

    def __init__(self) -> None:
        self._start_s = steal_s()
        self._wall_s = time.monotonic()

    def percent(self) -> float | None:
        end_s = steal_s()
        if self._start_s is None or end_s is None:
            return None
        capacity_s = (time.monotonic() - self._wall_s) * (os.cpu_count() or 1)
        return 100.0 * (end_s - self._start_s) / capacity_s if capacity_s > 0 else None


def _steal_quiet(percent: float | None) -> bool:
    return percent is None or percent < QUIET_STEAL_PERCENT


def rt_throttling_messages() -> int | None:
    """How many "RT throttling activated" lines the kernel log holds (None: unreadable).

    The kernel prints the line only the first time per boot, so a count already above 0 before a run
    cannot tell whether that run was throttled; the report says so.
    """
    try:
        out = subprocess.run(["dmesg"], capture_output=True, text=True, timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return out.count("RT throttling activated")


def _verdict(passed: bool, quiet: bool) -> bool | str:
    return passed if quiet else "noisy"


def realtime_rows(ts_s: float, duration_s: float, settle_s: float) -> list[dict[str, Any]]:
    """The floor and the loop at ``ts_s``, one after the other, and the rows comparing them."""
    label = f"{ts_s * 1e6:.0f} us"
    load_timer = settle(settle_s)
    timer = bench_floor.run_timer(ts_s, round(duration_s / ts_s), FLOOR_RT_PRIORITY)
    load_floor = settle(settle_s)
    steal = StealMeter()
    floor = bench_floor.run_floor(ts_s, round(duration_s / ts_s), FLOOR_RT_PRIORITY)
    floor["load_before"] = load_floor
    throttled_before = rt_throttling_messages()
    load_loop = settle(settle_s)
    run = bench_loop.run_up(
        "realtime", ts_s, duration_s=duration_s, knot_span_s=KNOT_SPAN_FOR_TS.get(ts_s), extra=()
    )
    throttled_after = rt_throttling_messages()
    steal_pct = steal.percent()
    quiet = load_floor < QUIET_LOAD and load_loop < QUIET_LOAD and _steal_quiet(steal_pct)
    load = max(load_floor, load_loop)
    cpu = run["cpu_percent"]
    loop_cpu = _loop_cpu(run)
    floor_cpu = floor["cpu_loop_pct"]
    miss_limit = max(MISS_LIMIT_PERCENT, 2 * floor["missed_slots_pct"])
    missed = run["missed_slots_percent"]
    stall = run["longest_stall_us"]
    if throttled_before is None or throttled_after is None:
        throttling = "unknown (kernel log unreadable)"
    elif throttled_after > throttled_before:
        throttling = "yes: the kernel logged RT throttling during the run"
    elif throttled_before:
        throttling = "cannot tell: the kernel logs it once per boot and already had"
    else:
        throttling = "no"
    stability = "stable" if run["stable"] else f"UNSTABLE: {run['stability_reason']}"
    decided = throttling == "no" or throttling.startswith("yes")
    rows = [
        _row(
            f"lone sleeper {label}: the ticker's wait alone, no Zenoh, SCHED_FIFO {FLOOR_RT_PRIORITY + 3}",
            "(the box)",
            f"longest stall {_fmt(timer['lateness_max_us'])} us at sample {timer['lateness_max_sample']} "
            f"(host steal {_fmt(timer['worst_window_steal_ms'])} ms and run delay "
            f"{_fmt(timer['worst_window_run_delay_us'])} us in its 50 ms), {timer['stalls_over_2ts']} "
            f"wakes later than 2 Ts, lateness p50/p99 {_fmt(timer['lateness_p50_us'])} / "
            f"{_fmt(timer['lateness_p99_us'])} us; host steal {_fmt(timer['steal_ms'])} ms in "
            f"{duration_s:.0f} s",
            None,
            load_avg_1m=load_timer,
            timer=timer,
        ),
        _row(
            f"floor {label}: bare zenoh-python, ticker + 2 responders, SCHED_FIFO {FLOOR_RT_PRIORITY}",
            "(floor)",
            f"missed slots {floor['missed_slots_pct']:.3f} %, CPU {floor_cpu:.0f} % "
            f"(ticker {floor['cpu_pct']['ticker']:.0f}, responders {floor['cpu_pct']['responder_a']:.0f} + "
            f"{floor['cpu_pct']['responder_b']:.0f}), answer latency p50/p99 "
            f"{_fmt(floor['latency_p50_us'])} / {_fmt(floor['latency_p99_us'])} us, longest stall "
            f"{_fmt(floor['lateness_max_us'])} us (host steal {_fmt(floor.get('worst_window_steal_ms'))} ms "
            f"and run delay {_fmt(floor.get('worst_window_run_delay_us'))} us in its 50 ms); host steal "
            "over floor and loop "
            f"{_fmt(steal_pct, 2, ' %')} of the CPUs",
            None,
            load_avg_1m=load_floor,
            steal_percent=steal_pct,
            floor=floor,
        ),
        _row(
            f"real time {label}: drive faults, stability, monitor gaps",
            "0 faults, stable, 0 gaps",
            f"{run['faults']} faults, {stability}, {run['monitor_gaps_total']} gaps over "
            f"{run['monitor_keys']} keys",
            _verdict(run["faults"] == 0 and bool(run["stable"]) and run["monitor_gaps_total"] == 0, quiet),
            load_avg_1m=load,
            run=run,
        ),
        _row(
            f"real time {label}: missed command slots",
            f"<= max(0.1 %, 2x floor) = {miss_limit:.3f} %",
            f"{_fmt(missed, 3, ' %')} ({run['missed_commands']} of {2 * run['samples']:,}; "
            f"{_ratio(missed, floor['missed_slots_pct'])} the floor's)",
            _verdict(missed is not None and missed <= miss_limit, quiet),
            load_avg_1m=load,
        ),
        _row(
            f"real time {label}: CPU emulator + controller + disturbance",
            f"<= 1.5x floor = {1.5 * floor_cpu:.0f} %",
            f"{loop_cpu:.0f} % ({_ratio(loop_cpu, floor_cpu)}; emulator {cpu.get('emulator', 0):.0f}, "
            f"controller {cpu.get('controller', 0):.0f}, disturbance {cpu.get('disturbance', 0):.0f}; "
            f"router {cpu.get('router', 0):.0f})",
            _verdict(loop_cpu <= 1.5 * floor_cpu, quiet),
            load_avg_1m=load,
        ),
        _row(
            f"real time {label}: CPU monitor / trajectory",
            "<= 10 % / <= 5 % of a core",
            f"{cpu.get('monitor', 0):.1f} % / {cpu.get('trajectory', 0):.1f} %",
            _verdict(cpu.get("monitor", 100.0) <= 10.0 and cpu.get("trajectory", 100.0) <= 5.0, quiet),
            load_avg_1m=load,
        ),
        _row(
            f"real time {label}: longest stall (largest wake-up lateness of the drive)",
            f"<= 2 Ts = {2 * ts_s * 1e6:.0f} us",
            f"{_fmt(stall)} us at sample {_fmt(run['longest_stall_sample'])} "
            f"(floor {_fmt(floor['lateness_max_us'])} us, {_ratio(stall, floor['lateness_max_us'])}; "
            f"lone sleeper {_fmt(timer['lateness_max_us'])} us)",
            _verdict(stall is not None and stall <= 2 * ts_s * 1e6, quiet),
            load_avg_1m=load,
        ),
        _row(
            f"real time {label}: answer latency p50 / p99 (feedback stamp -> command put)",
            "(report, vs floor)",
            f"{_fmt(run['answer_latency_p50_us'])} / {_fmt(run['answer_latency_p99_us'])} us "
            f"(floor {_fmt(floor['latency_p50_us'])} / {_fmt(floor['latency_p99_us'])}; "
            f"{_ratio(run['answer_latency_p50_us'], floor['latency_p50_us'])} / "
            f"{_ratio(run['answer_latency_p99_us'], floor['latency_p99_us'])}); of it received -> put "
            f"{_fmt(run.get('answer_processing_p50_us'))} / {_fmt(run.get('answer_processing_p99_us'))} us",
            None,
            load_avg_1m=load,
        ),
        _row(
            f"real time {label}: RT throttling during the run",
            "no",
            throttling,
            _verdict(throttling == "no", quiet) if decided else None,
            load_avg_1m=load,
        ),
    ]
    return rows


def lockstep_rows(samples: int, settle_s: float) -> list[dict[str, Any]]:
    """Lockstep over Zenoh against the floor's strict round trip (the target) and, as a report, against
    the floor with two samples in flight, as the emulator runs (its feedback k+1 does not wait for the
    answers to k): the second ratio is the cost of rc-hil's code alone, the overlap being in both."""
    load_floor = settle(settle_s)
    steal = StealMeter()
    floor = bench_floor.run_floor(0.0005, samples, 0, lockstep=True)
    load_alike = settle(settle_s)
    alike = bench_floor.run_floor(0.0005, samples, 0, lockstep=True, lockstep_depth=2)
    load_loop = settle(settle_s)
    cycles = max(1, round(samples / 10_000))  # a period is 20 knots of 500 samples at the defaults
    run = bench_loop.run_up("lockstep", 0.0005, cycles=cycles)
    steal_pct = steal.percent()
    quiet = all(load < QUIET_LOAD for load in (load_floor, load_alike, load_loop)) and _steal_quiet(steal_pct)
    rate, floor_rate, alike_rate = run["samples_per_s"], floor["samples_per_s"], alike["samples_per_s"]
    measured = f"{run['lockstep_timeouts']} timeouts; host steal {_fmt(steal_pct, 2, ' %')}"
    return [
        _row(
            "lockstep over Zenoh vs the floor's lockstep (normal priority)",
            ">= 0.8x the floor (within 1.25x)",
            f"{_fmt(rate)} vs {_fmt(floor_rate)} samples/s ({_ratio(rate, floor_rate)}; {measured})",
            _verdict(rate is not None and rate >= 0.8 * floor_rate, quiet),
            load_avg_1m=max(load_floor, load_loop),
            floor=floor,
            run=run,
        ),
        _row(
            "lockstep over Zenoh vs the floor with two samples in flight, as the emulator",
            "(report)",
            f"{_fmt(rate)} vs {_fmt(alike_rate)} samples/s ({_ratio(rate, alike_rate)}; CPU loop "
            f"{_fmt(_loop_cpu(run))} % vs floor {_fmt(alike['cpu_loop_pct'])} %)",
            None,
            load_avg_1m=max(load_alike, load_loop),
            floor=alike,
        ),
    ]


def lockstep_inproc_row(samples: int, settle_s: float) -> dict[str, Any]:
    # The in-process runner's own entry (services/launcher/inproc.py), as bench_inproc.py measures it.
    from services.launcher.inproc import load_setup, simulate
    from services.launcher.run_config import RunConfig, Transport

    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(out_dir=Path(tmp), transport=Transport.INPROC, rc_start_cycle=1)
        setup = load_setup(config)
    load = settle(settle_s)
    rates = []
    for record in (False, True):
        result = simulate(setup if not record else load_setup(config), samples, record=record)
        rates.append(result.samples_per_s)
    return _row(
        "lockstep in-process (--transport inproc)",
        ">= 50,000 samples/s",
        f"{_fmt(rates[0])} samples/s ({_fmt(rates[1])} with the per-sample recording)",
        _verdict(rates[0] >= 50_000.0, load < QUIET_LOAD),
        load_avg_1m=load,
    )


def numerics_rows(repeats: int, settle_s: float) -> list[dict[str, Any]]:
    load = settle(settle_s)
    n, n_per, periods, degree = 20, 500, 100, 3
    rng = np.random.default_rng(0)
    via = 0.05 + 0.04 * np.sin(2 * np.pi * np.arange(n) / n) + 0.002 * rng.standard_normal(n)
    control = np.tile(periodic_control_points(via, degree), periods)
    coefficients = np.concatenate([np.zeros(degree), control])
    knots = np.arange(-degree, control.size + degree + 1, dtype=float)
    spline = BSpline(knots, coefficients, degree)
    x = np.arange(n * n_per * periods) / n_per
    t_ours, t_scipy = best_of_interleaved(
        [lambda: generate(control, degree, n_per), lambda: spline(x)], repeats
    )
    stream_us = streaming_cost_us(control, degree, n_per, 400)
    feedback = DriveFeedback(
        123456, 1_700_000_000_000_000_000, 0x1013, DriveState.OPERATION_ENABLED, 0, 0, -1, 1, 1
    )
    data = feedback.encode()
    command = DriveCommand(123456, int(ControlWord.operate()), -1500)
    decode_us = _best_us(lambda: DriveFeedback.decode(data))
    encode_us = _best_us(command.encode)
    quiet = load < QUIET_LOAD
    return [
        _row(
            "generate (p=3, 1e6 samples) vs scipy BSpline",
            ">= 10x faster",
            f"{t_scipy / t_ours:.1f}x ({t_ours * 1e3:.1f} ms vs scipy {t_scipy * 1e3:.1f} ms)",
            _verdict(t_scipy / t_ours >= 10.0, quiet),
            load_avg_1m=load,
        ),
        _row(
            "streaming B-spline (push + step)",
            "(report)",
            f"{stream_us:.2f} us/sample",
            None,
            load_avg_1m=load,
        ),
        _row(
            "frame codec: DriveFeedback decode + DriveCommand encode",
            "(report)",
            f"{decode_us:.2f} + {encode_us:.2f} us",
            None,
            load_avg_1m=load,
        ),
    ]


def _best_us(fn: Callable[[], object], number: int = 20_000) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def two_hosts_rows(duration_s: float, settle_s: float) -> list[dict[str, Any]]:
    """The network hop's cost (report rows): the same real-time loop on one host and across two."""
    from benchmarks import bench_two_hosts  # needs the tests' namespace harness: only with --two-hosts

    ts_s = bench_two_hosts.DEFAULT_TS_S
    rows = []
    for name, figure in (
        ("one_host_clients", "one host, clients of one router"),
        ("two_hosts", "two hosts (namespaces), a router each, linked"),
    ):
        load = settle(settle_s)
        run = bench_two_hosts.run_named(name, ts_s, duration_s)
        rows.append(
            _row(
                f"network hop, Ts = {ts_s * 1e3:.0f} ms: {figure}",
                "(report)",
                f"answer latency p50/p99/max {_fmt(run['answer_latency_p50_us'])} / "
                f"{_fmt(run['answer_latency_p99_us'])} / {_fmt(run['answer_latency_max_us'])} us, "
                f"missed slots {_fmt(run['missed_slots_percent'], 3)} %, late {run['late_commands']}, "
                f"faults {run['faults']}",
                None,
                load_avg_1m=max(load, run["load_avg_1m"]),
            )
        )
    return rows


def print_table(rows: list[dict[str, Any]]) -> None:
    widths = [max(len(str(r[k])) for r in rows) for k in ("figure", "target")]
    head = f"{'figure':<{widths[0]}}  {'target':<{widths[1]}}  {'pass':<4}  {'load':>5}  measured"
    print(head)
    print("-" * len(head))
    for r in rows:
        verdict = {True: "PASS", False: "FAIL", None: "-", "noisy": "NOISY"}[r["pass"]]
        print(
            f"{r['figure']:<{widths[0]}}  {r['target']:<{widths[1]}}  {verdict:<4}  "
            f"{r['load_avg_1m']:>5.1f}  {r['measured']}"
        )


def markdown_table(report: dict[str, Any]) -> str:
    """The table as Markdown (for the README's performance section)."""
    lines = ["| figure | target | measured | pass | load avg |", "|---|---|---|---|---|"]
    for r in report["rows"]:
        verdict = {True: "pass", False: "**FAIL**", None: "-", "noisy": "noisy (load or steal)"}[r["pass"]]
        lines.append(
            f"| {r['figure']} | {r['target']} | {r['measured']} | {verdict} | {r['load_avg_1m']:.1f} |"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of each real-time run")
    parser.add_argument("--quick", action="store_true", help="~10 s runs instead of the full ones")
    parser.add_argument("--settle", type=float, default=180.0, help="longest wait for a quiet box, s")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON file for the table")
    parser.add_argument("--markdown", type=Path, help="only print the table of this JSON file as Markdown")
    parser.add_argument(
        "--two-hosts", action="store_true", help="also the network-hop rows (root: network namespaces)"
    )
    args = parser.parse_args()
    if args.markdown is not None:
        print(markdown_table(json.loads(args.markdown.read_text())))
        return 0
    duration = 10.0 if args.quick else args.duration
    started = time.monotonic()
    rows: list[dict[str, Any]] = []
    for ts_s in (0.0005, 0.00025):
        rows += realtime_rows(ts_s, duration, args.settle)
    rows += lockstep_rows(20_000 if args.quick else 60_000, args.settle)
    rows.append(lockstep_inproc_row(20_000 if args.quick else 100_000, args.settle))
    rows += numerics_rows(3 if args.quick else 7, args.settle)
    if args.two_hosts:
        rows += two_hosts_rows(duration, args.settle)
    print_table(rows)
    report = {
        "generated": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "cpus": os.cpu_count(),
        "wall_s": round(time.monotonic() - started, 1),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"\nwritten to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
