"""``rc-hil up --transport inproc``: the same step objects as the Zenoh services, wired in one process.

One loop plays docs/architecture.md's sample timing with the frame dataclasses handed over directly (no
encoding, no bus, no clock), so a run depends only on its configuration and is repeatable bit for bit:

1. :class:`~plant_emulator.emulator.PlantEmulator` returns ``DriveFeedback(seq=k)`` for A and B, having
   applied the commands that answered feedback k-1 over ``[(k-1)Ts, kTs)``;
2. :class:`~services.rc_trajectory.streamer.TrajectoryStreamer` takes feedback A k and returns
   ``Setpoint(sample=k+1)`` (and at k = 0 also the start value ``Setpoint(0)``), knot and cycle frames;
3. :class:`~services.controller.core.PositionController` pairs feedback A k with ``Setpoint(sample=k)``
   and answers ``DriveCommand(seq=k)``;
4. :class:`~services.disturbance.core.DisturbanceService` answers feedback B k with ``DriveCommand(seq=k)``.

A drive fault while operating ends the RC update, as the trajectory node does. The run directory gets the
files a Zenoh run leaves: ``summary.json`` (the schema of :func:`services.monitor.summary.build_summary`;
``services`` hold this process's pid and each step object's counters; no transport, so the latency is
``null`` and late/missed commands count what the emulator saw), ``trace.npz``
(:class:`~services.launcher.summary.RunTrace`), ``recording.rrd`` (the monitor's entity paths and
blueprint, written from the recorded arrays with ``rr.send_columns`` at the end) and the plots.

Configuration file (``--config FILE``, TOML): the bench tables of :mod:`plant_emulator.config`
(``period_ns``, ``[axis]``, ``[drive_a]``, ...), ``[controller]`` and ``[disturbance]`` (with
``[disturbance.load]``), read exactly as the emulator, controller and disturbance CLIs read the same file;
``--ts`` overrides the file's period for all three.
"""

from __future__ import annotations

import json
import math
import os
import time
import uuid
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator.config import EmulatorConfig, load_config
from plant_emulator.emulator import PlantEmulator
from plant_emulator.node import config_with_period
from protocols.control import CommandRefusedError, check_args, command_event, event_record
from protocols.frames import (
    CommandEvent,
    CycleFrame,
    DriveState,
    ErrorCode,
    Frame,
    HealthFrame,
    HealthStatus,
    KnotFrame,
    Setpoint,
)
from protocols.keys import Axis, RigKeys
from services.controller.core import ControllerConfig, PositionController
from services.controller.operator import drive_commands
from services.controller.settings import controller_config, disturbance_config, read_document
from services.disturbance.core import DisturbanceConfig, DisturbanceService
from services.launcher.progress import cycle_progress, cycle_status
from services.launcher.run_config import RunConfig
from services.launcher.script import CYCLE_ARGUMENT_SERVICES, ScriptCommand
from services.launcher.summary import SUMMARY_FILE, TRACE_FILE, RunTrace, finish_run
from services.launcher.up import RunOutcome
from services.monitor.accounting import FrameAccounting
from services.monitor.columns import BlockKind, ColumnBlock
from services.monitor.rerun_sink import RerunSink, default_blueprint
from services.monitor.summary import build_summary
from services.rc_trajectory.commands import trajectory_commands
from services.rc_trajectory.streamer import StreamerConfig, TrajectoryStreamer
from services.rc_trajectory.viapoints import default_via_points, load_via_points

__all__ = [
    "RECORDING_FILE",
    "InprocResult",
    "InprocSetup",
    "inproc_summary",
    "load_setup",
    "recording_blocks",
    "run_inproc",
    "simulate",
    "write_recording",
]

RECORDING_FILE = "recording.rrd"
TRANSPORT = "inproc"
# Rows per rr.send_columns call: large enough to be cheap, small enough for the viewer's chunk index.
_BLOCK_ROWS = 8192
_DRIVE_FIELDS = ("state", "status_word", "warn_word", "error_code")


