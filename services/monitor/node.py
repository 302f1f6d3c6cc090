"""Thin Zenoh node of the monitor: the rig's monitored keys in, ``recording.rrd`` + ``summary.json`` out.

One inbox over :meth:`~protocols.keys.RigKeys.monitored` (the control streams' batched record keys, knot,
cycle and health) feeds :class:`~services.monitor.core.MonitorCore`; the blocks it
returns go to :class:`~services.monitor.rerun_sink.RerunSink`, flushed (non-blocking) every 0.25 s, so the
live stream and the file on disk trail the loop by at most the core's flush interval (0.75 s) plus that;
the file is compacted into large chunks when the sink closes. The node stops on
SIGINT/SIGTERM, on its stop flag, or once feedback of sample ``samples - 1`` arrived, and then writes
``summary.json``.

Once its live stream (and the web viewer's page, ``--viewer web``) is up and before it goes alive, the
monitor writes their addresses and the recording's path to ``live.json`` in the run directory, where
``rc-hil up`` reads them to print them.

A monitor restarted into a run directory that already holds ``recording.rrd`` writes ``recording-2.rrd``
(then ``-3`` ...) with the recording id of the first file: the same recording, continued.
"""

from __future__ import annotations

import gc
import json
import logging
import os
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Unpack

import numpy as np

from protocols.bus import Bus
from protocols.keys import ServiceName
from protocols.node import (
    STANDARD_COUNTERS,
    Counters,
    NodeContext,
    NodeOptions,
    StopFlag,
    TotalsMirror,
)
from protocols.node_shell import LOG_FORMAT, ShellOptions, node_main, open_node
from protocols.zenoh_bus import ZenohBus
from services.monitor.core import MonitorConfig, MonitorCore
from services.monitor.layout import LIVE_NAME, SUMMARY_FILE, TRACE_FILE, recording_name
from services.monitor.rerun_sink import (
    RerunSink,
    default_blueprint,
    existing_recording_id,
    free_port,
    next_recording_path,
    port_is_free,
    recording_paths,
    serve_web_viewer,
    spawn_viewer,
)
from services.monitor.thinning import DEFAULT_LIVE_RATE_HZ, bucket_samples
from services.monitor.viewing import ViewerMode

__all__ = ["SERVICE", "MonitorNodeConfig", "ViewerMode", "main", "run"]

SERVICE = ServiceName.MONITOR
_log = logging.getLogger("rc_hil.monitor")
_OWN_COUNTERS = ("gaps", "rows_written", "blocks_written")
# After a stop request, frames already queued are still taken for at most this long (a monitor that fell
# behind on a busy box catches up; the whole exit stays within the 2 s every node promises).
_DRAIN_S = 1.0
# A quiet spell that ends the drain: longer than a publisher holds its last record batch (its node sends
# batches older than 20 ms every 20 ms, protocols.node.RECORD_FLUSH_PERIOD_S).
_QUIET_S = 0.1
# Between two drains of the inbox. The monitor is not in the loop and cuts 0.75 s blocks: 50 ms of queueing
# cost nothing. Each wake finds its code and data evicted by the loop's processes, so fewer, larger drains
# cost less: on the 2 kHz stream (bench_monitor --only zenoh, interleaved) 500 wakes a second took 13.3 %
# of a core, 100 took 11.9 %; later, on a faster box, 100 took 8.3-9.6 % and 20 took 6.6-7.2 % (10 s
# runs, load < 0.3); 10 wakes a second gained nothing more.
_NAP_S = 0.05
_COUNTER_UPDATE_NS = 250_000_000
_SWITCH_INTERVAL_S = 0.0005


