"""Monitor core: the composition of accounting, routing and column batching, frames in, blocks out.

Pure and deterministic: frames (or their bytes) and the time ``t_ns`` go in, :class:`ColumnBlock` objects
come out. No clock, no Rerun, no Zenoh; :mod:`services.monitor.rerun_sink` writes the blocks and
:mod:`services.monitor.node` owns the bus. Each frame is accounted by
:class:`~services.monitor.accounting.FrameAccounting`, routed by its key
(:mod:`services.monitor.routing`) and turned into rows of the series groups of
:class:`~services.monitor.columns.ColumnBatcher`; :func:`services.monitor.summary.build_summary` makes
``summary.json`` of it.

Rows are indexed by the sample index k (the ``sample`` timeline of the recording, ``time = k * Ts``);
knot, control-point and cycle rows also carry the ``cycle`` timeline. Frames without a sample index of
their own (cycle, health) are placed at the newest sample seen so far.
"""

from __future__ import annotations

import math
import re
from array import array
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocols import (
    Axis,
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    DriveTiming,
    EncoderScale,
    Frame,
    HealthFrame,
    HealthStatus,
    KeyKind,
    KnotFrame,
    ProtocolError,
    Setpoint,
    decode_any,
    parse_key,
)
from protocols.control import event_record
from protocols.frames import CommandEvent, FrameBatch, RecordColumns, decode_record_table
from services.monitor.accounting import (
    CYCLE_MAX_JUMP,
    DEFAULT_MAX_JUMP,
    KNOT_MAX_JUMP,
    FrameAccounting,
    RejectReason,
    StreamStats,
)
from services.monitor.columns import BlockKind, ColumnBatcher, ColumnBlock, SeriesGroup, stack_columns
from services.monitor.layout import CONTROL_POINTS, EVENTS, axis_prefix, drive_event, unstable_cycle_event
from services.monitor.routing import JOIN_WINDOW, Join, Route, declare_groups
from services.monitor.summary import build_summary

__all__ = ["MonitorConfig", "MonitorCore"]


# Per-index series (knot errors, control points) and health series are created on first sight; these caps
# keep a stream of valid but absurd frames from creating an unbounded number of entities.
_MAX_INDEXED_SERIES = 256
_MAX_HEALTH_SERIES = 64
_MAX_SERVICES = 64
_MAX_COMMANDS = 10_000  # live commands kept for summary.json (an operator sends a few)