@dataclass(frozen=True)
class InprocSetup:
    """Configurations of the four step objects of one run (all with the run's Ts)."""

    emulator: EmulatorConfig
    controller: ControllerConfig
    disturbance: DisturbanceConfig
    streamer: StreamerConfig

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (``summary.json["config"]["inproc"]``)."""
        streamer = {
            name: getattr(self.streamer, name)
            for name in self.streamer.__dataclass_fields__
            if name != "via_points_m"
        }
        streamer["via_points_m"] = list(self.streamer.via_points_m)
        return {
            "emulator": self.emulator.to_dict(),
            "controller": self.controller.to_dict(),
            "disturbance": self.disturbance.to_dict(),
            "streamer": streamer,
        }


def load_setup(config: RunConfig) -> InprocSetup:
    """The step objects' configurations for ``config``, read as the Zenoh services read them.

    The bench comes from ``config.config_file`` through :func:`plant_emulator.config.load_config` (as
    ``rc-hil emulator --config``), the controller and disturbance from the same document through
    :mod:`services.controller.settings` (as ``rc-hil controller/disturbance --config``); ``config.ts_s``
    replaces the period for all three. The trajectory takes the run's degree, T, Kp, r and RC start, and
    starts from the first measured position (as ``rc-hil trajectory`` does by default).

    Raises
    ------
    ValueError
        A bad file or parameter (the message names it).
    """
    bench = load_config(config.config_file) if config.config_file is not None else EmulatorConfig()
    bench = config_with_period(bench, config.ts_s)
    document = read_document(config.config_file)
    via = (
        load_via_points(config.via_points_file)
        if config.via_points_file is not None
        else default_via_points(config.n_via_points)
    )
    if len(via) != config.n_via_points:
        raise ValueError(
            f"n_via_points: the run says {config.n_via_points}, the via-point file has {len(via)}"
        )
    streamer = StreamerConfig(
        via_points_m=via,
        degree=config.degree,
        knot_span_s=config.knot_span_s,
        ts_s=config.ts_s,
        gain=config.gain,
        r=config.fir_half_length,
        rc_start_cycle=config.rc_start_cycle,
        initial_position_m=None,
    )
    return InprocSetup(
        emulator=bench,
        controller=controller_config(bench, document),
        disturbance=disturbance_config(bench, document),
        streamer=streamer,
    )


@dataclass
class _Recording:
    """Per-sample signals kept for the recording (typed arrays: compact, cheap to append)."""

    positions: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    currents: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    feedback_demands: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    drive_words: dict[Axis, dict[str, array]] = field(
        default_factory=lambda: {a: {f: array("q") for f in _DRIVE_FIELDS} for a in Axis}
    )
    command_demands: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    control_words: dict[Axis, array] = field(default_factory=lambda: {a: array("q") for a in Axis})
    setpoint_position: array = field(default_factory=lambda: array("d"))
    setpoint_velocity: array = field(default_factory=lambda: array("d"))
    setpoint_rc: array = field(default_factory=lambda: array("b"))
    setpoint_cycle: array = field(default_factory=lambda: array("q"))


@dataclass
class InprocResult:
    """Everything one in-process run produced.

    Attributes
    ----------
    setup
        The step objects' configurations.
    samples
        Feedback samples played (k = 0 .. samples - 1).
    trace
        Set-point and position of axis A per sample, knot errors (:class:`RunTrace`).
    cycles, cycle_samples
        Every :class:`CycleFrame` and the feedback ``seq`` it was emitted on.
    knots
        Every :class:`KnotFrame`.
    counters
        Per service name (``emulator``, ``controller``, ``disturbance``, ``trajectory``) its counters.
    statuses
        Per service its health status at the end.
    unstable_reason
        Why the streamer stopped the RC update ("" if it did not).
    wall_s
        Wall-clock time of the loop alone.
    """

    setup: InprocSetup
    samples: int
    trace: RunTrace
    cycles: list[CycleFrame]
    cycle_samples: list[int]
    knots: list[KnotFrame]
    counters: dict[str, dict[str, int]]
    statuses: dict[str, str]
    unstable_reason: str
    wall_s: float
    recording: _Recording | None = None
    commands: list[CommandEvent] = field(default_factory=list)

    @property
    def samples_per_s(self) -> float:
        """Loop throughput."""
        return self.samples / self.wall_s if self.wall_s > 0 else math.inf


def simulate(
    setup: InprocSetup,
    samples: int,
    *,
    record: bool = False,
    on_cycle: Callable[[CycleFrame], None] | None = None,
    tap: Callable[[str, Frame], None] | None = None,
    rig: str = "bench",
    script: Sequence[ScriptCommand] = (),
) -> InprocResult:
    """Play ``samples`` samples of the whole loop in this process (see the module docstring).

    Parameters
    ----------
    setup
        The four configurations (:func:`load_setup`).
    samples
        Feedback samples to play, ``>= 1``.
    record
        Also keep every per-sample signal the recording needs (memory: about 130 bytes a sample).
    on_cycle
        Called with each :class:`CycleFrame` as it is produced (progress display).
    tap
        Called with ``(key, frame)`` for every frame, in the order the bus would carry them, with the keys
        of ``rig`` (to feed a :class:`~services.monitor.core.MonitorCore`, or a test).
    rig
        Rig of the keys given to ``tap``.
    script
        Live commands at given cycles (:mod:`services.launcher.script`), through the same command tables
        as the services (the trajectory's carry their cycle; the others are applied when the cycle
        before ends). A refused one raises ``ValueError``.

    Returns
    -------
    InprocResult
    """
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
    emulator = PlantEmulator(setup.emulator)
    controller = PositionController(setup.controller)
    disturbance = DisturbanceService(setup.disturbance)
    streamer = TrajectoryStreamer(setup.streamer)
    scale = setup.emulator.encoder.metres_per_count
    period_ns = setup.emulator.period_ns

    sample_ax = array("q")
    setpoint_m = array("d")
    position_m = array("d")
    cycles: list[CycleFrame] = []
    cycle_samples: list[int] = []
    knots: list[KnotFrame] = []
    rec = _Recording() if record else None

    axis_a, axis_b = Axis.A, Axis.B
    error_state = DriveState.ERROR
    operating_state = DriveState.OPERATION_ENABLED
    operating = False
    faulted = False
    drive_faults = 0
    commands: dict[Axis, tuple[Any, ...]] = {}
    emulator_step = emulator.step
    streamer_step = streamer.step
    offer = controller.offer_setpoint
    controller_step = controller.step
    disturbance_step = disturbance.step
    append_position = position_m.append
    append_setpoint = setpoint_m.append
    setpoint_type, knot_type = Setpoint, KnotFrame
    keys = RigKeys(rig)
    key_of = {
        "fb_a": keys.feedback(axis_a),
        "fb_b": keys.feedback(axis_b),
        "cmd_a": keys.command(axis_a),
        "cmd_b": keys.command(axis_b),
        Setpoint: keys.setpoint(axis_a),
        KnotFrame: keys.knot(axis_a),
        CycleFrame: keys.cycle(axis_a),
    }

    next_sample = [0]
    operator = _ScriptRunner(streamer, controller, disturbance, lambda: next_sample[0])
    later = operator.apply_ahead(script)

    started = time.perf_counter()
    for k in range(samples):
        next_sample[0] = k
        feedback = emulator_step(commands, k * period_ns)
        fb_a = feedback[axis_a]
        fb_b = feedback[axis_b]
        if tap is not None:
            tap(key_of["fb_a"], fb_a)
            tap(key_of["fb_b"], fb_b)
        # Drive faults reach the streamer as the trajectory node tells them (services/rc_trajectory/node.py):
        # a fault once operating pauses the RC update, operating again without an error resumes it.
        state, error_code = fb_a.state, fb_a.error_code
        if state == operating_state and error_code == 0:
            operating = True
            if faulted:
                faulted = False
                streamer.report_recovered()
        if operating and not faulted and (state == error_state or error_code != 0):
            faulted = True
            drive_faults += 1
            streamer.report_fault(f"error code 0x{error_code:04x} at seq {fb_a.seq}")
        measured = fb_a.position_counts * scale
        append_position(measured)
        for frame in streamer_step(measured, k):
            kind = type(frame)
            if tap is not None:
                tap(key_of[kind], frame)
            if kind is setpoint_type:
                offer(frame)
                append_setpoint(frame.position_m)
                if rec is not None:
                    rec.setpoint_position.append(frame.position_m)
                    rec.setpoint_velocity.append(frame.velocity_m_s)
                    rec.setpoint_rc.append(frame.rc_active)
                    rec.setpoint_cycle.append(frame.cycle)
            elif kind is knot_type:
                knots.append(frame)
            else:
                cycles.append(frame)
                cycle_samples.append(k)
                if on_cycle is not None:
                    on_cycle(frame)
                if later:  # the controller's and disturbance's commands of the next cycle
                    next_sample[0] = k + 1
                    later = operator.apply_due(later, frame.cycle + 1)
        command_a = controller_step(fb_a)
        command_b = disturbance_step(fb_b)
        commands = {axis_a: (command_a,), axis_b: (command_b,)}
        if tap is not None:
            tap(key_of["cmd_a"], command_a)
            tap(key_of["cmd_b"], command_b)
        if rec is not None:
            for axis, fb, command in ((axis_a, fb_a, command_a), (axis_b, fb_b, command_b)):
                rec.positions[axis].append(fb.position_counts)
                rec.currents[axis].append(fb.current_ma)
                rec.feedback_demands[axis].append(fb.demand_current_ma)
                words = rec.drive_words[axis]
                words["state"].append(fb.state)
                words["status_word"].append(fb.status_word)
                words["warn_word"].append(fb.warn_word)
                words["error_code"].append(fb.error_code)
                rec.command_demands[axis].append(command.demand_current_ma)
                rec.control_words[axis].append(command.control_word)
    wall_s = time.perf_counter() - started

    sample_ax.extend(range(samples))
    knot_array = np.array([(f.cycle, f.knot, f.error_m) for f in knots], dtype=float).reshape(-1, 3)
    trace = RunTrace(
        sample=np.frombuffer(sample_ax, dtype=np.int64).copy(),
        setpoint_m=np.frombuffer(setpoint_m, dtype=np.float64)[:samples].copy(),
        position_m=np.frombuffer(position_m, dtype=np.float64).copy(),
        knot_cycle=knot_array[:, 0].astype(np.int64),
        knot_index=knot_array[:, 1].astype(np.int64),
        knot_error_m=knot_array[:, 2].copy(),
    )
    trajectory_counters = {
        **streamer.counters,
        "knots": len(knots),
        "cycles": len(cycles),
        "drive_faults": drive_faults,
    }
    return InprocResult(
        setup=setup,
        samples=samples,
        trace=trace,
        cycles=cycles,
        cycle_samples=cycle_samples,
        knots=knots,
        counters={
            "emulator": emulator.counters,
            "controller": controller.counters(),
            "disturbance": disturbance.counters(),
            "trajectory": trajectory_counters,
        },
        statuses={
            "emulator": HealthStatus.RUNNING.value,
            "controller": HealthStatus.RUNNING.value,
            "disturbance": HealthStatus.RUNNING.value,
            "trajectory": streamer.status.value,
        },
        unstable_reason=streamer.unstable_reason,
        wall_s=wall_s,
        recording=rec,
        commands=operator.events,
    )


class _ScriptRunner:
    """Applies a script's commands to the step objects with the services' own command tables."""

    def __init__(
        self,
        streamer: TrajectoryStreamer,
        controller: PositionController,
        disturbance: DisturbanceService,
        next_sample: Callable[[], int],
    ) -> None:
        tables = {
            "trajectory": trajectory_commands(streamer),
            "controller": drive_commands(controller, "A", next_sample),
            "disturbance": drive_commands(disturbance, "B", next_sample),
        }
        self.specs = {(service, spec.name): spec for service, specs in tables.items() for spec in specs}
        self.events: list[CommandEvent] = []

    def apply_ahead(self, script: Sequence[ScriptCommand]) -> list[ScriptCommand]:
        """Apply the commands that carry their cycle now; the others are returned for later."""
        for command in script:
            if command.service in CYCLE_ARGUMENT_SERVICES:
                self.apply(command)
        return [c for c in script if c.service not in CYCLE_ARGUMENT_SERVICES]

    def apply_due(self, later: list[ScriptCommand], cycle: int) -> list[ScriptCommand]:
        """Apply the commands of cycles up to ``cycle`` (which starts now); the rest are returned."""
        for command in later:
            if command.cycle <= cycle:
                self.apply(command)
        return [c for c in later if c.cycle > cycle]

    def apply(self, command: ScriptCommand) -> None:
        spec = self.specs.get((command.service, command.command))
        if spec is None:
            names = ", ".join(sorted(f"{s} {c}" for s, c in self.specs))
            raise ValueError(f"--script, {command.describe()}: unknown in process (known: {names})")
        try:
            args = check_args(spec, command.request_args())
            outcome = spec.handler(args)
        except CommandRefusedError as exc:
            raise ValueError(f"--script, {command.describe()}: refused: {exc}") from None
        self.events.append(command_event(command.service, command.command, args, "script", outcome))


# ------------------------------------------------------------------------------------------ recording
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
    """The monitor's series (:class:`services.monitor.core.MonitorCore` entity paths) from a recorded run.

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
        p = f"axis_{axis.value}"
        blocks += _blocks(f"{p}/feedback/position_m", k, _as_int(rec.positions[axis]) * scale)
        blocks += _blocks(f"{p}/feedback/current_ma", k, _as_int(rec.currents[axis]))
        blocks += _blocks(f"{p}/feedback/demand_current_ma", k, _as_int(rec.feedback_demands[axis]))
        blocks += _blocks(f"{p}/command/demand_current_ma", k, _as_int(rec.command_demands[axis]))
        control = _as_int(rec.control_words[axis])
        at = _changes(control)
        blocks += _blocks(f"{p}/command/control_word", k[at], control[at])
        # The monitor writes the four drive words as one row whenever any of them changes, and an event
        # when the state or the error code changes.
        words = np.column_stack([_as_int(rec.drive_words[axis][f]) for f in _DRIVE_FIELDS])
        at = np.nonzero(np.concatenate([[True], np.any(words[1:] != words[:-1], axis=1)]))[0]
        for column, name in enumerate(_DRIVE_FIELDS):
            blocks += _blocks(f"{p}/drive/{name}", k[at], words[at, column])
        state_error = words[:, [0, 3]]
        at = np.nonzero(np.concatenate([[True], np.any(state_error[1:] != state_error[:-1], axis=1)]))[0]
        for i in at:
            state, error = int(words[i, 0]), int(words[i, 3])
            events.append((int(i), *_drive_event(axis, state, error, int(i))))
        error = words[:, 3]
        onset = np.nonzero((error != 0) & (np.concatenate([[0], error[:-1]]) == 0))[0]
        blocks += _blocks(f"{p}/markers/fault", k[onset], np.zeros(len(onset)))
    a = "axis_A"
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
    blocks += _blocks(f"{a}/tracking_error_m", k, trace.setpoint_m - trace.position_m)
    if result.knots:
        ks = np.array([f.sample for f in result.knots], dtype=np.int64)
        kc = np.array([f.cycle for f in result.knots], dtype=np.int64)
        for name in ("error_m", "target_m", "measured_m"):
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
                    f"{a}/control_points/change_m",
                    BlockKind.SCALARS,
                    ks[at],
                    np.array([c for _, c in rows]),
                    kc[at],
                )
            )
    if result.cycles:
        cs = np.array(result.cycle_samples, dtype=np.int64)
        cc = np.array([f.cycle for f in result.cycles], dtype=np.int64)
        for name in ("via_error_max_m", "via_error_rms_m", "intersample_error_max_m", "rc_active", "stable"):
            values = np.array([float(getattr(f, name)) for f in result.cycles])
            blocks += _blocks(f"{a}/cycle/{name}", cs, values, cc)
        for sample, frame in zip(result.cycle_samples, result.cycles, strict=True):
            if not frame.stable:
                events.append((sample, f"axis A cycle {frame.cycle} unstable: {frame.reason}", "WARN"))
    last = np.array([samples - 1], dtype=np.int64)
    for service, counters in result.counters.items():
        for name, value in counters.items():
            blocks += _blocks(f"timing/{service}/{name}", last, np.array([float(value)]))
    if events:
        events.sort(key=lambda e: e[0])
        blocks.append(
            ColumnBlock(
                entity="events",
                kind=BlockKind.TEXT,
                sample=np.array([e[0] for e in events], dtype=np.int64),
                values=np.array([e[1] for e in events], dtype=object),
                levels=np.array([e[2] for e in events], dtype=object),
            )
        )
    return blocks


