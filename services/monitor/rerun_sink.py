"""Rerun side of the monitor: writes :class:`~services.monitor.columns.ColumnBlock` objects with
``rr.send_columns`` to a ``.rrd`` file and, at the same time, to a gRPC server the monitor hosts.

The monitor hosts the live stream (``rr.GrpcServerSink``) instead of pushing to a viewer, so an absent or
slow viewer never stalls the file. Every block is indexed on two timelines: ``sample`` (sequence, the
sample index k) and ``time`` (duration, k·Ts); knot, control-point and cycle series also on ``cycle``.
Each is written in the unit an engineer reads (:func:`series_style`: mm, µm, A, rates per second) under
its name and colour, into the panels of :func:`default_blueprint`; the closed file is compacted into
large chunks (:func:`compact_recording`). :func:`serve_web_viewer` serves the web page on one interface.

A restarted monitor continues the same run in a new file (``recording-2.rrd``, ...) with the same
application and recording id, so a viewer opening all files sees one recording.
"""

from __future__ import annotations

import colorsys
import contextlib
import ctypes
import os
import re
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import rerun as rr
import rerun.blueprint as rrb
import rerun_cli

from services.monitor.columns import BlockKind, ColumnBlock
from services.monitor.thinning import bucket_samples, thin_block

__all__ = [
    "APPLICATION_ID",
    "COMPACT_MAX_BYTES",
    "FILE_CHUNK_BYTES",
    "FILE_CHUNK_ROWS",
    "RerunSink",
    "SeriesStyle",
    "compact_recording",
    "default_blueprint",
    "existing_recording_id",
    "free_port",
    "next_recording_path",
    "page_host",
    "port_is_free",
    "recording_paths",
    "series_style",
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


# ------------------------------------------------------------------------------------------ display
@dataclass(frozen=True)
class SeriesStyle:
    """How one of the core's entities is shown: where, in which unit, under which name and colour.

    Attributes
    ----------
    path
        Entity path in the recording (the core's path with the display unit in its last part).
    factor
        The core's SI value times ``factor`` is the value shown (metres to mm: 1e3).
    names
        Series name in the legend (one per column of a vector entity).
    colors
        RGB colour per name, or ``None`` for Rerun's own.
    points
        Markers (``SeriesPoints``) instead of a line.
    marker
        Marker shape of a points series.
    """

    path: str
    factor: float = 1.0
    names: tuple[str, ...] = ()
    colors: tuple[tuple[int, int, int], ...] | None = None
    points: bool = False
    marker: str = "circle"


# Colours: axis A blue, axis B orange; a set-point near black, a demand lighter than what was measured.
_BLUE, _LIGHT_BLUE = (31, 119, 180), (120, 180, 230)
_ORANGE, _LIGHT_ORANGE = (230, 85, 13), (253, 174, 107)
_GREY, _GREEN, _RED, _PURPLE = (90, 90, 90), (44, 160, 44), (214, 39, 40), (148, 103, 189)
_TEAL, _BLACK = (0, 150, 150), (0, 0, 0)
_AXIS_COLORS = {"A": (_BLUE, _LIGHT_BLUE, (40, 40, 40)), "B": (_ORANGE, _LIGHT_ORANGE, (120, 50, 10))}

# The core's series of one axis (path after ``axis_X/``): shown path, factor, name ({X}: the axis), colour
# slot (0 measured, 1 demand, 2 set-point) or an explicit colour, and whether it is drawn as points.
_AXIS_SERIES: dict[str, tuple[str, float, str, int | tuple[int, int, int] | None, str | None]] = {
    "setpoint/position_m": ("setpoint/position_mm", 1e3, "{X} set-point q* [mm]", 2, None),
    "setpoint/velocity_m_s": ("setpoint/velocity_mm_s", 1e3, "{X} set-point velocity [mm/s]", 2, None),
    "setpoint/rc_active": ("setpoint/rc_active", 1.0, "{X} RC active (0/1)", _GREEN, None),
    "feedback/position_m": ("feedback/position_mm", 1e3, "{X} measured q [mm]", 0, None),
    "feedback/current_ma": ("feedback/current_a", 1e-3, "{X} measured current [A]", 0, None),
    "feedback/demand_current_ma": ("feedback/demand_current_a", 1e-3, "{X} drive demand [A]", 1, None),
    "command/demand_current_ma": ("command/demand_current_a", 1e-3, "{X} commanded current [A]", 1, None),
    "command/demand_position_m": ("command/demand_position_mm", 1e3, "{X} commanded position [mm]", 1, None),
    "command/control_word": ("command/control_word", 1.0, "{X} control word", 1, None),
    "tracking_error_m": ("tracking_error_um", 1e6, "{X} tracking error q* − q [µm]", _RED, None),
    "drive/state": ("drive/state", 1.0, "{X} drive state (DriveState)", 0, None),
    "drive/status_word": ("drive/status_word", 1.0, "{X} status word", 1, None),
    "drive/warn_word": ("drive/warn_word", 1.0, "{X} warn word", _PURPLE, None),
    "drive/error_code": ("drive/error_code", 1.0, "{X} error code", _RED, None),
    "timing/lateness_us": ("timing/lateness_us", 1.0, "{X} wake-up lateness [µs]", 0, None),
    "timing/missed": ("timing/missed", 1.0, "{X} missed command slot (0/1)", _RED, "cross"),
    "timing/late": ("timing/late", 1.0, "{X} late commands [count]", _PURPLE, "diamond"),
    "knot/error_m": ("knot/error_um", 1e6, "{X} via-point error q̃ᵢ = q*ᵢ − qᵢ [µm]", _RED, None),
    "knot/target_m": ("knot/target_mm", 1e3, "{X} via-point q*ᵢ [mm]", _GREEN, "circle"),
    "knot/measured_m": ("knot/measured_mm", 1e3, "{X} q at the via-point instant [mm]", _TEAL, "cross"),
    "cycle/via_error_max_m": ("cycle/via_error_max_um", 1e6, "{X} max |q̃ᵢ| per period [µm]", _RED, None),
    "cycle/via_error_rms_m": ("cycle/via_error_rms_um", 1e6, "{X} rms q̃ᵢ per period [µm]", 0, None),
    "cycle/intersample_error_max_m": (
        "cycle/intersample_error_max_um",
        1e6,
        "{X} max inter-sample error per period [µm]",
        _PURPLE,
        None,
    ),
    "cycle/rc_active": ("cycle/rc_active", 1.0, "{X} RC active per period (0/1)", _GREEN, None),
    "cycle/stable": ("cycle/stable", 1.0, "{X} stable per period (0/1)", _GREY, None),
    "markers/rc_on": ("markers/rc_on", 1.0, "{X} RC on", _GREEN, "up"),
    "markers/rc_off": ("markers/rc_off", 1.0, "{X} RC off", _GREY, "down"),
    "markers/fault": ("markers/fault", 1.0, "{X} drive fault", _BLACK, "cross"),
}
_CONTROL_POINTS = "control_points/change_m"


def _palette(count: int) -> tuple[tuple[int, int, int], ...]:
    """``count`` colours around the hue circle (control points j = 0..n-1)."""
    out = []
    for j in range(count):
        r, g, b = colorsys.hsv_to_rgb(j / max(count, 1), 0.75, 0.85)
        out.append((round(r * 255), round(g * 255), round(b * 255)))
    return tuple(out)


def series_style(entity: str, width: int = 1, names: tuple[str, ...] | None = None) -> SeriesStyle:
    """The :class:`SeriesStyle` of the core's entity ``entity`` (``width``: columns of a vector entity,
    ``names``: their names where the core named them).

    Lengths in metres are shown in mm (positions) or µm (errors), currents in A; counters are shown as
    the rates the core made of them, per service under ``rates/``; what is not listed keeps its path.
    """
    head, _, rest = entity.partition("/")
    if head == "timing" and names is not None:
        service, _, part = rest.partition("/")
        if part == "rates":
            shown = tuple(f"{service} {name.removesuffix('_per_s')} [1/s]" for name in names)
            return SeriesStyle(f"rates/{service}", 1.0, shown)
        shown = tuple(
            f"{service} {name.removesuffix('_us')} [µs]" if name.endswith("_us") else f"{service} {name}"
            for name in names
        )
        return SeriesStyle(f"timing/{service}" if part == "figures" else entity, 1.0, shown)
    if head.startswith("axis_") and rest:
        axis = head.removeprefix("axis_")
        if rest == _CONTROL_POINTS:
            names = tuple(f"{axis} p{j} − p*{j} [µm]" for j in range(width))
            return SeriesStyle(f"{head}/control_points/change_um", 1e6, names, _palette(width))
        known = _AXIS_SERIES.get(rest)
        if known is not None:
            path, factor, name, color, marker = known
            if isinstance(color, int):
                color = _AXIS_COLORS.get(axis, _AXIS_COLORS["A"])[color]
            return SeriesStyle(
                f"{head}/{path}",
                factor,
                (name.format(X=axis),),
                None if color is None else (color,),
                points=marker is not None,
                marker=marker or "circle",
            )
    if head == "monitor":
        return SeriesStyle(entity, 1.0, (f"monitor {rest.removesuffix('_per_s')} frames [1/s]",))
    return SeriesStyle(entity, 1.0, (entity.rsplit("/", 1)[-1],))


def default_blueprint(axis: str = "A", other_axis: str = "B", window_s: float = 10.0) -> rrb.Blueprint:
    """The layout the viewer opens on, each panel titled with its unit (Rerun 0.46 plots have no axis
    titles: the time axis is the ``time`` timeline in s, the value axis's unit is in the panel's name
    and in every series name).

    Top: reference and actual position with the via-points marked (paper Fig. 6) beside the tracking
    error; then the error at the via-points over the run (Fig. 8) beside the control points' change
    from p*; RC on/off and drive faults are markers at 0 on both error panels. Below, tabs: errors per
    period, currents of A and B, drive words, the drive's schedule, counters per second, service
    figures, the monitor's own rates and the event log.

    Parameters
    ----------
    axis
        The position-controlled axis (set-points, knots, cycles).
    other_axis
        The load axis, shown with ``axis`` in the currents view.
    window_s
        The per-sample panels (positions, tracking error, currents, the drive's schedule) show the last
        ``window_s`` of the ``time`` timeline before the time cursor: a viewer draws those points only, so
        a live view keeps up; the via-point, control-point and per-period panels show the whole run.
    """
    a = f"axis_{axis}"
    recent = rrb.VisibleTimeRange(
        "time",
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    b = f"axis_{other_axis}"
    markers = [f"+ /{a}/markers/**", f"+ /{b}/markers/fault"]
    position = rrb.TimeSeriesView(
        name=f"Fig. 6 · position {axis} [mm]: set-point q*, measured q, via-points q*ᵢ",
        origin="/",
        contents=[
            f"+ /{a}/setpoint/position_mm",
            f"+ /{a}/feedback/position_mm",
            f"+ /{a}/knot/target_mm",
            f"+ /{a}/knot/measured_mm",
        ],
        time_ranges=recent,
    )
    tracking = rrb.TimeSeriesView(
        name=f"Tracking error {axis} q* − q [µm]",
        origin="/",
        contents=[f"+ /{a}/tracking_error_um", *markers],
        time_ranges=recent,
    )
    via_error = rrb.TimeSeriesView(
        name=f"Fig. 8 · via-point error q̃ᵢ {axis} [µm], one point per via-point (t = iT)",
        origin="/",
        contents=[f"+ /{a}/knot/error_um", *markers],
    )
    control_points = rrb.TimeSeriesView(
        name=f"Control points {axis}: change p − p* [µm] (hover a line for j)",
        origin="/",
        contents=[f"+ /{a}/control_points/change_um"],
        plot_legend=rrb.PlotLegend(visible=False),
    )
    cycle = rrb.TimeSeriesView(
        name=f"Errors per period {axis} [µm]",
        origin="/",
        contents=[
            f"+ /{a}/cycle/via_error_max_um",
            f"+ /{a}/cycle/via_error_rms_um",
            f"+ /{a}/cycle/intersample_error_max_um",
        ],
    )
    currents = rrb.TimeSeriesView(
        name=f"Currents {axis} and {other_axis} [A]",
        origin="/",
        contents=[
            f"+ /{a}/feedback/current_a",
            f"+ /{a}/command/demand_current_a",
            f"+ /{b}/feedback/current_a",
            f"+ /{b}/command/demand_current_a",
        ],
        time_ranges=recent,
    )
    drive = rrb.TimeSeriesView(
        name="Drive words: state, status, warn, error code [enum / bits]",
        origin="/",
        contents=[f"+ /{a}/drive/**", f"+ /{b}/drive/**"],
    )
    schedule = rrb.TimeSeriesView(
        name="Drive schedule: wake-up lateness [µs], missed / late commands",
        origin="/",
        contents=[f"+ /{a}/timing/**", f"+ /{b}/timing/**"],
        time_ranges=recent,
    )
    rates = rrb.TimeSeriesView(name="Service counters per second [1/s]", origin="/rates")
    figures = rrb.TimeSeriesView(name="Service figures: latency, jitter [µs]", origin="/timing")
    monitor = rrb.TimeSeriesView(name="Monitor: frames, gaps, refusals [1/s]", origin="/monitor")
    events = rrb.TextLogView(name="Events", origin="/events")
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(position, tracking, column_shares=[3, 2]),
            rrb.Horizontal(via_error, control_points, column_shares=[3, 2]),
            rrb.Tabs(cycle, currents, drive, schedule, rates, figures, monitor, events),
            row_shares=[3, 3, 2],
        ),
        # On the ``time`` timeline (s), not the viewer's own ``log_time``; side panels folded away.
        rrb.TimePanel(state="collapsed", timeline="time"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


#: Largest chunk of the finished file: rows, and bytes (the viewer loads a few hundred such chunks in
#: seconds, against ~16,000 of ~20 rows before issue 18).
FILE_CHUNK_ROWS = 8192
FILE_CHUNK_BYTES = 4 * 2**20
#: A file above this size is left as written at close (compacting costs ~1 s per 30 MiB on this box):
#: ``rerun rrd optimize`` does the same offline.
COMPACT_MAX_BYTES = 256 * 2**20


def compact_recording(
    path: Path,
    blueprint: rrb.Blueprint | None = None,
    max_rows: int = FILE_CHUNK_ROWS,
    max_bytes: int = FILE_CHUNK_BYTES,
) -> bool:
    """Rewrite the recording ``path`` with its chunks merged up to ``max_rows`` / ``max_bytes``.

    The chunks are read back with Rerun's reader, compacted by its chunk store
    (``OptimizationProfile``) and written, with ``blueprint`` as the default layout, to a new file that
    then replaces ``path`` (a reader never sees half a file). Returns ``False``, leaving ``path`` as it
    was, for a file without exactly one recording.
    """
    reader = rr.chunk.RrdReader(path)
    entries = reader.recordings()
    if len(entries) != 1:
        return False
    (entry,) = entries
    profile = rr.chunk.OptimizationProfile(max_rows=max_rows, max_bytes=max_bytes, extra_passes=2)
    store = reader.stream(store=entry).collect(optimize=profile)
    tmp = path.with_name(path.name + ".compacting")
    stream = rr.RecordingStream(entry.application_id, recording_id=entry.recording_id)
    stream.set_sinks(rr.FileSink(str(tmp)), default_blueprint=blueprint)
    stream.send_chunks(store)
    stream.flush(timeout_sec=30.0)
    stream.disconnect()
    os.replace(tmp, path)
    return True


class RerunSink:
    """Writes column blocks to a ``.rrd`` file and serves them live over gRPC.

    Each block is one chunk (``rr.send_columns`` chunks go to the sinks as they are; Rerun's chunk
    batcher, ``RERUN_FLUSH_*``, only merges ``rr.log`` rows): the monitor's core made it ~0.75 s of rows
    of one entity, so the file on disk and the live stream trail the loop by as much. The live stream is
    the file's stream with a second sink, or, with ``live_rate_hz``, a second recording stream of the same
    recording id that gets every block with the per-sample series cut to their envelope
    (:func:`~services.monitor.thinning.thin_block`) for a viewer on a thin link; the file keeps every
    sample. At :meth:`close` the file is
    compacted (:func:`compact_recording`) into chunks of thousands of rows, so a finished recording loads
    in seconds; a monitor killed before that leaves the file as streamed, complete up to its last block.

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
    live_rate_hz
        Envelope buckets a second of the live stream's per-sample series (0: every sample, as the file).
    blueprint
        Default layout sent with the recording (``None``: none).
    recording_name
        Name shown in the viewer.
    compact
        Compact the file at :meth:`close` (when it is at most :data:`COMPACT_MAX_BYTES`).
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
        live_rate_hz: float = 0.0,
        blueprint: rrb.Blueprint | None = None,
        recording_name: str | None = None,
        compact: bool = True,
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
        self._blueprint = blueprint
        self._compact = compact
        self._live_bucket = bucket_samples(period_ns, live_rate_hz)
        self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        sinks: list[rr.FileSink | rr.GrpcServerSink] = [rr.FileSink(str(self.path))]
        # Every sample live too: one stream with both sinks (each block is sent once); an envelope: a
        # second stream of the same recording id for the gRPC server alone.
        self._live: rr.RecordingStream | None = None
        self.url: str | None = None
        if grpc_port is not None:
            server = rr.GrpcServerSink(
                bind_ip=bind_ip, port=grpc_port, server_memory_limit=server_memory_limit
            )
            if self._live_bucket == 1:
                sinks.append(server)
            else:
                self._live = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
                self._live.set_sinks(server, default_blueprint=blueprint)
            self.url = f"rerun+http://{page_host(bind_ip)}:{grpc_port}/proxy"
        self._rec.set_sinks(*sinks, default_blueprint=blueprint)
        self._streams = [self._rec] if self._live is None else [self._rec, self._live]
        if recording_name:
            for stream in self._streams:
                stream.send_recording_name(recording_name)
        self._styles: dict[str, tuple[SeriesStyle, int]] = {}
        self.rows_written = 0
        self.blocks_written = 0
        self.live_rows_written = 0
        self.compacted = False
        self._closed = False

    @property
    def recording(self) -> rr.RecordingStream:
        """The underlying recording stream."""
        return self._rec

    def write(self, blocks: Iterable[ColumnBlock]) -> int:
        """Send every block with ``rr.send_columns``, in its display unit, to the file and (its envelope)
        to the live stream; returns the rows sent to the file."""
        rows = 0
        live = self._live
        for block in blocks:
            n = block.rows
            if n == 0:
                continue
            style = self._style(block)
            self._send(self._rec, style, block)
            rows += n
            self.blocks_written += 1
            if live is not None:
                thinned = thin_block(block, self._live_bucket)
                self._send(live, style, thinned)
                self.live_rows_written += thinned.rows
            elif self.url is not None:
                self.live_rows_written += n
        self.rows_written += rows
        return rows

    def _send(self, stream: rr.RecordingStream, style: SeriesStyle, block: ColumnBlock) -> None:
        indexes = [
            rr.TimeColumn("sample", sequence=block.sample),
            rr.TimeColumn("time", duration=block.sample * self._period_s),
        ]
        if block.cycle is not None:
            indexes.append(rr.TimeColumn("cycle", sequence=block.cycle))
        if block.kind is BlockKind.TEXT:
            columns = rr.TextLog.columns(text=block.values.tolist(), level=block.levels.tolist())
        else:
            values = block.values if style.factor == 1.0 else block.values * style.factor
            columns = rr.Scalars.columns(scalars=values)
        stream.send_columns(style.path, indexes=indexes, columns=columns)

    def _style(self, block: ColumnBlock) -> SeriesStyle:
        """The block's display style; on first sight (or a wider vector), its names and colours, sent
        once as static ``SeriesLines`` / ``SeriesPoints``."""
        width = 1 if block.values.ndim == 1 else int(block.values.shape[1])
        known = self._styles.get(block.entity)
        if known is not None and known[1] >= width:
            return known[0]
        style = series_style(block.entity, width, block.names)
        self._styles[block.entity] = (style, width)
        if block.kind is BlockKind.SCALARS:
            if style.points:
                archetype: rr.SeriesPoints | rr.SeriesLines = rr.SeriesPoints(
                    names=list(style.names), colors=style.colors, markers=style.marker, marker_sizes=4.0
                )
            else:
                archetype = rr.SeriesLines(names=list(style.names), colors=style.colors)
            for stream in self._streams:
                stream.log(style.path, archetype, static=True)
        return style

    def flush(self, blocking: bool = False) -> None:
        """Push everything sent so far to the file (``blocking``: wait until it is written)."""
        for stream in self._streams:
            stream.flush(timeout_sec=5.0 if blocking else 0.0)

    def close(self) -> None:
        """Flush and close the file (it gets its footer), stop the gRPC server, compact the file."""
        if self._closed:
            return
        self._closed = True
        for stream in self._streams:
            stream.flush(timeout_sec=10.0)
            stream.disconnect()
        if self._compact and self.path.stat().st_size <= COMPACT_MAX_BYTES:
            self.compacted = compact_recording(self.path, self._blueprint)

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


def page_host(bind_host: str) -> str:
    """The host name to put in an address for a server bound to ``bind_host`` (a wildcard: loopback)."""
    return "127.0.0.1" if bind_host in ("0.0.0.0", "::", "") else bind_host


def _die_with_parent() -> None:
    """In the forked child: SIGTERM when the monitor goes, however it goes (``PR_SET_PDEATHSIG``)."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux: the monitor stops it on its way out
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)


def serve_web_viewer(
    url: str, web_port: int, host: str = "127.0.0.1", timeout_s: float = 20.0
) -> tuple[subprocess.Popen[bytes], str]:
    """Serve the Rerun web viewer on ``host:web_port``, connected to the gRPC stream ``url``.

    ``rr.serve_web_viewer`` listens on every interface; the Rerun CLI's ``--serve-web --bind`` serves
    the same page on the one asked for (with a URL to view it hosts no gRPC server of its own). Runs as
    a child process that gets SIGTERM when the monitor ends; returns it, once the page answers, and the
    page's address.

    Raises
    ------
    ValueError
        For a port outside 1..65535 or one already taken on ``host``.
    RuntimeError
        If the page does not answer within ``timeout_s``.
    """
    if not 0 < web_port < 65536:
        raise ValueError(f"web_port must be in 1..65535, got {web_port!r}")
    if not port_is_free(host, web_port):
        raise ValueError(f"web_port {web_port} on {host} is already in use")
    # The binary itself, not ``python -m rerun_cli``: that wrapper would leave it running when stopped.
    binary = Path(rerun_cli.__file__).with_name("rerun")
    argv = [str(binary), "--serve-web", "--bind", host, "--web-viewer-port", str(web_port)]
    process = subprocess.Popen(
        [*argv, url],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        preexec_fn=_die_with_parent,
    )
    deadline = time.monotonic() + timeout_s
    while port_is_free(host, web_port):
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            process.wait()
            raise RuntimeError(f"the Rerun web viewer did not come up on {host}:{web_port}")
        time.sleep(0.05)
    return process, f"http://{page_host(host)}:{web_port}/?url={quote(url, safe='')}"
