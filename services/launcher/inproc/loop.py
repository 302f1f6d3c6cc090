"""The in-process loop: the step objects of one run, played sample by sample (:func:`simulate`)."""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plant_emulator.emulator import PlantEmulator
from protocols.control import CommandRefusedError, check_args, command_event
from protocols.frames import CommandEvent, CycleFrame, Frame, HealthStatus, KnotFrame, Setpoint
from protocols.keys import Axis, RigKeys
from services.controller.core import PositionController
from services.disturbance.core import DisturbanceService
from services.drive.commands import drive_commands
from services.launcher.inproc.recording import SampleRecord
from services.launcher.inproc.setup import InprocSetup
from services.launcher.script import CYCLE_ARGUMENT_SERVICES, ScriptCommand
from services.launcher.summary import RunTrace
from services.rc_trajectory.commands import trajectory_commands
from services.rc_trajectory.fault_gate import DriveFaultGate
from services.rc_trajectory.streamer import TrajectoryStreamer

__all__ = ["InprocResult", "simulate"]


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
    recording: SampleRecord | None = None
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
    rec = SampleRecord() if record else None

    axis_a, axis_b = Axis.A, Axis.B
    fault_gate = DriveFaultGate(streamer)
    observe_drive = fault_gate.observe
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
        # Drive faults reach the streamer as the trajectory node tells them (the same DriveFaultGate): a
        # fault once operating pauses the RC update, operating again without an error resumes it.
        observe_drive(fb_a.state, fb_a.error_code, fb_a.seq)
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
        "drive_faults": fault_gate.faults,
        "drive_holds": fault_gate.holds,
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