def _drive_event(axis: Axis, state: int, error_code: int, sample: int) -> tuple[str, str]:
    """The monitor's event text for a drive state or error change."""
    try:
        name = DriveState(state).name
    except ValueError:
        name = str(state)
    text = f"drive {axis}: {name} at sample {sample}"
    if not error_code:
        return text, "INFO"
    try:
        error = ErrorCode(error_code).name
    except ValueError:
        error = f"0x{error_code:04x}"
    return f"{text}, error {error}", "WARN"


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


# ------------------------------------------------------------------------------------------ summary
def inproc_summary(
    result: InprocResult, run_config: dict[str, Any], rig: str, **extra: Any
) -> dict[str, Any]:
    """``summary.json`` of an in-process run, in the monitor's schema (:func:`build_summary`).

    ``services`` hold this process's pid and each step object's counters, ``timing`` the emulator's
    samples and late/missed commands (latency ``null``: nothing crosses a transport), ``streams`` the
    frames each key would have carried (no gaps: nothing can be lost in process).
    """
    pid = os.getpid()
    t_ns = max(result.samples - 1, 0) * result.setup.emulator.period_ns
    health = {
        name: HealthFrame(
            service=name,
            pid=pid,
            timestamp_ns=t_ns,
            status=result.statuses[name],
            counters=counters,
            figures={},
        )
        for name, counters in result.counters.items()
    }
    keys = RigKeys(rig)
    accounting = FrameAccounting()
    received = {
        keys.feedback(Axis.A): result.samples,
        keys.feedback(Axis.B): result.samples,
        keys.command(Axis.A): result.samples,
        keys.command(Axis.B): result.samples,
        keys.setpoint(Axis.A): result.samples + 1,
        keys.knot(Axis.A): len(result.knots),
        keys.cycle(Axis.A): len(result.cycles),
    }
    for key, count in received.items():
        accounting.stats(key).received = count
    return build_summary(
        config=run_config,
        health=health,
        cycles=result.cycles,
        accounting=accounting,
        cycle_axes=["A"] * len(result.cycles),
        commands=[event_record(event) for event in result.commands],
        **extra,
    )


