"""The recording of an in-process run: the monitor's layout (:mod:`services.monitor.layout`), written from
the arrays the loop kept with ``rr.send_columns`` at the end."""

from __future__ import annotations

import uuid
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from protocols.keys import Axis
from services.monitor.columns import BlockKind, ColumnBlock
from services.monitor.layout import (
    CONTROL_POINTS,
    CYCLE_SERIES,
    DRIVE_WORDS,
    EVENTS,
    FEEDBACK_SERIES,
    KNOT_SERIES,
    RECORDING_FILE,
    TRACKING_ERROR,
    axis_prefix,
    drive_event,
    unstable_cycle_event,
)
from services.monitor.rerun_sink import RerunSink, default_blueprint

if TYPE_CHECKING:
    from services.launcher.inproc.loop import InprocResult

__all__ = ["RECORDING_FILE", "SampleRecord", "recording_blocks", "write_recording"]

# Rows per rr.send_columns call: large enough to be cheap, small enough for the viewer's chunk index.
_BLOCK_ROWS = 8192


@dataclass
class SampleRecord:
    """Per-sample signals the loop keeps for the recording (typed arrays: compact, cheap to append)."""

    positions: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    currents: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    feedback_demands: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    drive_words: dict[Axis, dict[str, array]] = field(
        default_factory=lambda: {a: {f: array("q") for f in DRIVE_WORDS} for a in Axis}
    )
    command_demands: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    control_words: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    setpoint_position: array = field(default_factory=lambda: array("d"))
    setpoint_velocity: array = field(default_factory=lambda: array("d"))
    setpoint_rc: array = field(default_factory=lambda: array("b"))
    setpoint_cycle: array = field(default_factory=lambda: array("q"))


def _blocks(entity: str, sample: np.ndarray, values: np.ndarray, cycle: np.ndarray | None = None):
    """``ColumnBlock`` objects of one scalar series, ``_BLOCK_ROWS`` rows at most each."""
    out = []
    for start in range(0, sample.size, _BLOCK_ROWS):
        stop = start + _BLOCK_ROWS
        out.append(
            ColumnBlock(
                entity=entity,
                kind=BlockKind.SCALARS,
                sample=sample[start:stop],
                values=np.asarray(values[start:stop], dtype=np.float64),
                cycle=None if cycle is None else cycle[start:stop],
            )
        )
    return out


def _changes(values: np.ndarray) -> np.ndarray:
    """Indices where a change-only series gets a row (the first sample and every change)."""
    if values.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([[0], np.nonzero(np.diff(values) != 0)[0] + 1]).astype(np.int64)


def _as_int(values: array) -> np.ndarray:
    return np.frombuffer(values, dtype=np.int64)


