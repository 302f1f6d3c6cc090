"""Raw Zenoh ping-pong between two bare Python processes: the floor under the control path's latency.

Run: ``.venv/bin/python -m benchmarks.bench_pingpong [--n 5000] [--receive fifo|callback|poll]``.
Prints one JSON object: round-trip p50/p99/max in µs and the CPU time per round trip of each process.

An embedded router on a free loopback port; this process (ping) puts a ``DriveCommand``-sized payload on
one key, a child process (pong) answers each with a ``DriveFeedback``-sized payload on another, both with
the control stream's QoS and both in peer mode (``--zenoh-mode client`` routes through the router). No
rc-hil frame decoding or step objects: what is left of the loop's latency beyond this is rc-hil's.

Receive styles compared (``--receive``):

* ``fifo``: a Zenoh ``FifoChannel`` and its blocking ``recv()`` (the wait happens in Rust, without the GIL);
* ``callback``: a callback on the Zenoh network thread feeding a ``queue.SimpleQueue`` (``get`` with a
  timeout), the bus seam's style before this benchmark;
* ``poll``: ``try_recv()`` in a busy loop (lowest latency, one core burnt per process).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import zenoh

from protocols.router import RouterSettings, open_router
from protocols.session import resolve_settings, zenoh_config

PING_KEY = "hil/pingpong/drive/A/command"
PONG_KEY = "hil/pingpong/drive/A/feedback"
PAYLOAD = bytes(24)  # a DriveCommand is ~12 bytes, a DriveFeedback ~30
START = b"start" + bytes(19)  # first timed ping: the pong resets its CPU count
END = b"end"
RECEIVE_STYLES = ("fifo", "callback", "poll")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def cpu_s() -> float:
    times = os.times()
    return times.user + times.system


class Receiver:
    """One subscriber read in one of :data:`RECEIVE_STYLES`."""

    def __init__(self, session: zenoh.Session, key: str, style: str) -> None:
        self.style = style
        if style == "callback":
            self._queue: queue.SimpleQueue[bytes] = queue.SimpleQueue()
            put = self._queue.put
            handler: Any = zenoh.handlers.Callback(lambda s: put(s.payload.to_bytes()), indirect=False)
        else:
            handler = zenoh.handlers.FifoChannel(1024)
        self.subscriber = session.declare_subscriber(key, handler)

    def poll(self, timeout_s: float) -> bool:
        """Take one message if one arrives within ``timeout_s`` (start-up handshake only)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.style == "callback":
                try:
                    self._queue.get(timeout=0.01)
                    return True
                except queue.Empty:
                    continue
            if self.subscriber.try_recv() is not None:
                return True
            time.sleep(0.001)
        return False

    def recv(self) -> bytes:
        if self.style == "callback":
            return self._queue.get(timeout=5.0)
        if self.style == "fifo":
            return self.subscriber.recv().payload.to_bytes()
        while True:
            sample = self.subscriber.try_recv()
            if sample is not None:
                return sample.payload.to_bytes()


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(
        key,
        priority=zenoh.Priority.REAL_TIME,
        congestion_control=zenoh.CongestionControl.BLOCK,
        express=True,
        reliability=zenoh.Reliability.RELIABLE,
    )


def open_session(endpoint: str, mode: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(resolve_settings([endpoint], None, mode)))


def pong(endpoint: str, style: str, mode: str) -> None:
    """Child: answer every ping until the ``END`` payload; then print its CPU µs per answer."""
    with open_session(endpoint, mode) as session:
        out = publisher(session, PONG_KEY)
        inbox = Receiver(session, PING_KEY, style)
        print("ready", flush=True)
        answers = 0
        cpu0 = cpu_s()
        while (payload := inbox.recv()) != END:
            if payload == START:
                answers, cpu0 = 0, cpu_s()
            answers += 1
            out.put(PAYLOAD)
        print(json.dumps({"cpu_us": (cpu_s() - cpu0) / max(answers, 1) * 1e6}), flush=True)


def ping_pong(endpoint: str, style: str, mode: str, n: int, warmup: int = 200) -> dict[str, float]:
    """Round trips from this process to a pong child; µs percentiles and CPU µs per round trip."""
    total = n + warmup
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "benchmarks.bench_pingpong",
            "--pong",
            endpoint,
            "--receive",
            style,
            "--zenoh-mode",
            mode,
        ],
        cwd=Path(__file__).resolve().parents[1],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError("pong child did not start")
        with open_session(endpoint, mode) as session:
            out = publisher(session, PING_KEY)
            inbox = Receiver(session, PONG_KEY, style)
            # Handshake on an answer, not on matching: the first frames of a fresh peer link may be lost.
            deadline = time.monotonic() + 30.0
            while not inbox.poll(0.1):
                if time.monotonic() > deadline:
                    raise RuntimeError("pong child never answered")
                out.put(PAYLOAD)
            time.sleep(0.2)
            while inbox.poll(0.05):
                pass  # answers to the extra handshake pings
            rtts_ns = []
            cpu0 = 0.0
            for i in range(total):
                if i == warmup:
                    cpu0 = cpu_s()
                t0 = time.perf_counter_ns()
                out.put(START if i == warmup else PAYLOAD)
                inbox.recv()
                if i >= warmup:
                    rtts_ns.append(time.perf_counter_ns() - t0)
            ping_cpu_us = (cpu_s() - cpu0) / len(rtts_ns) * 1e6
            out.put(END)
            time.sleep(0.1)  # a closing session drops what is still queued
        try:
            line = child.communicate(timeout=10)[0].strip().splitlines()
        except subprocess.TimeoutExpired:
            line = []
        pong_cpu_us = json.loads(line[-1])["cpu_us"] if line else float("nan")
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    rtts_ns.sort()
    pick = lambda q: rtts_ns[min(len(rtts_ns) - 1, int(q * len(rtts_ns)))] / 1e3  # noqa: E731
    return {
        "p50_us": pick(0.5),
        "p99_us": pick(0.99),
        "max_us": rtts_ns[-1] / 1e3,
        "ping_cpu_us": ping_cpu_us,
        "pong_cpu_us": pong_cpu_us,
        "round_trips": len(rtts_ns),
    }


def run(n: int, styles: tuple[str, ...], modes: tuple[str, ...]) -> dict[str, Any]:
    """Every (receive style, mode) pair against one embedded router; load average alongside."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(RouterSettings((endpoint,)))
    try:
        results = {
            f"{style}/{mode}": ping_pong(endpoint, style, mode, n) for mode in modes for style in styles
        }
    finally:
        router.close()
    return {"load_avg_1m": os.getloadavg()[0], "results": results}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=5000, help="round trips per setting")
    parser.add_argument("--receive", choices=RECEIVE_STYLES, action="append", help="receive style(s)")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), action="append", help="session mode(s)")
    parser.add_argument("--pong", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    styles = tuple(args.receive or ("fifo",))
    modes = tuple(args.zenoh_mode or ("peer",))
    if args.pong:
        pong(args.pong, styles[0], modes[0])
        return 0
    print(json.dumps(run(args.n, styles, modes), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
