"""How far a live Rerun web view trails the loop, beside bare Rerun streaming the same data (issue 18).

Run ``.venv/bin/python -m benchmarks.bench_viewer`` (needs Chromium: Debian's ``chromium``). The viewer is
headless Chromium; its lag is read from the page itself: the viewer's state (``WebHandle.viewer_state``)
names the newest ``sample`` it has taken in (it follows the live stream), and the lag is the loop's
sample now minus that one, every second. Four runs, one after the other, Ts = 2 ms by default:

1. ``capture``: ``rc-hil up --mode realtime`` with no browser; ``rerun --save`` pulls the monitor's live
   stream into a file (the stream a viewer gets, thinned as the monitor sends it).
2. ``floor-idle``: bare Rerun (this process: a ``GrpcServerSink``, ``send_columns``) replays the
   captured stream paced by its ``time`` timeline to the same headless Chromium, nothing else running:
   the browser's own limit on this box.
3. ``floor-loaded``: the same replay while ``rc-hil up`` runs the loop again without a viewer: the
   browser's limit with the loop on the CPUs.
4. ``rc-hil``: ``rc-hil up --viewer web`` with the page open from the start, the lag measured against
   the drive's own time stamps (the emulator's feedback record batches, subscribed to over Zenoh).

A run's lag figures are p50 and max over the probes after the first data arrived, and the last one;
each run waits for the 1-minute load to fall below 0.5 first and reports it, with the host's steal.
The page draws with WebGL in software (SwiftShader): its cost grows with the window (``--size``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun_cli

from benchmarks.run_all import StealMeter
from protocols.frames import DriveFeedback, decode_record
from protocols.keys import Axis
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus
from services.monitor.layout import LIVE_NAME
from services.monitor.rerun_sink import default_blueprint, free_port, serve_web_viewer
from tools.browser import Page, port_open, stop, viewer_latest, wait_for

RIG = "bench"


@dataclass(frozen=True)
class Block:
    """One captured chunk, ready to be sent again: its entity, rows and the time it may be sent."""

    due_s: float
    entity: str
    sample: np.ndarray
    time_s: np.ndarray
    values: np.ndarray
    cycle: np.ndarray | None


def up_argv(args: argparse.Namespace, out: Path, *extra: str) -> list[str]:
    argv = [sys.executable, "-m", "services.cli", "up", "--mode", "realtime", "--ts", str(args.ts)]
    argv += ["--knot-span", str(args.knot_span), "--duration", str(args.seconds), "--rc-start", "2"]
    argv += ["--live-rate", repr(args.live_rate)]
    return [*argv, "--router-listen", "auto", "--out", str(out), *extra]


def capture(args: argparse.Namespace, work: Path) -> Path:
    """Run the loop once with a ``rerun --save`` client on the monitor's live stream; the saved file."""
    grpc_port = free_port()
    saved = work / "live.rrd"
    log = (work / "capture.log").open("wb")
    up = subprocess.Popen(
        up_argv(args, work / "capture", "--grpc-port", str(grpc_port)), stdout=log, stderr=log
    )
    binary = Path(rerun_cli.__file__).with_name("rerun")
    try:
        wait_for(lambda: port_open(grpc_port), 120, "the monitor's live stream")
        stream_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        save = [str(binary), "--save", str(saved), "--bind", "127.0.0.1", "--port", str(free_port())]
        client = subprocess.Popen(
            [*save, stream_url],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        up.wait(timeout=args.seconds + 180)
        time.sleep(1.0)
        stop(client)
    finally:
        stop(up)
        log.close()
    return saved


def load_blocks(path: Path) -> list[Block]:
    """The scalar chunks of a saved stream, in the order of the newest time each holds."""
    blocks: list[Block] = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*footer.*")
        for chunk in rr.chunk.RrdReader(path).stream():
            if chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            if "Scalars:scalars" not in batch.schema.names:
                continue
            rows = batch.column("Scalars:scalars").to_pylist()
            width = max(len(r) for r in rows)
            values = np.array([r + [np.nan] * (width - len(r)) for r in rows], dtype=np.float64)
            time_s = np.array([t.total_seconds() for t in batch.column("time").to_pylist()])
            cycle = None
            if "cycle" in batch.schema.names:
                cycle = np.array(batch.column("cycle").to_pylist(), dtype=np.int64)
            blocks.append(
                Block(
                    float(time_s.max()),
                    chunk.entity_path,
                    np.array(batch.column("sample").to_pylist(), dtype=np.int64),
                    time_s,
                    values[:, 0] if width == 1 else values,
                    cycle,
                )
            )
    blocks.sort(key=lambda b: b.due_s)
    return blocks


def wait_quiet(args: argparse.Namespace) -> float:
    """Wait (at most ``--quiet-wait`` s) for the 1-minute load to fall below ``--quiet-load``; the load."""
    deadline = time.monotonic() + args.quiet_wait
    while os.getloadavg()[0] >= args.quiet_load and time.monotonic() < deadline:
        time.sleep(5.0)
    return round(os.getloadavg()[0], 2)


def lag_figures(lags: list[float], first_s: float | None) -> dict[str, Any]:
    if not lags:
        return {"probes": 0, "first_data_s": first_s}
    return {
        "probes": len(lags),
        "first_data_s": None if first_s is None else round(first_s, 1),
        "lag_p50_s": round(float(np.median(lags)), 2),
        "lag_max_s": round(max(lags), 2),
        "lag_last_s": round(lags[-1], 2),
    }


def replay(args: argparse.Namespace, blocks: list[Block], loaded: bool, work: Path) -> dict[str, Any]:
    """Bare Rerun sends ``blocks`` paced in real time to a page in headless Chromium (``loaded``: while
    the loop runs without a viewer); the page's lag behind the replay clock."""
    load_before = wait_quiet(args)
    background = None
    if loaded:
        log = (work / "background.log").open("wb")
        background = subprocess.Popen(
            up_argv(args, work / "background", "--grpc-port", "0"), stdout=log, stderr=log
        )
        time.sleep(args.settle)
    grpc_port = free_port()
    stream = rr.RecordingStream("rc-hil-floor")
    stream.set_sinks(
        rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc_port, server_memory_limit="256MiB"),
        default_blueprint=default_blueprint(),
    )
    web, url = serve_web_viewer(f"rerun+http://127.0.0.1:{grpc_port}/proxy", free_port())
    page = Page(args.chromium, url, args.size)
    lags: list[float] = []
    first_s = None
    steal = StealMeter()
    try:
        started = time.monotonic()
        next_probe = started + 1.0
        for block in blocks:
            if block.due_s > args.seconds:
                break
            while (now := time.monotonic()) < started + block.due_s:
                time.sleep(min(0.05, started + block.due_s - now))
                if now >= next_probe:
                    next_probe += 1.0
                    shown = viewer_latest(page)
                    if shown is not None:
                        first_s = first_s if first_s is not None else now - started
                        lags.append(now - started - shown * args.ts)
            indexes = [
                rr.TimeColumn("sample", sequence=block.sample),
                rr.TimeColumn("time", duration=block.time_s),
            ]
            if block.cycle is not None:
                indexes.append(rr.TimeColumn("cycle", sequence=block.cycle))
            stream.send_columns(
                block.entity, indexes=indexes, columns=rr.Scalars.columns(scalars=block.values)
            )
    finally:
        page.close()
        stop(web)
        stream.disconnect()
        if background is not None:
            stop(background)
    return {
        **lag_figures(lags, first_s),
        "load_before": load_before,
        "steal_percent": steal.percent(),
    }