def recording_blocks(result: InprocResult) -> list[ColumnBlock]:
    """The monitor's series (the entity paths of :mod:`services.monitor.layout`) from a recorded run.

    Raises
    ------
    ValueError
        If the run was simulated without ``record=True``.
    """
    rec = result.recording
    if rec is None:
        raise ValueError("record: the run was simulated without record=True; nothing to write")
    scale = result.setup.emulator.encoder.metres_per_count
    samples = result.samples
    k = np.arange(samples, dtype=np.int64)
    blocks: list[ColumnBlock] = []
    events: list[tuple[int, str, str]] = []
    for axis in Axis:
        p = axis_prefix(axis.value)
        feedback = (
            _as_int(rec.positions[axis]) * scale,
            _as_int(rec.currents[axis]),
            _as_int(rec.feedback_demands[axis]),
        )
        for name, values in zip(FEEDBACK_SERIES, feedback, strict=True):
            blocks += _blocks(f"{p}/feedback/{name}", k, values)
        blocks += _blocks(f"{p}/command/demand_current_ma", k, _as_int(rec.command_demands[axis]))
        control = _as_int(rec.control_words[axis])
        at = _changes(control)
        blocks += _blocks(f"{p}/command/control_word", k[at], control[at])
        # The monitor writes the four drive words as one row whenever any of them changes, and an event
        # when the state or the error code changes.
        words = np.column_stack([_as_int(rec.drive_words[axis][f]) for f in DRIVE_WORDS])
        at = np.nonzero(np.concatenate([[True], np.any(words[1:] != words[:-1], axis=1)]))[0]
        for column, name in enumerate(DRIVE_WORDS):
            blocks += _blocks(f"{p}/drive/{name}", k[at], words[at, column])
        state_error = words[:, [0, 3]]
        at = np.nonzero(np.concatenate([[True], np.any(state_error[1:] != state_error[:-1], axis=1)]))[0]
        for i in at:
            state, error = int(words[i, 0]), int(words[i, 3])
            events.append((int(i), *drive_event(str(axis), state, error, int(i))))
        error = words[:, 3]
        onset = np.nonzero((error != 0) & (np.concatenate([[0], error[:-1]]) == 0))[0]
        blocks += _blocks(f"{p}/markers/fault", k[onset], np.zeros(len(onset)))
    a = axis_prefix(Axis.A.value)
    trace = result.trace
    setpoints = np.arange(len(rec.setpoint_position), dtype=np.int64)
    blocks += _blocks(f"{a}/setpoint/position_m", setpoints, np.frombuffer(rec.setpoint_position))
    blocks += _blocks(f"{a}/setpoint/velocity_m_s", setpoints, np.frombuffer(rec.setpoint_velocity))
    rc = np.frombuffer(rec.setpoint_rc, dtype=np.int8).astype(np.int64)
    at = _changes(rc)
    blocks += _blocks(f"{a}/setpoint/rc_active", setpoints[at], rc[at], _as_int(rec.setpoint_cycle)[at])
    on, off = at[rc[at] == 1], at[(rc[at] == 0) & (at > 0)]
    blocks += _blocks(f"{a}/markers/rc_on", setpoints[on], np.zeros(len(on)))
    blocks += _blocks(f"{a}/markers/rc_off", setpoints[off], np.zeros(len(off)))
    blocks += _blocks(f"{a}/{TRACKING_ERROR}", k, trace.setpoint_m - trace.position_m)
    if result.knots:
        ks = np.array([f.sample for f in result.knots], dtype=np.int64)
        kc = np.array([f.cycle for f in result.knots], dtype=np.int64)
        for name in KNOT_SERIES:
            values = np.array([getattr(f, name) for f in result.knots])
            blocks += _blocks(f"{a}/knot/{name}", ks, values, kc)
        # As the monitor: per RC update a vector of every control point's change from p* (its value
        # before its first update).
        rows, p_star, change = [], {}, np.zeros(result.setup.streamer.n)
        for i, frame in enumerate(result.knots):
            j = frame.updated_index
            if j >= 0:
                change[j] = frame.control_point_after_m - p_star.setdefault(j, frame.control_point_before_m)
                rows.append((i, change.copy()))
        if rows:
            at = np.array([i for i, _ in rows])
            blocks.append(
                ColumnBlock(
                    f"{a}/{CONTROL_POINTS}",
                    BlockKind.SCALARS,
                    ks[at],
                    np.array([c for _, c in rows]),
                    kc[at],
                )
            )
    if result.cycles:
        cs = np.array(result.cycle_samples, dtype=np.int64)
        cc = np.array([f.cycle for f in result.cycles], dtype=np.int64)
        for name in CYCLE_SERIES:
            values = np.array([float(getattr(f, name)) for f in result.cycles])
            blocks += _blocks(f"{a}/cycle/{name}", cs, values, cc)
        for sample, frame in zip(result.cycle_samples, result.cycles, strict=True):
            if not frame.stable:
                events.append((sample, unstable_cycle_event(str(Axis.A), frame.cycle, frame.reason), "WARN"))
    last = np.array([samples - 1], dtype=np.int64)
    for service, counters in result.counters.items():
        if counters:  # the run's totals, one row: a vector entity per service, as the monitor's health
            totals = np.array([[float(value) for value in counters.values()]])
            names = tuple(counters)
            blocks.append(
                ColumnBlock(f"timing/{service}/totals", BlockKind.SCALARS, last, totals, names=names)
            )
    if events:
        events.sort(key=lambda e: e[0])
        blocks.append(
            ColumnBlock(
                entity=EVENTS,
                kind=BlockKind.TEXT,
                sample=np.array([e[0] for e in events], dtype=np.int64),
                values=np.array([e[1] for e in events], dtype=object),
                levels=np.array([e[2] for e in events], dtype=object),
            )
        )
    return blocks


def write_recording(result: InprocResult, path: Path, recording_name: str) -> dict[str, int]:
    """Write the run's recording to ``path`` (the monitor's sink and blueprint); rows and blocks written."""
    with RerunSink(
        path,
        recording_id=str(uuid.uuid4()),
        period_ns=result.setup.emulator.period_ns,
        blueprint=default_blueprint(),
        recording_name=recording_name,
    ) as sink:
        sink.write(recording_blocks(result))
        return {"rows_written": sink.rows_written, "blocks_written": sink.blocks_written}
