"""What a network hop costs: the real-time loop split across two hosts against the same loop on one host.

Run (root, for the network namespaces): ``.venv/bin/python -m benchmarks.bench_two_hosts --ts 0.002
--duration 30``. Prints one JSON object with three runs of the same ``rc-hil up`` options:

* ``one_host_peers``: ``rc-hil up`` as on one machine by default (peers, direct links);
* ``one_host_clients``: ``rc-hil up --zenoh-mode client``, every frame through the one router (the
  topology of the split rig without the hop);
* ``two_hosts``: the split-rig recipe in docs/real-drive.md, "Across machines" (``rc-hil up --only
  emulator`` in a *drive* network namespace, ``rc-hil up --only
  monitor,disturbance,controller,trajectory --router-connect ...`` in a *control* namespace, one router
  each, linked over a veth pair: ``tests/netns_harness.py``).

Each row has the feedback->command answer latency (p50/p99/max, feedback stamp to command put, worst of
controller and disturbance), the missed command slots (two per sample) and late commands the emulator
counted, faults, and the load average (the box is shared: compare rows taken in one quiet window). A veth
pair is not a cable: it has no wire delay, so ``two_hosts`` prices the extra router and the link's TCP
stack, not a real network's latency.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks import bench_loop
from tests.netns_harness import create_two_hosts, remove_two_hosts, start_split_rig

ROOT = Path(__file__).resolve().parents[1]

DEFAULT_TS_S = 0.002
DEFAULT_KNOT_SPAN_S = 0.1
ONE_HOST_OPTIONS = {"one_host_peers": (), "one_host_clients": ("--zenoh-mode", "client")}


def _common(ts_s: float, duration_s: float, knot_span_s: float, rig: str, out: Path) -> list[str]:
    argv = ["--mode", "realtime", "--ts", repr(ts_s), "--duration", repr(duration_s)]
    return [*argv, "--knot-span", repr(knot_span_s), "--rig", rig, "--grpc-port", "0", "--out", str(out)]


def run_two_hosts(ts_s: float, duration_s: float, knot_span_s: float, timeout_s: float) -> dict[str, Any]:
    """The split rig in two namespaces; the figures of the control side's ``summary.json``."""
    with tempfile.TemporaryDirectory(prefix="rc-hil-bench-2h-") as tmp:
        run_dir = Path(tmp)
        hosts = create_two_hosts(run_dir)
        load_before = os.getloadavg()[0]
        started = time.monotonic()
        try:
            drive_out, control_out = run_dir / "drive-run", run_dir / "control-run"
            start_split_rig(
                hosts,
                _common(ts_s, duration_s, knot_span_s, "hop", drive_out),
                _common(ts_s, duration_s, knot_span_s, "hop", control_out),
            )
            codes = {}
            for name, host in (("control", hosts.control), ("drive", hosts.drive)):
                try:
                    codes[name] = host.processes["up"].wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    codes[name] = None
            if codes != {"control": 0, "drive": 0}:
                logs = f"control:\n{hosts.control.log('up')}\ndrive:\n{hosts.drive.log('up')}"
                raise RuntimeError(f"split rig failed {codes}:\n{logs}")
            summary = json.loads((control_out / "summary.json").read_text())
        finally:
            remove_two_hosts(hosts)
    return bench_loop.figures_of(summary, {}, load_before, time.monotonic() - started)


def run_named(
    name: str,
    ts_s: float = DEFAULT_TS_S,
    duration_s: float = 30.0,
    knot_span_s: float = DEFAULT_KNOT_SPAN_S,
    timeout_s: float = 600.0,
) -> dict[str, Any]:
    """One of the three runs by name (``one_host_peers``, ``one_host_clients``, ``two_hosts``)."""
    if name in ONE_HOST_OPTIONS:
        return bench_loop.run_up(
            "realtime",
            ts_s,
            duration_s=duration_s,
            knot_span_s=knot_span_s,
            extra=ONE_HOST_OPTIONS[name],
            timeout_s=timeout_s,
        )
    return run_two_hosts(ts_s, duration_s, knot_span_s, timeout_s)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ts", type=float, default=DEFAULT_TS_S, help="sample period Ts in s (0.002)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of real time per run")
    parser.add_argument("--knot-span", type=float, default=DEFAULT_KNOT_SPAN_S, help="knot span T in s")
    parser.add_argument("--timeout", type=float, default=600.0, help="longest wait for one run, s")
    parser.add_argument(
        "--only", choices=("one_host_peers", "one_host_clients", "two_hosts"), action="append"
    )
    args = parser.parse_args()
    if os.geteuid() != 0:
        print("bench_two_hosts: network namespaces need root ('ip netns add')", file=sys.stderr)
        return 2
    wanted = args.only or ["one_host_peers", "one_host_clients", "two_hosts"]
    result: dict[str, Any] = {"ts_s": args.ts, "duration_s": args.duration, "cpus": os.cpu_count()}
    for name in wanted:
        result[name] = run_named(name, args.ts, args.duration, args.knot_span, args.timeout)
    print(json.dumps(result, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
