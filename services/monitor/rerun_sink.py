"""Rerun side of the monitor: writes :class:`~services.monitor.core.ColumnBlock` objects with
``rr.send_columns`` to a ``.rrd`` file and, at the same time, to a gRPC server the monitor hosts.

The monitor hosts the live stream (``rr.GrpcServerSink``) instead of pushing to a viewer, so an absent or
slow viewer never stalls the file. Every block is indexed on two timelines: ``sample`` (sequence, the
sample index k) and ``time`` (duration, k·Ts); knot, control-point and cycle series also on ``cycle``.

A restarted monitor continues the same run in a new file (``recording-2.rrd``, ...) with the same
application and recording id, so a viewer opening all files sees one recording.
"""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import warnings
from collections.abc import Iterable
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from services.monitor.core import BlockKind, ColumnBlock

__all__ = [
    "APPLICATION_ID",
    "RerunSink",
    "default_blueprint",
    "existing_recording_id",
    "free_port",
    "next_recording_path",
    "port_is_free",
    "recording_paths",
    "serve_web_viewer",
    "spawn_viewer",
]

APPLICATION_ID = "rc-hil"
RECORDING_STEM = "recording"
_NUMBERED = re.compile(rf"{RECORDING_STEM}(?:-(\d+))?\.rrd")


def recording_paths(out_dir: Path) -> list[Path]:
    """The recording files of a run directory in the order they were written.

    ``recording.rrd`` first, then ``recording-2.rrd``, ``recording-3.rrd``, ...
    """
    found = []
    for path in Path(out_dir).glob(f"{RECORDING_STEM}*.rrd"):
        match = _NUMBERED.fullmatch(path.name)
        if match:
            found.append((int(match.group(1) or 1), path))
    return [path for _, path in sorted(found)]


def next_recording_path(out_dir: Path) -> Path:
    """Where a (re)started monitor writes: ``recording.rrd``, or the next free ``recording-N.rrd``."""
    existing = recording_paths(out_dir)
    if not existing:
        return Path(out_dir) / f"{RECORDING_STEM}.rrd"
    last = _NUMBERED.fullmatch(existing[-1].name)
    number = int(last.group(1) or 1) if last else len(existing)
    return Path(out_dir) / f"{RECORDING_STEM}-{number + 1}.rrd"


def existing_recording_id(out_dir: Path) -> str | None:
    """Recording id stored in the run's first recording file, or ``None`` if there is none readable.

    A monitor killed with SIGKILL leaves a file without footer, and maybe a torn last message. Rerun's
    reader (since rerun-sdk 0.46) reads such a file up to its last complete message; it warns that the
    footer is missing, which is expected here and silenced.
    """
    for path in recording_paths(out_dir):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                entries = rr.chunk.RrdReader(path).recordings()
        except Exception:  # a foreign file: try the next one
            continue
        for entry in entries:
            if entry.application_id == APPLICATION_ID:
                return str(entry.recording_id)
    return None


def port_is_free(bind_ip: str, port: int) -> bool:
    """Whether a TCP server could bind ``bind_ip:port`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((bind_ip, port))
        except OSError:
            return False
    return True


def free_port(bind_ip: str = "127.0.0.1") -> int:
    """A TCP port on ``bind_ip`` that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((bind_ip, 0))
        return int(probe.getsockname()[1])


def default_blueprint(axis: str = "A", other_axis: str = "B") -> rrb.Blueprint:
    """The layout the viewer opens on: reference vs actual position, errors, control points.

    Parameters
    ----------
    axis
        The position-controlled axis (set-points, knots, cycles).
    other_axis
        The load axis, shown with ``axis`` in the currents view.
    """
    a = f"axis_{axis}"
    b = f"axis_{other_axis}"
    position = rrb.TimeSeriesView(
        name="Position: reference vs actual",
        origin="/",
        contents=[f"+ /{a}/setpoint/position_m", f"+ /{a}/feedback/position_m"],
    )
    tracking = rrb.TimeSeriesView(name="Tracking error", origin=f"/{a}/tracking_error_m")
    knot_error = rrb.TimeSeriesView(name="Via-point error per knot", origin=f"/{a}/knot_error")
    control_points = rrb.TimeSeriesView(name="Control points", origin=f"/{a}/control_points")
    cycle = rrb.TimeSeriesView(
        name="Cycle errors",
        origin=f"/{a}/cycle",
        contents=[
            "+ $origin/via_error_max_m",
            "+ $origin/via_error_rms_m",
            "+ $origin/intersample_error_max_m",
        ],
    )
    currents = rrb.TimeSeriesView(
        name="Currents A/B",
        origin="/",
        contents=[
            f"+ /{a}/feedback/current_ma",
            f"+ /{a}/command/demand_current_ma",
            f"+ /{b}/feedback/current_ma",
            f"+ /{b}/command/demand_current_ma",
        ],
    )
    drive = rrb.TimeSeriesView(
        name="Drive state", origin="/", contents=[f"+ /{a}/drive/**", f"+ /{b}/drive/**"]
    )
    timing = rrb.TimeSeriesView(name="Timing counters", origin="/timing")
    stalls = rrb.TimeSeriesView(
        name="Drive schedule: lateness, missed / late commands",
        origin="/",
        contents=[f"+ /{a}/timing/**", f"+ /{b}/timing/**"],
    )
    monitor = rrb.TimeSeriesView(name="Monitor", origin="/monitor")
    events = rrb.TextLogView(name="Events", origin="/events")
    return rrb.Blueprint(
        rrb.Vertical(
            position,
            rrb.Horizontal(tracking, knot_error),
            rrb.Horizontal(control_points, cycle),
            rrb.Tabs(currents, drive, stalls, timing, monitor, events),
            row_shares=[3, 2, 2, 2],
        ),
        collapse_panels=True,
    )