@dataclass(frozen=True)
class MonitorNodeConfig:
    """Everything ``rc-hil monitor`` needs.

    Parameters
    ----------
    out_dir
        Run directory: ``recording.rrd`` (or ``recording-N.rrd`` on restart) and ``summary.json``.
    node
        Shared node options (rig, Zenoh endpoints and mode).
    monitor
        The core's settings; its ``rig`` must equal ``node.rig``.
    viewer
        :class:`ViewerMode`.
    grpc_port
        Port of the live gRPC stream the monitor hosts on ``web_host`` (``None``: file only; a busy port:
        a free one, named in ``live.json``).
    web_port
        Port of the web viewer (``viewer == web``; a busy port: a free one).
    web_host
        Interface of the web page and of the gRPC stream it reads (loopback; ``0.0.0.0``: every one).
    samples
        Stop once feedback of sample ``samples - 1`` arrived (``None``: run until stopped).
    run_config
        Parameters of the whole run, copied into ``summary.json["config"]`` (the monitor's own settings are
        added under ``"monitor"``).
    recording_id
        Recording id; default: that of the run's existing recording, else a new one.
    server_memory_limit
        Memory the gRPC server keeps for late viewers.
    live_rate_hz
        Envelope buckets a second of the live stream's per-sample series (0: every sample; the file
        always keeps every sample).
    """

    out_dir: Path
    node: NodeOptions = field(default_factory=NodeOptions)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    viewer: ViewerMode = ViewerMode.NONE
    grpc_port: int | None = 9876
    web_port: int = 9090
    web_host: str = "127.0.0.1"
    samples: int | None = None
    run_config: dict[str, Any] = field(default_factory=dict)
    recording_id: str | None = None
    server_memory_limit: str = "256MiB"
    live_rate_hz: float = DEFAULT_LIVE_RATE_HZ

    def __post_init__(self) -> None:
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        object.__setattr__(self, "viewer", ViewerMode(self.viewer))
        if self.monitor.rig != self.node.rig:
            raise ValueError(f"monitor.rig {self.monitor.rig!r} differs from rig {self.node.rig!r}")
        if self.grpc_port is not None and not 0 < self.grpc_port < 65536:
            raise ValueError(f"grpc_port must be in 1..65535, got {self.grpc_port!r}")
        if not self.web_host:
            raise ValueError("web_host must not be empty (0.0.0.0 for every interface)")
        if not 0 < self.web_port < 65536:
            raise ValueError(f"web_port must be in 1..65535, got {self.web_port!r}")
        if self.viewer is not ViewerMode.NONE and self.grpc_port is None:
            raise ValueError(f"viewer {self.viewer.value!r} needs the gRPC stream: give a grpc_port")
        bucket_samples(self.monitor.period_ns, self.live_rate_hz)  # refuses a negative or NaN rate
        if self.samples is not None and (isinstance(self.samples, bool) or self.samples < 1):
            raise ValueError(f"samples must be >= 1, got {self.samples!r}")

    def to_dict(self) -> dict[str, Any]:
        """Effective configuration, JSON-ready (``--check-config`` and ``summary.json``)."""
        return {
            **self.node.to_dict(),
            "out_dir": str(self.out_dir),
            "viewer": self.viewer.value,
            "grpc_port": self.grpc_port,
            "web_port": self.web_port,
            "web_host": self.web_host,
            "samples": self.samples,
            "recording_id": self.recording_id,
            "server_memory_limit": self.server_memory_limit,
            "live_rate_hz": self.live_rate_hz,
            "core": self.monitor.as_dict(),
        }


