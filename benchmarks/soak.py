"""Data soak (issue 8): the whole loop for a long run, then check that no recorded data was lost.

Runs ``rc-hil up`` (router and every service as separate processes, the product path) for ``--duration``
seconds (the issue: 10 minutes in real time) on a free loopback port, samples the resident memory of every
process of the run once a second (``VmRSS`` of ``/proc/<pid>/status``), and then checks:

* no gaps on any key of the recording (``summary.json["streams"][key]["gaps"] == 0``);
* ``summary.json`` complete (the whole-loop keys, a pid and counters per service, timing);
* the recording readable with ``rr.chunk.RrdReader`` and holding a feedback row per sample;
* resident memory of every process bounded: prints first / max / last and the growth after warm-up.

::

    .venv/bin/python -m benchmarks.soak --duration 600            # the issue's 10-minute real-time soak
    .venv/bin/python -m benchmarks.soak --duration 30 --mode lockstep

CI runs a 30 s version (``tests/test_soak.py``). In lockstep ``--duration`` is sample time, as for
``rc-hil up``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import subprocess
import sys
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rerun as rr

SUMMARY_KEYS = ("config", "services", "cycles", "stable", "stability_reason", "timing", "streams")
SUMMARY_KEYS_ALL = (*SUMMARY_KEYS, "rejected_frames")
SERVICES = ("router", "emulator", "controller", "disturbance", "trajectory", "monitor")
WARMUP_FRACTION = 0.2  # memory growth is measured from this point of the run on


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def rss_kib(pid: int) -> int | None:
    """``VmRSS`` of ``pid`` in KiB, ``None`` once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def children(pid: int) -> dict[int, str]:
    """Direct children of ``pid`` with the ``rc-hil`` subcommand each runs (from ``/proc``)."""
    found: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
            if ppid != pid:
                continue
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        words = [a.decode(errors="replace") for a in argv if a]
        if not words:
            continue  # exited, not yet reaped
        name = words[words.index("services.cli") + 1] if "services.cli" in words[:-1] else words[-1]
        found[int(entry.name)] = name
    return found