def loop_with_viewer(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """``rc-hil up --viewer web`` with the page open from the start; lag against the drive's stamps."""
    out = work / "rc-hil"
    router_port = free_port()
    argv = up_argv(
        args, out, "--viewer", "web", "--web-port", str(free_port()), "--grpc-port", str(free_port())
    )
    argv[argv.index("--router-listen") + 1] = f"tcp/127.0.0.1:{router_port}"
    load_before = wait_quiet(args)
    log = (work / "rc-hil.log").open("wb")
    steal = StealMeter()
    up = subprocess.Popen(argv, stdout=log, stderr=log)
    bus = page = None
    lags: list[float] = []
    first_s = None
    try:
        wait_for(lambda: (out / LIVE_NAME).exists(), 120, "the monitor's live.json")
        page = Page(args.chromium, json.loads((out / LIVE_NAME).read_text())["web_viewer"], args.size)
        bus = ZenohBus.open(resolve_settings([f"tcp/127.0.0.1:{router_port}"], None, "client"), RIG)
        inbox = bus.inbox([bus.keys.record(bus.keys.feedback(Axis.A))])
        origin_ns = None
        opened = time.monotonic()
        while up.poll() is None and time.monotonic() - opened < args.seconds + 120:
            time.sleep(1.0)
            for message in inbox.drain():  # the drive's sample k is due at origin + k Ts (wall clock)
                for frame in decode_record(DriveFeedback, message.payload)[-1:]:
                    origin_ns = frame.timestamp_ns - round(frame.seq * args.ts * 1e9)
            shown = viewer_latest(page)
            if origin_ns is not None and shown is not None:
                loop_s = (time.time_ns() - origin_ns) / 1e9
                if loop_s > args.seconds:
                    break  # the loop has ended: what is left is the viewer catching up
                first_s = first_s if first_s is not None else time.monotonic() - opened
                lags.append(loop_s - shown * args.ts)
        up.wait(timeout=args.seconds + 180)
    finally:
        if page is not None:
            page.close()
        if bus is not None:
            bus.close()
        stop(up)
        log.close()
    return {
        **lag_figures(lags, first_s),
        "load_before": load_before,
        "steal_percent": steal.percent(),
        "exit_code": up.returncode,
    }


def stream_figures(blocks: list[Block], seconds: float) -> dict[str, Any]:
    rows = sum(b.sample.size for b in blocks)
    return {
        "entities": len({b.entity for b in blocks}),
        "chunks_per_s": round(len(blocks) / seconds, 1),
        "rows_per_s": round(rows / seconds),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ts", type=float, default=0.002, help="Sample period Ts of the loop (s).")
    parser.add_argument("--knot-span", type=float, default=0.1, help="Knot span T (s).")
    parser.add_argument("--seconds", type=float, default=30.0, help="Length of each run (s).")
    parser.add_argument("--settle", type=float, default=5.0, help="Loop start-up before a loaded replay (s).")
    parser.add_argument("--size", default="800x600", help="Browser window, WIDTHxHEIGHT.")
    parser.add_argument("--live-rate", type=float, default=0.0, help="The monitor's --live-rate (0: all).")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "chromium", help="Browser binary.")
    parser.add_argument("--only", default="", help="Comma list of floor-idle, floor-loaded, rc-hil.")
    parser.add_argument("--quiet-load", type=float, default=0.5, help="Start a run below this load.")
    parser.add_argument("--quiet-wait", type=float, default=300.0, help="Longest wait for it (s).")
    parser.add_argument("--out", type=Path, default=None, help="Write the report as JSON here.")
    args = parser.parse_args()
    args.size = tuple(int(v) for v in args.size.split("x"))
    if shutil.which(args.chromium) is None:
        print(
            f"bench_viewer: no Chromium at {args.chromium!r} (Debian: apt-get install chromium)",
            file=sys.stderr,
        )
        return 2
    only = {name for name in args.only.split(",") if name} or {"floor-idle", "floor-loaded", "rc-hil"}
    report: dict[str, Any] = {
        "ts_s": args.ts,
        "seconds": args.seconds,
        "window": "x".join(map(str, args.size)),
        "live_rate_hz": args.live_rate,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    with tempfile.TemporaryDirectory(prefix="bench-viewer-") as tmp:
        work = Path(tmp)
        blocks: list[Block] = []
        if only & {"floor-idle", "floor-loaded"}:
            blocks = load_blocks(capture(args, work))
            report["live_stream"] = stream_figures(blocks, args.seconds)
        if "floor-idle" in only:
            report["floor_idle"] = replay(args, blocks, loaded=False, work=work)
        if "floor-loaded" in only:
            report["floor_loaded"] = replay(args, blocks, loaded=True, work=work)
        if "rc-hil" in only:
            report["rc_hil"] = loop_with_viewer(args, work)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    sys.exit(main())
