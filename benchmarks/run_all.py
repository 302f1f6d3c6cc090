"""Every rc-hil benchmark in one run: one table (figure, target, measured, pass/fail), also written as JSON.

Run: ``.venv/bin/python benchmarks/run_all.py`` (60 s real-time run) or ``--quick`` (~10 s runs);
``--out FILE`` for the JSON (default ``benchmarks/results/latest.json``, not committed).

Figures (issue 7), each with the box's 1-minute load average when it was measured (the machine is shared;
wall-clock figures move with the load):

1. real time, Ts = 500 µs, the full loop over Zenoh (``rc-hil up --rt-priority 10``: router + five
   processes, the control path SCHED_FIFO) for ``--duration`` s, and a shorter run without it: late +
   missing commands in % of samples, feedback->command latency p50/p99, the emulator's wake-up jitter
   p99, monitor gaps summed over every key; then the smallest Ts that holds <= 0.1 % misses: down
   through 400, 300, 250 µs while 500 µs holds, otherwise up through 1, 2, 5 ms, so the table names the
   rate the box does hold (300 µs runs with T = 0.24 s, since T / Ts must be whole);
2. lockstep over Zenoh: the emulator's samples/s (``rc-hil up --mode lockstep``, with and without
   ``--rt-priority``);
3. lockstep in-process (``--transport inproc``): samples/s of the same step objects in one process;
4. the monitor's CPU in % of one core during run 1 (``/proc/<pid>/stat``), and on the same 2 kHz stream
   with the monitor alone on the box (``bench_monitor.py``'s ``zenoh`` measurement);
5. core numerics: ``generate`` against scipy's ``BSpline`` (ratio), streaming µs per sample; the frame
   codec (``DriveFeedback`` decode + ``DriveCommand`` encode, the per-sample wire work of a node).

Peers measured in the same run: raw Zenoh ping-pong between two bare Python processes (the floor of the
control path; ratio = loop latency / ping-pong round trip), scipy for the numerics.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import tempfile
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import BSpline

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_loop  # noqa: E402
import bench_monitor  # noqa: E402
import bench_pingpong  # noqa: E402
from bench_bspline import best_of_interleaved, streaming_cost_us  # noqa: E402

from protocols.frames import ControlWord, DriveCommand, DriveFeedback, DriveState  # noqa: E402
from services.rc_trajectory.bspline import generate, periodic_control_points  # noqa: E402

DEFAULT_OUT = ROOT / "benchmarks" / "results" / "latest.json"
MISS_LIMIT_PERCENT = 0.1
SMALLER_TS_S = (0.0004, 0.0003, 0.00025)
LARGER_TS_S = (0.001, 0.002, 0.005)  # searched when 500 us misses; each divides T = 0.25 s
KNOT_SPAN_FOR_TS = {0.0003: 0.24}  # T / Ts must be a whole number of samples (eq. 1)
RT_PRIORITY = 10
RT = ("--rt-priority", str(RT_PRIORITY))  # rc-hil up option used for the headline figures


def _row(figure: str, target: str, measured: str, passed: bool | None, **detail: Any) -> dict[str, Any]:
    return {"figure": figure, "target": target, "measured": measured, "pass": passed, **detail}


def _fmt(value: float | None, digits: int = 0, unit: str = "") -> str:
    if value is None:
        return "n/a"
    return f"{value:,.{digits}f}{unit}"


def realtime_rows(duration_s: float, search_s: float, pingpong: dict[str, float]) -> list[dict[str, Any]]:
    """Figures 1 and 4 from one 500 µs run with ``--rt-priority``, one without, then the smallest Ts."""
    run = bench_loop.run_up("realtime", 0.0005, duration_s=duration_s, extra=RT)
    plain = bench_loop.run_up("realtime", 0.0005, duration_s=search_s)
    load = run["load_avg_1m"]
    rows = [
        _row(
            "real time 500 us: late + missing commands",
            "<= 0.1 % of samples",
            f"{_fmt(run['late_missed_percent'], 3, ' %')} ({run['late_commands']} late, "
            f"{run['missed_commands']} missing of {run['samples']:,}; without --rt-priority "
            f"{_fmt(plain['late_missed_percent'], 3, ' %')} in {search_s:.0f} s)",
            run["late_missed_percent"] is not None and run["late_missed_percent"] <= MISS_LIMIT_PERCENT,
            load_avg_1m=load,
            run=run,
            without_rt_priority=plain,
        ),
        _row(
            "real time 500 us: feedback->command latency p50 / p99",
            "p99 <= 250 us",
            f"{_fmt(run['latency_p50_us'])} / {_fmt(run['latency_p99_us'])} us "
            f"(without --rt-priority {_fmt(plain['latency_p50_us'])} / {_fmt(plain['latency_p99_us'])}; "
            f"ping-pong floor {pingpong['p50_us']:.0f} / {pingpong['p99_us']:.0f} us; "
            f"ratio {_ratio(run['latency_p50_us'], pingpong['p50_us'])} / "
            f"{_ratio(run['latency_p99_us'], pingpong['p99_us'])})",
            run["latency_p99_us"] is not None and run["latency_p99_us"] <= 250.0,
            load_avg_1m=load,
            peer=pingpong,
        ),
        _row(
            "real time 500 us: emulator wake-up jitter p99",
            "<= 100 us",
            f"{_fmt(run['jitter_p99_us'])} us (max {_fmt(run['jitter_max_us'])} us, "
            f"{run['overruns']} overruns; without --rt-priority p99 {_fmt(plain['jitter_p99_us'])} us, "
            f"{plain['overruns']} overruns)",
            run["jitter_p99_us"] is not None and run["jitter_p99_us"] <= 100.0,
            load_avg_1m=load,
        ),
        _row(
            "real time 500 us: monitor gaps on every key",
            "0",
            f"{run['monitor_gaps_total']} over {run['monitor_keys']} keys",
            run["monitor_gaps_total"] == 0 and run["monitor_keys"] > 0,
            load_avg_1m=load,
        ),
        _row(
            "monitor CPU inside the 2 kHz loop run (both cores shared with the loop)",
            "< 25 % of one core",
            f"{_fmt(run['cpu_percent'].get('monitor'), 1, ' %')} (all: "
            + ", ".join(f"{k} {v:.0f}" for k, v in sorted(run["cpu_percent"].items()))
            + ")",
            run["cpu_percent"].get("monitor") is not None and run["cpu_percent"]["monitor"] < 25.0,
            load_avg_1m=load,
        ),
    ]
    held = 0.0005 if rows[0]["pass"] else None
    tried = {}
    searching_down = held is not None  # down from 500 us while it holds, else up until one holds
    for ts_s in SMALLER_TS_S if searching_down else LARGER_TS_S:
        other = bench_loop.run_up(
            "realtime", ts_s, duration_s=search_s, knot_span_s=KNOT_SPAN_FOR_TS.get(ts_s), extra=RT
        )
        tried[f"{ts_s * 1e6:.0f} us"] = {
            "late_missed_percent": other["late_missed_percent"],
            "jitter_p99_us": other["jitter_p99_us"],
            "latency_p99_us": other["latency_p99_us"],
            "load_avg_1m": other["load_avg_1m"],
        }
        pct = other["late_missed_percent"]
        holds = pct is not None and pct <= MISS_LIMIT_PERCENT
        if holds:
            held = ts_s
        if holds != searching_down:  # down: stop at the first Ts that misses; up: at the first that holds
            break
    rows.append(
        _row(
            "smallest Ts holding <= 0.1 % misses",
            "aim 250 us",
            ("none" if held is None else f"{held * 1e6:.0f} us")
            + " (500 us: "
            + _fmt(run["late_missed_percent"], 3, " %")
            + "".join(f"; {k}: {_fmt(v['late_missed_percent'], 3, ' %')}" for k, v in tried.items())
            + ")",
            held is not None and held <= 0.00025,
            load_avg_1m=max([v["load_avg_1m"] for v in tried.values()] or [load]),
            tried=tried,
        )
    )
    return rows


def _ratio(value: float | None, floor: float) -> str:
    return "n/a" if value is None or floor <= 0 else f"{value / floor:.1f}x"


def lockstep_zenoh_row(cycles: int) -> dict[str, Any]:
    run = bench_loop.run_up("lockstep", 0.0005, cycles=cycles, extra=RT)
    plain = bench_loop.run_up("lockstep", 0.0005, cycles=1)
    rate = run["samples_per_s"]
    return _row(
        "lockstep over Zenoh",
        ">= 5,000 samples/s (aim 10,000)",
        f"{_fmt(rate)} samples/s ({run['samples']:,} samples, {run['lockstep_timeouts']} timeouts, "
        f"latency p50 {_fmt(run['latency_p50_us'])} us; "
        f"without --rt-priority {_fmt(plain['samples_per_s'])})",
        rate is not None and rate >= 5000.0,
        load_avg_1m=run["load_avg_1m"],
        run=run,
        without_rt_priority=plain,
    )


def monitor_alone_row(seconds: float) -> dict[str, Any]:
    """Figure 4 as the issue words it: the whole 2 kHz stream, the monitor the only consumer of CPU."""
    period_ns = 500_000
    stream = bench_monitor.synthetic_stream(round(seconds * 1e9 / period_ns), period_ns)
    with tempfile.TemporaryDirectory(prefix="run_all_monitor_") as tmp:
        result = bench_monitor.bench_zenoh(stream, period_ns, Path(tmp))
    return _row(
        "monitor CPU, the whole 2 kHz stream over Zenoh, monitor alone (bench_monitor.py zenoh)",
        "< 25 % of one core",
        f"{result['cpu_percent']:.1f} % ({result['frames_received']:,} of {result['frames_sent']:,} frames, "
        f"{result['gaps']} gaps)",
        result["cpu_percent"] < 25.0 and result["gaps"] == 0,
        load_avg_1m=os.getloadavg()[0],
    )


def lockstep_inproc_row(samples: int) -> dict[str, Any]:
    # The in-process runner's own entry (services/launcher/inproc.py), as bench_inproc.py measures it.
    from services.launcher.inproc import load_setup, simulate
    from services.launcher.run_config import RunConfig, Transport

    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(out_dir=Path(tmp), transport=Transport.INPROC, rc_start_cycle=1)
        setup = load_setup(config)
    rates = []
    for record in (False, True):
        result = simulate(setup if not record else load_setup(config), samples, record=record)
        rates.append(result.samples_per_s)
    return _row(
        "lockstep in-process (--transport inproc)",
        ">= 50,000 samples/s",
        f"{_fmt(rates[0])} samples/s ({_fmt(rates[1])} with the per-sample recording)",
        rates[0] >= 50_000.0,
        load_avg_1m=os.getloadavg()[0],
    )


def numerics_rows(repeats: int) -> list[dict[str, Any]]:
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
    load = os.getloadavg()[0]
    return [
        _row(
            "generate (p=3, 1e6 samples) vs scipy BSpline",
            ">= 10x faster",
            f"{t_scipy / t_ours:.1f}x ({t_ours * 1e3:.1f} ms vs scipy {t_scipy * 1e3:.1f} ms)",
            t_scipy / t_ours >= 10.0,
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


def print_table(rows: list[dict[str, Any]]) -> None:
    widths = [max(len(str(r[k])) for r in rows) for k in ("figure", "target")]
    head = f"{'figure':<{widths[0]}}  {'target':<{widths[1]}}  {'pass':<4}  {'load':>5}  measured"
    print(head)
    print("-" * len(head))
    for r in rows:
        verdict = {True: "PASS", False: "FAIL", None: "-"}[r["pass"]]
        print(
            f"{r['figure']:<{widths[0]}}  {r['target']:<{widths[1]}}  {verdict:<4}  "
            f"{r['load_avg_1m']:>5.1f}  {r['measured']}"
        )


def markdown_table(report: dict[str, Any]) -> str:
    """The table as Markdown (for the README's performance section)."""
    lines = ["| figure | target | measured | pass | load avg |", "|---|---|---|---|---|"]
    for r in report["rows"]:
        verdict = {True: "pass", False: "**FAIL**", None: "-"}[r["pass"]]
        lines.append(
            f"| {r['figure']} | {r['target']} | {r['measured']} | {verdict} | {r['load_avg_1m']:.1f} |"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of the 500 us real-time run")
    parser.add_argument("--quick", action="store_true", help="~10 s runs instead of the full ones")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON file for the table")
    parser.add_argument("--markdown", type=Path, help="only print the table of this JSON file as Markdown")
    args = parser.parse_args()
    if args.markdown is not None:
        print(markdown_table(json.loads(args.markdown.read_text())))
        return 0
    duration = 10.0 if args.quick else args.duration
    search = 5.0 if args.quick else 20.0
    started = time.monotonic()
    pingpong = bench_pingpong.run(2000 if args.quick else 10_000, ("fifo",), ("peer",))
    floor = pingpong["results"]["fifo/peer"]
    rows = [
        _row(
            "peer: raw Zenoh ping-pong, two bare Python processes",
            "(floor)",
            f"{floor['p50_us']:.0f} / {floor['p99_us']:.0f} us round trip p50 / p99",
            None,
            load_avg_1m=pingpong["load_avg_1m"],
            peer=floor,
        )
    ]
    rows += realtime_rows(duration, search, floor)
    rows.append(lockstep_zenoh_row(1 if args.quick else 3))
    rows.append(monitor_alone_row(5.0 if args.quick else 10.0))
    rows.append(lockstep_inproc_row(20_000 if args.quick else 100_000))
    rows += numerics_rows(3 if args.quick else 7)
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