@dataclass(frozen=True)
class MonitorConfig:
    """Settings of the monitor core.

    Parameters
    ----------
    rig
        Rig name; frames on keys of another rig are refused as unknown keys.
    period_ns
        Sample period Ts (only reported; the sink turns sample indices into ``time``).
    metres_per_count
        Encoder scale of the drive feedback (1 µm per count on the paper's bench, §4).
    block_rows, flush_interval_ns
        See :class:`ColumnBatcher`. Every block is one Rerun chunk of the live stream, and the viewer's
        cost (and ``send_columns``'s) is per chunk: 0.75 s of rows (1,500 at 2 kHz) in one block keeps a
        live view well within a second of the loop; 2,048 rows only bounds a burst. The file gets
        larger chunks still (:class:`~services.monitor.rerun_sink.RerunSink` merges blocks for it).
    max_jump
        See :class:`FrameAccounting`.
    timing_service
        Service whose health frame supplies the summary's ``timing`` section (the emulator).
    knots_per_cycle
        Via-points n per trajectory period, if known: exact knot gap counting from the first cycle on.
    trace_axis
        Axis whose set-point, position and knot errors are kept for :meth:`MonitorCore.trace_arrays`
        (``None``: no trace).
    trace_max_samples
        Samples kept in the trace at most (24 bytes each; the default is 20 min at 2 kHz), so memory stays
        bounded on a long soak; the recording always has everything.
    """

    rig: str = "bench"
    period_ns: int = 500_000
    metres_per_count: float = 1e-6
    block_rows: int = 2048
    flush_interval_ns: int = 750_000_000
    max_jump: int = DEFAULT_MAX_JUMP
    timing_service: str = "emulator"
    knots_per_cycle: int | None = None
    trace_axis: str | None = "A"
    trace_max_samples: int = 2_400_000

    def __post_init__(self) -> None:
        if isinstance(self.period_ns, bool) or not isinstance(self.period_ns, int) or self.period_ns <= 0:
            raise ValueError(f"period_ns must be an integer > 0, got {self.period_ns!r}")
        EncoderScale(self.metres_per_count)  # raises ValueError naming metres_per_count
        n = self.knots_per_cycle
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"knots_per_cycle must be an integer >= 1 or None, got {n!r}")
        if self.trace_axis is not None:
            Axis(self.trace_axis)  # ValueError names the bad value
        if isinstance(self.trace_max_samples, bool) or self.trace_max_samples < 0:
            raise ValueError(f"trace_max_samples must be >= 0, got {self.trace_max_samples!r}")

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for ``--check-config`` and ``summary.json``."""
        return {
            "rig": self.rig,
            "period_ns": self.period_ns,
            "metres_per_count": self.metres_per_count,
            "block_rows": self.block_rows,
            "flush_interval_ns": self.flush_interval_ns,
            "max_jump": self.max_jump,
            "timing_service": self.timing_service,
            "knots_per_cycle": self.knots_per_cycle,
            "trace_axis": self.trace_axis,
            "trace_max_samples": self.trace_max_samples,
        }


# Health counter names that become an entity path part as they are (others are not plotted).
_ENTITY_PART = re.compile(r"[A-Za-z0-9_.-]{1,70}")
_SELF_REPORT_NS = 1_000_000_000
_OK_STATUSES = frozenset({HealthStatus.STARTING, HealthStatus.RUNNING, HealthStatus.STOPPING})


class MonitorCore:
    """The monitor's step object: bytes or frames of any rc-hil key in, Rerun-ready column blocks out.

    Parameters
    ----------
    config
        :class:`MonitorConfig`.

    Notes
    -----
    Series written per axis ``X`` (entity paths):

    - ``axis_X/setpoint/{position_m, velocity_m_s}``, ``axis_X/feedback/{position_m, current_ma,
      demand_current_ma}``, ``axis_X/command/demand_current_ma``: one row per sample.
    - ``axis_X/tracking_error_m``: set-point of sample k minus the measured position of sample k.
    - ``axis_X/drive/{state, status_word, warn_word, error_code}``, ``axis_X/command/control_word``,
      ``axis_X/setpoint/rc_active``: a row only when the value changes.
    - ``axis_X/knot/{error_m, target_m, measured_m}`` (one row per knot: the interpolation error
      q̃_i = q*_i − q_i at the via-point instants, paper Fig. 8, and the via-point q*_i with the position
      measured there, Fig. 6), ``axis_X/control_points/change_m`` (one row per RC update, a vector:
      p^r_j − p*_j of every control point j, eq. 8; p*_j is the value before its first update seen).
    - ``axis_X/markers/{rc_on, rc_off, fault}``: a row at 0 where the set-points' RC flag switched on or
      off and where a drive reported an error code (the fault's onset).
    - ``axis_X/timing/lateness_us`` (the drive's wake-up lateness, every sample), ``axis_X/timing/{missed,
      late}`` (only samples whose command slot was missed or that brought late commands).
    - ``axis_X/cycle/{via_error_max_m, via_error_rms_m, intersample_error_max_m, rc_active, stable}``.
    - ``timing/{service}/rates`` (one vector entity: each counter's increase per second between two
      health frames of the service, a column per counter named ``{counter}_per_s``),
      ``timing/{service}/figures`` (the figures as reported, a column each), ``monitor/{received, gaps,
      rejected}_per_s`` (the monitor's own counts, per second). A service's health is two entities, not
      one per counter: a viewer's cost grows with entities and chunks, and ~140 health entities made the
      web viewer fall behind a 2 kHz loop.
    - ``events``: text log of drive state changes, health status changes and instability reasons.
    """

    def __init__(self, config: MonitorConfig | None = None) -> None:
        self.config = config or MonitorConfig()
        self.accounting = FrameAccounting(self.config.max_jump)
        self.batcher = ColumnBatcher(self.config.block_rows, self.config.flush_interval_ns)
        self._scale = self.config.metres_per_count
        self._routes: dict[str, Route] = {}
        self._handlers: dict[KeyKind, tuple[type[Frame], Callable[..., None]]] = {
            KeyKind.FEEDBACK: (DriveFeedback, self._on_feedback),
            KeyKind.COMMAND: (DriveCommand, self._on_command),
            KeyKind.SETPOINT: (Setpoint, self._on_setpoint),
            KeyKind.KNOT: (KnotFrame, self._on_knot),
            KeyKind.CYCLE: (CycleFrame, self._on_cycle),
            KeyKind.HEALTH: (HealthFrame, self._on_health),
            KeyKind.TIMING: (DriveTiming, self._on_timing),
            KeyKind.EVENT: (CommandEvent, self._on_command_event),
        }
        self.latest_sample = 0
        self.last_feedback_seq: int | None = None
        self.health: dict[str, HealthFrame] = {}
        self.cycles: list[CycleFrame] = []
        self.cycle_axes: list[str] = []
        self.commands: list[CommandEvent] = []  # live commands the services took (protocols.control)
        self.commands_dropped = 0
        # Tracking-error join per axis prefix: set-point and measured position by sample index.
        self._joins: dict[str, Join] = {}
        self._tracking: dict[str, SeriesGroup] = {}
        self._rows_handlers: dict[KeyKind, Callable[..., bool]] = {
            KeyKind.FEEDBACK: self._feedback_rows,
            KeyKind.COMMAND: self._command_rows,
            KeyKind.SETPOINT: self._setpoint_rows,
            KeyKind.TIMING: self._timing_rows,
        }
        axis = self.config.trace_axis
        self._trace_prefix = None if axis is None else axis_prefix(Axis(axis).value)
        self._trace_sample = array("q")
        self._trace_setpoint = array("d")
        self._trace_position = array("d")
        self._trace_knot = (array("q"), array("q"), array("d"))
        self.trace_truncated = False
        self._next_self_report_ns: int | None = None
        self._events = self.batcher.group(EVENTS, (EVENTS,), kind=BlockKind.TEXT)
        self._monitor = self.batcher.group(
            "monitor", ("monitor/received_per_s", "monitor/gaps_per_s", "monitor/rejected_per_s")
        )
        self._last_report: tuple[int, int, int, int] | None = None

    # ----------------------------------------------------------------------------------------- input
    def step(self, key: str, payload: bytes, t_ns: int) -> list[ColumnBlock]:
        """Decode and account one message of ``key``; returns the blocks that became ready.

        Parameters
        ----------
        key
            The concrete key the message arrived on.
        payload
            The encoded frame.
        t_ns
            Monotonic time of arrival (drives the time-based flush only).
        """
        route = self._routes.get(key) or self._route(key)
        if route is not None:
            if route.source is None:
                self._take(key, route, payload)
            else:
                self._take_batch(key, route.source, payload)
        return self.poll(t_ns)

    def _take(self, key: str, route: Route, payload: bytes) -> None:
        route.settle_recent()
        if payload in route.recent:
            route.stats.duplicates += 1
            return
        try:
            frame = decode_any(payload)
        except ProtocolError as exc:
            self.accounting.reject(key, RejectReason.MALFORMED, str(exc))
        else:
            self._dispatch(key, route, frame, payload)

    def _take_batch(self, key: str, source: str, payload: bytes) -> None:
        """A record key's batch: each row or frame is accounted as if it had arrived on the control key."""
        try:
            table = decode_record_table(payload)
        except ProtocolError:
            self._take_frame_batch(key, source, payload)
            return
        route = self._routes.get(source) or self._route(source)
        if route is None:
            return
        if table.frame_type is not route.frame_type:
            self.accounting.reject(
                key,
                RejectReason.WRONG_FRAME_TYPE,
                f"RecordColumns of {table.frame_type.__name__} on the record key of a {route.kind.value} key "
                f"(expects {route.frame_type.__name__})",
            )
            return
        rows_handler = route.rows_handler
        if rows_handler is not None and rows_handler(source, route, table.columns):
            route.hold_recent(table)  # taken at once: its rows are the key's most recent frames
            return
        route.settle_recent()
        for frame in table.frames():
            self._take_row(source, route, frame)

    def _take_frame_batch(self, key: str, source: str, payload: bytes) -> None:
        """A record key's FrameBatch (payloads its publisher could not put in columns), or a refusal."""
        try:
            batch = FrameBatch.decode(payload)
        except ProtocolError:
            try:
                frame = decode_any(payload)
            except ProtocolError as exc:
                self.accounting.reject(key, RejectReason.MALFORMED, str(exc))
            else:
                self.accounting.reject(
                    key,
                    RejectReason.WRONG_FRAME_TYPE,
                    f"{type(frame).__name__} on a record key (expects RecordColumns or FrameBatch)",
                )
            return
        route = self._routes.get(source) or self._route(source)
        if route is None:
            return
        for frame in batch.frames:
            self._take(source, route, frame)

    def _take_row(self, key: str, route: Route, frame: Frame) -> None:
        """One row of a record batch, as :meth:`_take` takes the frame's bytes (the same duplicate check)."""
        payload = frame.encode()
        if payload in route.recent:
            route.stats.duplicates += 1
            return
        self._dispatch(key, route, frame, payload)

    def step_frame(self, key: str, frame: Frame, t_ns: int) -> list[ColumnBlock]:
        """Same as :meth:`step` for an already decoded frame (the in-process transport)."""
        route = self._routes.get(key) or self._route(key)
        if route is not None:
            route.settle_recent()
            if frame in route.recent:
                route.stats.duplicates += 1
            else:
                self._dispatch(key, route, frame, frame)
        return self.poll(t_ns)

    def poll(self, t_ns: int) -> list[ColumnBlock]:
        """Blocks that are ready: full ones, all held rows every ``flush_interval_ns``, and once a second
        the monitor's own counters."""
        due = self._next_self_report_ns
        if due is None or t_ns >= due:
            self._next_self_report_ns = t_ns + _SELF_REPORT_NS
            self._self_report(t_ns)
        return self.batcher.poll(t_ns)

    def close(self) -> list[ColumnBlock]:
        """Every row still held, as blocks (call once at the end of the run)."""
        return self.batcher.drain()

    # ----------------------------------------------------------------------------------------- routing
    def _route(self, key: str) -> Route | None:
        try:
            parsed = parse_key(key)
        except ValueError as exc:
            self.accounting.reject(key, RejectReason.UNKNOWN_KEY, str(exc))
            return None
        if parsed.rig != self.config.rig:
            self.accounting.reject(
                key, RejectReason.UNKNOWN_KEY, f"key {key!r} is not of rig {self.config.rig!r}"
            )
            return None
        if parsed.kind not in self._handlers:  # e.g. a control key: queried, never published
            self.accounting.reject(
                key, RejectReason.UNKNOWN_KEY, f"nothing is recorded on {parsed.kind.value} keys"
            )
            return None
        frame_type, handler = self._handlers[parsed.kind]
        if parsed.record:
            # No stats of its own unless a batch is refused: the frames count on the control key.
            route = Route(parsed, RecordColumns, handler, StreamStats())
            route.source = parsed.source
            self._routes[key] = route
            return route
        route = Route(parsed, frame_type, handler, self.accounting.stats(key))
        route.rows_handler = self._rows_handlers.get(parsed.kind)
        if parsed.kind in (KeyKind.FEEDBACK, KeyKind.SETPOINT):
            # Either stream may arrive first (they come in batches from different publishers).
            self._joins.setdefault(route.prefix, Join())
        tracking = declare_groups(route, self.batcher)
        if tracking is not None:
            self._tracking[route.prefix] = tracking
        self._routes[key] = route
        return route

    def _dispatch(self, key: str, route: Route, frame: Frame, original: object) -> None:
        if type(frame) is not route.frame_type:
            self.accounting.reject(
                key,
                RejectReason.WRONG_FRAME_TYPE,
                f"{type(frame).__name__} on a {route.kind.value} key (expects {route.frame_type.__name__})",
            )
            return
        received = route.stats.received
        route.handler(key, route, frame)
        if route.stats.received != received:
            route.recent.append(original)

    # ----------------------------------------------------------------------------------------- helpers
    def _event(self, text: str, level: str = "INFO") -> None:
        self._events.append((self.latest_sample, text, level))

    def _control_point(self, route: Route, sample: int, cycle: int, index: int, frame: KnotFrame) -> None:
        """A row of ``{prefix}/control_points/change_m``: p^r_j − p*_j of every control point j.

        One vector entity, not a series per point: its width is n (``knots_per_cycle``) or, when n is
        not known, the highest index seen so far plus one (a wider row starts a new group, after the
        rows held at the old width).
        """
        changes = route.point_change
        width = max(self.config.knots_per_cycle or 0, index + 1)
        group = route.groups.get("control_points")
        if width > len(changes) or group is None:
            if group is not None and group.held:
                self.batcher._emit(group)
            changes.extend([0.0] * (width - len(changes)))
            entity = f"{route.prefix}/{CONTROL_POINTS}"
            group = self.batcher.group(f"{entity}/{width}", (entity,), cycle=True, vector=True)
            route.groups["control_points"] = group
        p_star = route.p_star.setdefault(index, frame.control_point_before_m)
        changes[index] = frame.control_point_after_m - p_star
        group.append((sample, cycle, *changes))

    def _rc_switch(self, route: Route, sample: int, active: bool, previous: bool | None) -> None:
        """Markers where the RC flag of the set-points switched (not for a first flag that is off)."""
        if active:
            self._marker(route, "rc_on", sample)
        elif previous is not None:
            self._marker(route, "rc_off", sample)

    def _marker(self, route: Route, name: str, sample: int) -> None:
        """A row at 0 of ``{prefix}/markers/{name}``: an event to mark on the time axis."""
        group = route.groups.get(name)
        if group is None:
            entity = f"{route.prefix}/markers/{name}"
            group = route.groups[name] = self.batcher.group(entity, (entity,))
        group.append((sample, 0.0))

    def _joined(self, prefix: str, sample: int, reference: float, measured: float) -> None:
        """Sample ``sample``'s set-point and measured position are both known: its tracking error."""
        self._tracking[prefix].append((sample, reference - measured))
        if prefix == self._trace_prefix:
            if len(self._trace_sample) < self.config.trace_max_samples:
                self._trace_sample.append(sample)
                self._trace_setpoint.append(reference)
                self._trace_position.append(measured)
            else:
                self.trace_truncated = True

    def _join_rows(self, prefix: str, side: int, samples: np.ndarray, values: np.ndarray) -> None:
        """:meth:`_joined` for a record batch's rows (``samples`` increasing, as an accepted run is)."""
        join = self._joins[prefix]
        if samples[-1] - samples[0] >= JOIN_WINDOW:  # rows would share ring slots: one at a time
            for sample, value in zip(samples.tolist(), values.tolist(), strict=True):
                pair = join.one(side, sample, value)
                if pair is not None:
                    self._joined(prefix, sample, *pair)
            return
        joined, references, measured = join.many(side, samples, values)
        if not len(joined):
            return
        self._tracking[prefix].extend(stack_columns(joined, references - measured))
        if prefix == self._trace_prefix:
            room = self.config.trace_max_samples - len(self._trace_sample)
            if len(joined) > room:
                self.trace_truncated = True
                joined, references, measured = joined[:room], references[:room], measured[:room]
            self._trace_sample.frombytes(joined.astype(np.int64).tobytes())
            self._trace_setpoint.frombytes(references.astype(np.float64).tobytes())
            self._trace_position.frombytes(measured.astype(np.float64).tobytes())

    # ----------------------------------------------------------------------------------------- handlers
    def _on_feedback(self, key: str, route: Route, frame: DriveFeedback) -> None:
        seq = frame.seq
        if self.accounting.accept(key, seq) is not None:
            return
        self.last_feedback_seq = seq
        if seq > self.latest_sample:
            self.latest_sample = seq
        position_m = frame.position_counts * self._scale
        groups = route.groups
        groups["main"].append((seq, position_m, frame.current_ma, frame.demand_current_ma))
        drive = (frame.state, frame.status_word, frame.warn_word, frame.error_code)
        previous = route.last
        if drive != previous:
            route.last = drive
            groups["drive"].append((seq, *drive))
            if previous is None or previous[0] != frame.state or previous[3] != frame.error_code:
                self._drive_event(route, seq, frame.state, frame.error_code)
                if frame.error_code and (previous is None or not previous[3]):
                    self._marker(route, "fault", seq)
        prefix = route.prefix
        pair = self._joins[prefix].one(Join.POSITION, seq, position_m)
        if pair is not None:
            self._joined(prefix, seq, *pair)

    def _drive_event(self, route: Route, seq: int, state_value: int, error_code: int) -> None:
        self._event(*drive_event(str(route.axis), state_value, error_code, seq))

    def _on_command(self, key: str, route: Route, frame: DriveCommand) -> None:
        seq = frame.seq
        if self.accounting.accept(key, seq) is not None:
            return
        groups = route.groups
        groups["main"].append((seq, frame.demand_current_ma))
        if frame.control_word != route.last:
            route.last = frame.control_word
            groups["control_word"].append((seq, frame.control_word))
        if frame.demand_position_counts is not None:
            groups["position"].append((seq, frame.demand_position_counts * self._scale))

    def _on_timing(self, key: str, route: Route, frame: DriveTiming) -> None:
        seq = frame.seq
        if self.accounting.accept(key, seq) is not None:
            return
        route.groups["main"].append((seq, frame.lateness_ns / 1e3))
        if frame.missed or frame.late:
            route.groups["slots"].append((seq, float(frame.missed), frame.late))

    def _on_setpoint(self, key: str, route: Route, frame: Setpoint) -> None:
        sample = frame.sample
        if self.accounting.accept(key, sample) is not None:
            return
        groups = route.groups
        groups["main"].append((sample, frame.position_m, frame.velocity_m_s))
        if frame.rc_active is not route.last:
            self._rc_switch(route, sample, frame.rc_active, route.last)
            route.last = frame.rc_active
            groups["rc_active"].append((sample, frame.cycle, float(frame.rc_active)))
        prefix = route.prefix
        pair = self._joins[prefix].one(Join.SETPOINT, sample, frame.position_m)
        if pair is not None:
            self._joined(prefix, sample, *pair)

    # A record batch's rows at once: the same rows, accounting and events as the handlers above give them
    # frame by frame, from a few numpy calls. Each returns False, having changed nothing, when the run is
    # not one the accounting takes at once (FrameAccounting.accept_run); the rows are then taken one by one.
    def _feedback_rows(self, key: str, route: Route, columns: dict[str, np.ndarray]) -> bool:
        seq = columns["seq"].astype(np.int64)
        if not self.accounting.accept_run(key, seq):
            return False
        groups = route.groups
        position_m = columns["position_counts"] * self._scale
        groups["main"].extend(
            stack_columns(seq, position_m, columns["current_ma"], columns["demand_current_ma"])
        )
        drive = np.column_stack(
            (columns["state"], columns["status_word"], columns["warn_word"], columns["error_code"])
        ).astype(np.int64)
        previous = route.last
        changed = np.empty(len(seq), dtype=bool)
        changed[0] = previous is None or tuple(drive[0].tolist()) != previous
        np.any(drive[1:] != drive[:-1], axis=1, out=changed[1:])
        if changed.any():
            rows = np.flatnonzero(changed)
            groups["drive"].extend(stack_columns(seq[rows], *drive[rows].T))
            route.last = tuple(drive[-1].tolist())
            # An event where the state or the error code changed (or on the key's first row).
            event = np.empty(len(seq), dtype=bool)
            event[0] = previous is None or previous[0] != drive[0, 0] or previous[3] != drive[0, 3]
            event[1:] = (drive[1:, 0] != drive[:-1, 0]) | (drive[1:, 3] != drive[:-1, 3])
            for i in np.flatnonzero(event).tolist():
                sample = int(seq[i])
                if sample > self.latest_sample:  # as frame by frame: the event is stamped at its row
                    self.latest_sample = sample
                self._drive_event(route, sample, int(drive[i, 0]), int(drive[i, 3]))
                error_before = (previous[3] if previous is not None else 0) if i == 0 else drive[i - 1, 3]
                if drive[i, 3] and not error_before:
                    self._marker(route, "fault", sample)
        last = int(seq[-1])
        self.last_feedback_seq = last
        if last > self.latest_sample:
            self.latest_sample = last
        self._join_rows(route.prefix, Join.POSITION, seq, position_m)
        return True

    def _command_rows(self, key: str, route: Route, columns: dict[str, np.ndarray]) -> bool:
        seq = columns["seq"].astype(np.int64)
        if not self.accounting.accept_run(key, seq):
            return False
        groups = route.groups
        groups["main"].extend(stack_columns(seq, columns["demand_current_ma"]))
        word = columns["control_word"]
        changed = np.empty(len(seq), dtype=bool)
        changed[0] = route.last is None or int(word[0]) != route.last
        np.not_equal(word[1:], word[:-1], out=changed[1:])
        if changed.any():
            groups["control_word"].extend(stack_columns(seq[changed], word[changed]))
            route.last = int(word[-1])
        present = columns["demand_position_counts_present"]
        if present.any():
            counts = columns["demand_position_counts"][present]
            groups["position"].extend(stack_columns(seq[present], counts * self._scale))
        return True

    def _timing_rows(self, key: str, route: Route, columns: dict[str, np.ndarray]) -> bool:
        seq = columns["seq"].astype(np.int64)
        if not self.accounting.accept_run(key, seq):
            return False
        route.groups["main"].extend(stack_columns(seq, columns["lateness_ns"] / 1e3))
        missed, late = columns["missed"], columns["late"]
        events = (missed != 0) | (late != 0)
        if events.any():
            route.groups["slots"].extend(stack_columns(seq[events], missed[events], late[events]))
        return True

    def _setpoint_rows(self, key: str, route: Route, columns: dict[str, np.ndarray]) -> bool:
        sample = columns["sample"].astype(np.int64)
        if not self.accounting.accept_run(key, sample):
            return False
        groups = route.groups
        position_m = columns["position_m"]
        groups["main"].extend(stack_columns(sample, position_m, columns["velocity_m_s"]))
        active = columns["rc_active"]
        changed = np.empty(len(sample), dtype=bool)
        changed[0] = route.last is None or bool(active[0]) != route.last
        np.not_equal(active[1:], active[:-1], out=changed[1:])
        if changed.any():
            groups["rc_active"].extend(
                stack_columns(sample[changed], columns["cycle"][changed], active[changed])
            )
            for i in np.flatnonzero(changed).tolist():
                previous = route.last if i == 0 else bool(active[i - 1])
                self._rc_switch(route, int(sample[i]), bool(active[i]), previous)
            route.last = bool(active[-1])
        self._join_rows(route.prefix, Join.SETPOINT, sample, position_m)
        return True

    def _on_knot(self, key: str, route: Route, frame: KnotFrame) -> None:
        position = (frame.cycle, frame.knot)
        if self.accounting.accept(key, position, KNOT_MAX_JUMP, self.config.knots_per_cycle) is not None:
            return
        sample, cycle = frame.sample, frame.cycle
        route.groups["main"].append((sample, cycle, frame.error_m, frame.target_m, frame.measured_m))
        if route.prefix == self._trace_prefix:
            cycles, knots, errors = self._trace_knot
            cycles.append(cycle)
            knots.append(frame.knot)
            errors.append(frame.error_m)
        index = frame.updated_index
        if 0 <= index < _MAX_INDEXED_SERIES:
            self._control_point(route, sample, cycle, index, frame)

    def _on_cycle(self, key: str, route: Route, frame: CycleFrame) -> None:
        if self.accounting.accept(key, frame.cycle, CYCLE_MAX_JUMP) is not None:
            return
        self.cycles.append(frame)
        self.cycle_axes.append(str(route.axis))
        route.groups["main"].append(
            (
                self.latest_sample,
                frame.cycle,
                frame.via_error_max_m,
                frame.via_error_rms_m,
                frame.intersample_error_max_m,
                float(frame.rc_active),
                float(frame.stable),
            )
        )
        if not frame.stable:
            self._event(unstable_cycle_event(str(route.axis), frame.cycle, frame.reason), "WARN")

    def _from_its_service(self, key: str, route: Route, frame: HealthFrame | CommandEvent, what: str) -> bool:
        """Whether ``frame`` names the service of the key it came on; a refusal is counted if not."""
        if frame.service == route.parsed.service:
            return True
        self.accounting.reject(
            key,
            RejectReason.SERVICE_MISMATCH,
            f"{what} of service {frame.service!r} on the key of {route.parsed.service!r}",
        )
        return False

    def _on_health(self, key: str, route: Route, frame: HealthFrame) -> None:
        if not self._from_its_service(key, route, frame, "health frame"):
            return
        previous = self.health.get(frame.service)
        if previous is None and len(self.health) >= _MAX_SERVICES:
            self.accounting.reject(key, RejectReason.UNKNOWN_KEY, f"more than {_MAX_SERVICES} services")
            return
        self.accounting.accept(key)
        self.health[frame.service] = frame
        # Counters are totals since the service started: plotted as their increase per second since the
        # service's previous frame (a total of 60,000 beside a fault count of 1 shows neither), figures
        # as they are. A counter that went down (the service restarted) gives no rate for that frame.
        rates: dict[str, float] = {}
        if previous is not None and frame.timestamp_ns > previous.timestamp_ns:
            per_s = 1e9 / (frame.timestamp_ns - previous.timestamp_ns)
            for name, value in frame.counters.items():
                before = previous.counters.get(name)
                if before is not None and value >= before:
                    rates[f"{name}_per_s"] = (value - before) * per_s
        self._health_row(route, "rates", rates)
        self._health_row(route, "figures", frame.figures)
        if previous is None or previous.status != frame.status:
            level = "INFO" if frame.status in _OK_STATUSES else "WARN"
            self._event(f"service {frame.service} (pid {frame.pid}): {frame.status}", level)

    def _health_row(self, route: Route, part: str, values: Mapping[str, float]) -> None:
        """One row of the vector entity ``timing/{service}/{part}``: a column per name in the order the
        names first came (NaN where a frame lacks one); a new name widens the entity from that row on."""
        columns = route.columns.setdefault(part, [])
        for name in values:
            if name not in columns and len(columns) < _MAX_HEALTH_SERIES and _ENTITY_PART.fullmatch(name):
                columns.append(name)
        if not values or not columns:
            return
        entity = f"{route.prefix}/{part}"
        group = route.groups.get(f"{part}/{len(columns)}")
        if group is None:
            group = route.groups[f"{part}/{len(columns)}"] = self.batcher.group(
                f"{entity}/{len(columns)}", (entity,), slow=True, vector=True, names=tuple(columns)
            )
        group.append((self.latest_sample, *(values.get(name, math.nan) for name in columns)))

    def _on_command_event(self, key: str, route: Route, frame: CommandEvent) -> None:
        if not self._from_its_service(key, route, frame, "command event"):
            return
        self.accounting.accept(key)
        if len(self.commands) < _MAX_COMMANDS:
            self.commands.append(frame)
        else:
            self.commands_dropped += 1
        when = f"cycle {frame.effective_cycle}" if frame.effective_cycle >= 0 else "at once"
        if frame.effective_sample >= 0:
            when += f", sample {frame.effective_sample}"
        self._event(
            f"command {frame.service} {frame.command} {frame.args_json} from {frame.operator} ({when}): "
            f"{frame.message}"
        )

    def _self_report(self, t_ns: int) -> None:
        """The monitor's own counts as rates: frames accepted, gaps and refusals per second since the
        last report."""
        acc = self.accounting
        now = (t_ns, acc.received_total, acc.gaps_total, acc.rejected_total)
        last, self._last_report = self._last_report, now
        if last is None or now[0] <= last[0]:
            return
        per_s = 1e9 / (now[0] - last[0])
        self._monitor.append(
            (self.latest_sample, *((new - old) * per_s for new, old in zip(now[1:], last[1:], strict=True)))
        )

    # ----------------------------------------------------------------------------------------- trace
    def trace_arrays(self) -> dict[str, np.ndarray]:
        """The trace axis's signals for the run plots (``trace.npz``, fields of the launcher's RunTrace).

        Returns
        -------
        dict
            ``sample`` ``(k,)`` int64, ``setpoint_m`` and ``position_m`` ``(k,)`` float64 for every sample
            whose set-point and measured position both arrived; ``knot_cycle``, ``knot_index`` ``(j,)``
            int64 and ``knot_error_m`` ``(j,)`` float64 (q̃_i = q*_i − q_i) for every accepted knot frame.
        """
        cycles, knots, errors = self._trace_knot
        return {
            "sample": np.frombuffer(self._trace_sample, dtype=np.int64).copy(),
            "setpoint_m": np.frombuffer(self._trace_setpoint, dtype=np.float64).copy(),
            "position_m": np.frombuffer(self._trace_position, dtype=np.float64).copy(),
            "knot_cycle": np.frombuffer(cycles, dtype=np.int64).copy(),
            "knot_index": np.frombuffer(knots, dtype=np.int64).copy(),
            "knot_error_m": np.frombuffer(errors, dtype=np.float64).copy(),
        }

    # ----------------------------------------------------------------------------------------- summary
    def counters(self) -> dict[str, int]:
        """The monitor's own counters (its ``services`` entry of the summary, besides ``pid``)."""
        acc = self.accounting
        return {
            "frames_received": acc.received_total,
            "gaps": acc.gaps_total,
            "rejected_frames": acc.rejected_total,
            "rows_batched": self.batcher.rows_in,
            "rows_emitted": self.batcher.rows_out,
        }

    def summary(
        self,
        config: Mapping[str, Any],
        monitor_pid: int | None = None,
        monitor_counters: Mapping[str, int] | None = None,
        **extra: Any,
    ) -> dict[str, Any]:
        """The run summary (``summary.json``) from everything seen so far; see :func:`build_summary`.

        ``monitor_pid`` (and ``monitor_counters``, e.g. the sink's) make the monitor's own ``services``
        entry.
        """
        monitor = None
        if monitor_pid is not None:
            monitor = {"pid": monitor_pid, **self.counters(), **(monitor_counters or {})}
        return build_summary(
            config=config,
            health=self.health,
            cycles=self.cycles,
            accounting=self.accounting,
            timing_service=self.config.timing_service,
            monitor_entry=monitor,
            cycle_axes=self.cycle_axes,
            commands=[event_record(event) for event in self.commands],
            **extra,
        )