def _write_json_atomically(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def _write_trace(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``trace.npz`` for the run plots; written to a temporary name first so a reader never sees half."""
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


class _CounterMirror:
    """The core's and the sink's totals as the node's health counters."""

    def __init__(self, node: NodeContext) -> None:
        self._mirror = TotalsMirror(node.counters)

    def update(self, core: MonitorCore, sink: RerunSink) -> None:
        acc = core.accounting
        totals = {
            "frames_in": acc.received_total + acc.rejected_total,
            "rejected_frames": acc.rejected_total,
            "gaps": acc.gaps_total,
            "missing_inputs": acc.gaps_total,
            "rows_written": sink.rows_written,
            "blocks_written": sink.blocks_written,
        }
        self._mirror.update(totals)


def run(
    config: MonitorNodeConfig,
    *,
    bus: Bus | None = None,
    **shell: Unpack[ShellOptions],
) -> int:
    """Run the monitor until stopped; writes the recording and ``summary.json``; returns the exit code.

    ``bus`` defaults to a Zenoh bus from ``config.node`` (opened and closed here). The subscription to
    the monitored keys exists before the monitor's liveliness token, so "monitor alive" means "recording".
    """
    out_dir = config.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    recording_id = config.recording_id or existing_recording_id(out_dir) or str(uuid.uuid4())
    path = next_recording_path(out_dir)
    core = MonitorCore(config.monitor)
    counters = Counters(*[n for n in _OWN_COUNTERS if n not in STANDARD_COUNTERS])
    owned = bus is None
    if bus is None:
        bus = ZenohBus.open(config.node.session_settings(), config.node.rig)
    viewer: subprocess.Popen[bytes] | None = None
    web: subprocess.Popen[bytes] | None = None
    started_ns = time.monotonic_ns()
    host = config.web_host
    grpc_port = config.grpc_port
    if grpc_port is not None and not port_is_free(host, grpc_port):
        grpc_port = free_port(host)
        _log.warning("gRPC port %d is in use; serving the live stream on %d", config.grpc_port, grpc_port)
    (out_dir / LIVE_NAME).unlink(missing_ok=True)
    try:
        inbox = bus.inbox(list(config.node.keys.monitored()))
        sink = RerunSink(
            path,
            recording_id=recording_id,
            period_ns=config.monitor.period_ns,
            grpc_port=grpc_port,
            bind_ip=host,
            server_memory_limit=config.server_memory_limit,
            live_rate_hz=config.live_rate_hz,
            blueprint=default_blueprint(),
            recording_name=recording_name(config.node.rig, out_dir.name),
        )
        try:
            # The page is served once the stream it shows is up (a page opened earlier would show "Data
            # source failed" and not retry), and its address is in live.json before the monitor goes
            # alive, so the launcher that waits for that can print it.
            page = None
            if sink.url is not None and config.viewer is ViewerMode.WEB:
                web_port = config.web_port
                if not port_is_free(host, web_port):
                    web_port = free_port(host)
                    _log.warning(
                        "web port %d is in use; serving the web viewer on %d", config.web_port, web_port
                    )
                web, page = serve_web_viewer(sink.url, web_port, host)
            _write_json_atomically(
                out_dir / LIVE_NAME, {"live_stream": sink.url, "web_viewer": page, "recording": str(path)}
            )
            with open_node(SERVICE, config, counters=counters, bus=bus, **shell) as node:
                mirror = _CounterMirror(node)
                if sink.url is not None:
                    _log.info("live stream at %s", sink.url)
                    if page is not None:
                        _log.info("web viewer at %s", page)
                    if config.viewer is ViewerMode.SPAWN:
                        viewer = spawn_viewer(sink.url)
                _log.info("recording to %s (recording id %s)", path, recording_id)
                if owned:
                    gc.freeze()  # as protocols.node does for the other nodes: no ~24 ms full collections
                    # Zenoh's network thread takes the GIL for every frame it hands over; with the default
                    # 5 ms switch interval it waited behind a batch write, the socket filled, and the
                    # loop's BLOCK publishers stalled behind the monitor.
                    sys.setswitchinterval(_SWITCH_INTERVAL_S)
                try:
                    _loop(config, core, sink, inbox, node.stop, mirror)
                finally:
                    inbox.close()
                    sink.write(core.close())
                    sink.close()
                    mirror.update(core, sink)
                stop_reason = node.stop.reason
        finally:
            sink.close()
            inbox.close()
            if web is not None:
                web.terminate()
                web.wait(timeout=10)
    finally:
        if owned:
            bus.close()
    _write_trace(out_dir / TRACE_FILE, core.trace_arrays())
    summary = core.summary(
        {**config.run_config, "monitor": config.to_dict()},
        monitor_pid=os.getpid(),
        monitor_counters={"rows_written": sink.rows_written, "blocks_written": sink.blocks_written},
        recording_id=recording_id,
        recordings=[p.name for p in recording_paths(out_dir)],
        monitor_wall_s=(time.monotonic_ns() - started_ns) * 1e-9,
        stop_reason=stop_reason,
        live_stream=sink.url,
        trace=TRACE_FILE,
        trace_truncated=core.trace_truncated,
    )
    _write_json_atomically(out_dir / SUMMARY_FILE, summary)
    _log.info("summary written to %s", out_dir / SUMMARY_FILE)
    if viewer is not None:
        code = viewer.poll()
        if code is None:
            # The native viewer is the user's window onto the run: it keeps what it received, stays open.
            _log.info("native viewer (pid %d) left open", viewer.pid)
        else:
            _log.warning("native viewer exited early with code %d (no display?)", code)
    return 0


def _loop(
    config: MonitorNodeConfig,
    core: MonitorCore,
    sink: RerunSink,
    inbox: Any,
    stop: StopFlag,
    mirror: _CounterMirror,
) -> None:
    last_sample = None if config.samples is None else config.samples - 1
    next_counters_ns = 0
    step = core.step
    recv = inbox.recv
    write = sink.write
    drain_until: float | None = None
    while True:
        if stop and drain_until is None:
            drain_until = time.monotonic() + _DRAIN_S
        if drain_until is not None and time.monotonic() >= drain_until:
            return
        # Take what is queued without blocking, then nap: waking once per frame (10,000 times a second)
        # costs more CPU than the frames themselves; the monitor is not in the loop, a few ms are free.
        message = recv(0)
        while message is not None:
            blocks = step(message.key, message.payload, time.monotonic_ns())
            if blocks:
                write(blocks)
            message = recv(0)
        now_ns = time.monotonic_ns()
        blocks = core.poll(now_ns)
        if blocks:
            write(blocks)
        if now_ns >= next_counters_ns:
            # Rerun's writer reaches the disk within milliseconds by itself; the explicit non-blocking
            # flush only bounds it (a flush per write cost ~1 ms on a busy box).
            sink.flush()
            mirror.update(core, sink)
            next_counters_ns = now_ns + _COUNTER_UPDATE_NS
        seen = core.last_feedback_seq
        if last_sample is not None and seen is not None and seen >= last_sample and not stop:
            stop.set("samples")
            continue
        if drain_until is None:
            time.sleep(_NAP_S)
            continue
        # Draining: a short quiet spell (not a momentarily empty queue) ends the run, since frames
        # published right after the last one may still be on their way.
        message = recv(_QUIET_S)
        if message is None:
            return
        blocks = step(message.key, message.payload, time.monotonic_ns())
        if blocks:
            write(blocks)


def main(config: MonitorNodeConfig) -> int:
    """Entry point of ``rc-hil monitor``."""
    return node_main(run, config, log_format=LOG_FORMAT)