@dataclass
class MemoryTrace:
    """RSS samples per process name: ``(seconds since start, KiB)``."""

    samples: dict[str, list[tuple[float, int]]] = field(default_factory=dict)

    def add(self, name: str, t_s: float, kib: int) -> None:
        self.samples.setdefault(name, []).append((t_s, kib))

    def figures(self, duration_s: float) -> dict[str, dict[str, float]]:
        """Per process: first, max, last RSS (MiB) and growth from the warm-up point to the end (MiB)."""
        out: dict[str, dict[str, float]] = {}
        for name, series in sorted(self.samples.items()):
            values = [kib for _, kib in series]
            warm = [kib for t, kib in series if t >= WARMUP_FRACTION * duration_s] or values
            out[name] = {
                "samples": len(values),
                "first_mib": values[0] / 1024,
                "max_mib": max(values) / 1024,
                "last_mib": values[-1] / 1024,
                "growth_after_warmup_mib": (warm[-1] - warm[0]) / 1024,
                # Growth over the last half alone: a step during warm-up shows here as 0, a leak as half.
                "growth_last_half_mib": (values[-1] - values[len(values) // 2]) / 1024,
                "every_10s_mib": [round(kib / 1024, 1) for kib in values[::10]],
            }
        return out


@dataclass
class SoakReport:
    """What a soak run found; ``problems`` is empty when every check passed."""

    out_dir: Path
    wall_s: float
    returncode: int
    summary: dict[str, Any]
    memory: dict[str, dict[str, float]]
    recording_rows: Counter[str]
    problems: list[str]

    def print(self) -> None:
        timing = self.summary.get("timing", {})
        print(f"run {self.out_dir}: rc-hil up exit {self.returncode}, {self.wall_s:.1f} s wall")
        print(f"timing: {json.dumps(timing)}")
        print("streams (received / gaps):")
        for key, entry in sorted(self.summary.get("streams", {}).items()):
            print(f"  {key:45s} {entry.get('received', 0):9d} {entry.get('gaps', 0):6d}")
        print("resident memory (MiB): first / max / last, growth after warm-up / over the last half")
        for name, fig in self.memory.items():
            print(
                f"  {name:12s} {fig['first_mib']:7.1f} {fig['max_mib']:7.1f} {fig['last_mib']:7.1f}"
                f"  {fig['growth_after_warmup_mib']:+7.1f} {fig['growth_last_half_mib']:+7.1f}"
                f"  ({fig['samples']:.0f} samples; every 10 s in soak.json)"
            )
        rows = sum(self.recording_rows.values())
        print(f"recording: {rows} rows in {len(self.recording_rows)} entities")
        print("problems: " + ("none" if not self.problems else "; ".join(self.problems)))


def recording_rows(out_dir: Path) -> Counter[str]:
    rows: Counter[str] = Counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*footer.*")
        for path in sorted(out_dir.glob("recording*.rrd")):
            for chunk in rr.chunk.RrdReader(path).stream():
                if not chunk.is_static:
                    rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    return rows


def soak(
    duration_s: float,
    out_dir: Path,
    mode: str = "realtime",
    extra: tuple[str, ...] = (),
    rss_period_s: float = 1.0,
    max_rss_mib: float = 800.0,
) -> SoakReport:
    """Run ``rc-hil up`` for ``duration_s`` and check data completeness and memory (see module doc)."""
    argv = [sys.executable, "-m", "services.cli", "up", "--mode", mode, "--duration", repr(duration_s)]
    argv += ["--out", str(out_dir), "--router-listen", f"tcp/127.0.0.1:{free_port()}", "--grpc-port", "0"]
    argv += list(extra)
    memory = MemoryTrace()
    start = time.monotonic()
    log = (out_dir.parent / f"{out_dir.name}-up.log").open("wb")
    up = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=Path(__file__).resolve().parents[1])
    try:
        limit_s = 300.0 + (duration_s if mode == "realtime" else 20 * duration_s)
        while up.poll() is None:
            t_s = time.monotonic() - start
            if t_s > limit_s:
                raise TimeoutError(f"rc-hil up still running after {limit_s:.0f} s")
            for pid, name in children(up.pid).items():
                kib = rss_kib(pid)
                if kib is not None:
                    memory.add(name, t_s, kib)
            kib = rss_kib(up.pid)
            if kib is not None:
                memory.add("up", t_s, kib)
            with contextlib.suppress(subprocess.TimeoutExpired):
                up.wait(timeout=rss_period_s)  # the sampling period; returns at once when the run ends
    finally:
        if up.poll() is None:
            up.terminate()
            try:
                up.wait(timeout=30)
            except subprocess.TimeoutExpired:
                up.kill()
                up.wait()
        log.close()
    wall_s = time.monotonic() - start
    problems: list[str] = []
    if up.returncode != 0:
        problems.append(f"rc-hil up exited with {up.returncode}")
    summary_path = out_dir / "summary.json"
    summary: dict[str, Any] = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    if not summary:
        problems.append("no summary.json")
    missing = [k for k in SUMMARY_KEYS_ALL if k not in summary]
    if missing:
        problems.append(f"summary.json lacks {missing}")
    for name in SERVICES:
        entry = summary.get("services", {}).get(name)
        if not isinstance(entry, dict) or not isinstance(entry.get("pid"), int):
            problems.append(f"summary.json has no pid for {name}")
    for key, entry in summary.get("streams", {}).items():
        if entry.get("gaps", 0):
            problems.append(f"{entry['gaps']} gaps on {key}")
    timing = summary.get("timing", {})
    if not timing.get("samples"):
        problems.append("timing.samples missing")
    try:
        rows = recording_rows(out_dir)
    except Exception as exc:  # a recording that cannot be read is the finding, not a crash of the script
        rows = Counter()
        problems.append(f"recording unreadable: {exc}")
    feedback_rows = rows.get("axis_A/feedback/position_mm", 0)
    if timing.get("samples") and feedback_rows < timing["samples"]:
        problems.append(f"recording has {feedback_rows} feedback rows for {timing['samples']} samples")
    figures = memory.figures(wall_s)
    for name, fig in figures.items():
        if fig["max_mib"] > max_rss_mib:
            problems.append(f"{name} RSS {fig['max_mib']:.0f} MiB > {max_rss_mib:.0f} MiB")
    return SoakReport(out_dir, wall_s, up.returncode, summary, figures, rows, problems)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--duration", type=float, default=600.0, help="run length [s] (lockstep: sample time)"
    )
    parser.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--out", type=Path, default=Path("runs") / time.strftime("soak-%Y%m%d-%H%M%S"))
    parser.add_argument("--knot-span", type=float, default=0.25)
    args = parser.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = soak(args.duration, args.out, args.mode, ("--knot-span", repr(args.knot_span)))
    report.print()
    (args.out / "soak.json").write_text(
        json.dumps({"wall_s": report.wall_s, "memory": report.memory, "problems": report.problems}, indent=2)
    )
    return 0 if not report.problems else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