def run_inproc(config: RunConfig, show_progress: bool = True) -> RunOutcome:
    """Run the whole loop in this process and write the run directory (see the module docstring).

    Parameters
    ----------
    config
        The run (``transport`` is taken as inproc whatever it says; the timing mode is irrelevant: there
        is nothing to pace).
    show_progress
        A progress bar per cycle with the current via-point error.
    """
    out = config.out_dir
    out.mkdir(parents=True, exist_ok=True)
    (out / "run_config.json").write_text(json.dumps(config.as_dict(), indent=2, sort_keys=True))
    setup = load_setup(config)
    with cycle_progress(show_progress) as progress:
        task = progress.add_task("cycles", total=config.total_cycles, error="")

        def on_cycle(frame: CycleFrame) -> None:
            progress.update(task, completed=frame.cycle + 1, error=cycle_status(frame))

        result = simulate(setup, config.total_samples, record=True, on_cycle=on_cycle, script=config.script())
    written = write_recording(result, out / RECORDING_FILE, f"rc-hil {config.rig} {out.name} (inproc)")
    result.trace.save(out / TRACE_FILE)
    pid = os.getpid()
    summary = inproc_summary(
        result,
        {**config.as_dict(), "transport": TRANSPORT, "inproc": setup.as_dict()},
        config.rig,
        recordings=[RECORDING_FILE],
        trace=TRACE_FILE,
        trace_truncated=False,
        loop_wall_s=result.wall_s,
        samples_per_s=result.samples_per_s,
    )
    summary["services"]["monitor"] = {"pid": pid, **written}
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, sort_keys=True))
    finish_run(config, {name: pid for name in summary["services"]})
    return RunOutcome(out_dir=out, exit_codes={TRANSPORT: 0}, interrupted=False)