class RerunSink:
    """Writes column blocks to a ``.rrd`` file and serves them live over gRPC.

    Parameters
    ----------
    path
        The ``.rrd`` file to create (see :func:`next_recording_path`).
    recording_id
        Shared by every file of one run.
    period_ns
        Sample period Ts: the ``time`` timeline is ``sample * Ts``.
    grpc_port
        Port of the hosted gRPC stream on ``bind_ip``; ``None`` writes the file only.
    bind_ip
        Interface of the gRPC server (loopback by default).
    server_memory_limit
        Memory the gRPC server keeps for late viewers (oldest data dropped beyond it; the file keeps all).
    blueprint
        Default layout sent with the recording (``None``: none).
    recording_name
        Name shown in the viewer.
    """

    def __init__(
        self,
        path: Path,
        *,
        recording_id: str,
        period_ns: int,
        grpc_port: int | None = None,
        bind_ip: str = "127.0.0.1",
        server_memory_limit: str = "256MiB",
        blueprint: rrb.Blueprint | None = None,
        recording_name: str | None = None,
    ) -> None:
        if isinstance(period_ns, bool) or not isinstance(period_ns, int) or period_ns <= 0:
            raise ValueError(f"period_ns must be an integer > 0, got {period_ns!r}")
        if grpc_port is not None and not 0 < grpc_port < 65536:
            raise ValueError(f"grpc_port must be in 1..65535, got {grpc_port!r}")
        # Rerun's gRPC server fails to bind in its own thread and then every later send raises, taking the
        # file down with it: refuse a busy port up front instead.
        if grpc_port is not None and not port_is_free(bind_ip, grpc_port):
            raise ValueError(f"grpc_port {grpc_port} on {bind_ip} is already in use")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._period_s = period_ns * 1e-9
        self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        sinks: list[rr.FileSink | rr.GrpcServerSink] = [rr.FileSink(str(self.path))]
        self.url: str | None = None
        if grpc_port is not None:
            sinks.append(
                rr.GrpcServerSink(bind_ip=bind_ip, port=grpc_port, server_memory_limit=server_memory_limit)
            )
            self.url = f"rerun+http://{bind_ip}:{grpc_port}/proxy"
        self._rec.set_sinks(*sinks, default_blueprint=blueprint)
        if recording_name:
            self._rec.send_recording_name(recording_name)
        self._styled: set[str] = set()
        self.rows_written = 0
        self.blocks_written = 0
        self._closed = False

    @property
    def recording(self) -> rr.RecordingStream:
        """The underlying recording stream."""
        return self._rec

    def write(self, blocks: Iterable[ColumnBlock]) -> int:
        """Send every block with ``rr.send_columns``; returns the number of rows sent."""
        rows = 0
        rec = self._rec
        for block in blocks:
            n = block.rows
            if n == 0:
                continue
            if block.entity not in self._styled:
                self._style(block)
            indexes = [
                rr.TimeColumn("sample", sequence=block.sample),
                rr.TimeColumn("time", duration=block.sample * self._period_s),
            ]
            if block.cycle is not None:
                indexes.append(rr.TimeColumn("cycle", sequence=block.cycle))
            if block.kind is BlockKind.TEXT:
                columns = rr.TextLog.columns(text=block.values.tolist(), level=block.levels.tolist())
            else:
                columns = rr.Scalars.columns(scalars=block.values)
            rec.send_columns(block.entity, indexes=indexes, columns=columns)
            rows += n
            self.blocks_written += 1
        self.rows_written += rows
        return rows

    def _style(self, block: ColumnBlock) -> None:
        self._styled.add(block.entity)
        if block.kind is BlockKind.SCALARS:
            name = block.entity.rsplit("/", 1)[-1]
            self._rec.log(block.entity, rr.SeriesLines(names=name), static=True)

    def flush(self, blocking: bool = False) -> None:
        """Push everything sent so far to the file (``blocking``: wait until it is written)."""
        self._rec.flush(timeout_sec=5.0 if blocking else 0.0)

    def close(self) -> None:
        """Flush and close the file (it gets its footer) and stop the gRPC server."""
        if self._closed:
            return
        self._closed = True
        self._rec.flush(timeout_sec=10.0)
        self._rec.disconnect()

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def spawn_viewer(url: str) -> subprocess.Popen[bytes]:
    """Start the native Rerun viewer connected to the monitor's gRPC stream ``url``.

    The viewer is a separate process that pulls from the monitor; closing it never affects the recording.
    """
    return subprocess.Popen(
        [sys.executable, "-m", "rerun_cli", url],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def serve_web_viewer(url: str, web_port: int, open_browser: bool = False) -> str:
    """Serve the Rerun web viewer on ``web_port`` connected to ``url``; returns the page address."""
    if not 0 < web_port < 65536:
        raise ValueError(f"web_port must be in 1..65535, got {web_port!r}")
    rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=url)
    return f"http://127.0.0.1:{web_port}/?url={url}"
