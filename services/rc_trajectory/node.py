"""Thin Zenoh node of the RC-trajectory service: drive A's feedback in, set-points and knot/cycle frames out.

Per :class:`~protocols.frames.DriveFeedback` of axis A (sample k) the node converts the position to metres,
calls :meth:`TrajectoryStreamer.step` and publishes what it returns: ``Setpoint(sample=k+1+L)`` on the
set-point key (control stream), knot and cycle frames on theirs (monitor stream). With a lookahead L of
at least ``RECORD_INPUT_MIN_LOOKAHEAD`` samples and ``RECORD_INPUT_MIN_BATCHES`` record batches the
feedback comes batched from drive A's record key and the set-points of a batch go out as one
:class:`~protocols.frames.FrameBatch`: at 2 kHz the service then wakes ~40 times a second instead of
once per sample. A feedback frame in
the drive's ERROR state or with a non-zero error code tells the streamer the drive faulted (it pauses the
RC update, keeping the learned control points) once the drive has operated; the health status turns
``unstable`` with the streamer. The drive back in operation (a restarted controller acknowledged the fault)
resumes the update.

With ``state_file`` the learned control points and the timing are written (atomically) after every
period and read at start, so a restarted service resumes.  If the sample numbering did not continue
(``seq`` below the saved one, or more than ``resume_max_gap_periods`` periods later) only the control
points are taken.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Unpack

from protocols.bus import Bus, Publisher, StreamClass, record_batch_rows
from protocols.frames import (
    CycleFrame,
    DriveFeedback,
    Frame,
    HealthStatus,
    KnotFrame,
    ProtocolError,
    Setpoint,
    decode_record,
    decode_record_table,
)
from protocols.keys import Axis, KeyKind, ServiceName
from protocols.node import Counters, NodeContext, NodeOptions, TotalsMirror
from protocols.node_shell import LOG_FORMAT, ShellOptions, node_main, open_node
from protocols.units import EncoderScale
from services.rc_trajectory.commands import trajectory_commands
from services.rc_trajectory.fault_gate import DriveFaultGate, GateChange
from services.rc_trajectory.frequency_response import load_frequency_response
from services.rc_trajectory.repetitive import stability_from_response
from services.rc_trajectory.streamer import (
    StreamerConfig,
    TrajectoryStreamer,
    default_via_points,
)

__all__ = ["TrajectoryNodeConfig", "default_lookahead_samples", "main", "run"]

_log = logging.getLogger("rc_hil.trajectory")

SERVICE = ServiceName.TRAJECTORY
#: Default lead of the set-points over the measurements (s): three record batches of feedback (at most
#: 50 ms each, ``protocols.bus.RECORD_BATCHING``), so a late delivery on a busy box is still in time.
DEFAULT_LOOKAHEAD_S = 0.15
#: Smallest lookahead (samples) with which the node reads feedback from the record key ...
RECORD_INPUT_MIN_LOOKAHEAD = 60
#: ... and at least this many record batches of feedback (a batch waits for its last row, then travels).
RECORD_INPUT_MIN_BATCHES = 3
_COUNTERS = (
    "duplicate_feedback",
    "lost_feedback",
    "missed_via_points",
    "knots",
    "cycles",
    "drive_faults",
    "drive_holds",
)


@dataclass(frozen=True)
class TrajectoryNodeConfig:
    """Everything ``rc-hil trajectory`` needs.

    Parameters
    ----------
    node
        Rig and Zenoh options.
    streamer
        Trajectory and RC parameters.
    metres_per_count
        Drive A's encoder scale.
    frequency_response_file
        Measured frequency response of the controlled plant (``omega_rad_s,re,im`` CSV or ``.npz``,
        see :mod:`services.rc_trajectory.frequency_response`) for the eq. (9) prediction at start.
    state_file
        JSON file for save/restore of the learned control points (``None``: no persistence).
    resume_max_gap_periods
        Largest gap in feedback numbering (periods) bridged by a full resume.
    stroke_m
        Drive A's stroke (low, high) in metres: via-points sent live must lie inside it (``None``: no check).
    """

    node: NodeOptions = field(default_factory=NodeOptions)
    streamer: StreamerConfig = field(
        default_factory=lambda: StreamerConfig(via_points_m=default_via_points())
    )
    metres_per_count: float = 1e-6
    frequency_response_file: Path | None = None
    state_file: Path | None = None
    resume_max_gap_periods: int = 10
    stroke_m: tuple[float, float] | None = None

    @property
    def uses_record_input(self) -> bool:
        """Whether drive A's feedback is read from its record key (batched) rather than the key itself:
        when the set-points run far enough ahead (``lookahead_samples``) to cover a record batch's delay."""
        batch = record_batch_rows(KeyKind.FEEDBACK, self.streamer.ts_s)
        needed = max(RECORD_INPUT_MIN_LOOKAHEAD, RECORD_INPUT_MIN_BATCHES * batch)
        return self.streamer.lookahead_samples >= needed

    def __post_init__(self) -> None:
        EncoderScale(self.metres_per_count)  # ValueError naming metres_per_count
        if self.frequency_response_file is not None:
            load_frequency_response(self.frequency_response_file)  # fail at start, not mid-run
        if isinstance(self.resume_max_gap_periods, bool) or self.resume_max_gap_periods < 0:
            raise ValueError(f"resume_max_gap_periods must be >= 0, got {self.resume_max_gap_periods!r}")

    def to_dict(self) -> dict[str, Any]:
        """Effective configuration, JSON-ready (``--check-config``)."""
        streamer = asdict(self.streamer)
        streamer["via_points_m"] = list(self.streamer.via_points_m)
        return {
            "service": SERVICE,
            **self.node.to_dict(),
            "metres_per_count": self.metres_per_count,
            "frequency_response_file": None
            if self.frequency_response_file is None
            else str(self.frequency_response_file),
            "state_file": None if self.state_file is None else str(self.state_file),
            "resume_max_gap_periods": self.resume_max_gap_periods,
            "stroke_m": None if self.stroke_m is None else list(self.stroke_m),
            "feedback_input": "record" if self.uses_record_input else "direct",
            "streamer": streamer,
            "eq9_prediction": self._prediction(),
        }

    def _prediction(self) -> dict[str, Any] | None:
        if self.frequency_response_file is None:
            return None
        omega, response = load_frequency_response(self.frequency_response_file)
        report = stability_from_response(omega, response, self.streamer.knot_span_s, self.streamer.gain)
        return {
            "omega0_rad_s": report.omega0_rad_s,
            "gain_max": report.gain_max,
            "phase_min_rad": report.phase_min_rad,
            "margin": report.margin,
            "stable": report.stable,
        }


def default_lookahead_samples(streamer: StreamerConfig) -> int:
    """``DEFAULT_LOOKAHEAD_S`` in samples, capped at what the RC update delay allows ((n - r - m) N)."""
    return min(round(DEFAULT_LOOKAHEAD_S / streamer.ts_s), streamer.max_lookahead_samples)


def _write_state(path: Path, state: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(state))
    os.replace(tmp, path)


class _Loop:
    """Decode feedback, step the streamer, publish; counters and status mirrored into the health."""

    def __init__(
        self, node: NodeContext, config: TrajectoryNodeConfig, publishers: dict[type, Publisher]
    ) -> None:
        self.node = node
        self.config = config
        self.publishers = publishers
        response = None
        if config.frequency_response_file is not None:
            response = load_frequency_response(config.frequency_response_file)
        self.streamer = TrajectoryStreamer(config.streamer, frequency_response=response)
        self.scale = EncoderScale(config.metres_per_count)
        self.saved: dict[str, Any] | None = None
        if config.state_file is not None and config.state_file.is_file():
            self.saved = json.loads(config.state_file.read_text())
        self.mirror = TotalsMirror(node.counters)
        self.frames_out = 0  # frames the steps of the current message made, counted once per message
        self.record_input = config.uses_record_input
        self.fault_gate = DriveFaultGate(self.streamer)
        self.control = node.control
        commands = trajectory_commands(
            self.streamer, stroke_m=config.stroke_m, frequency_response_file=config.frequency_response_file
        )
        for spec in commands:
            self.control.register(spec)
        report = self.streamer.stability
        if report is not None:
            self.node.figures.set("eq9_margin", report.margin)
            _log.info(
                "eq. (9) prediction: G_wc = %.4g exp(j %.4g rad), |Kp G_wc - 1| = %.4g -> %s",
                report.gain_max,
                report.phase_min_rad,
                report.margin,
                "stable" if report.stable else "NOT guaranteed stable",
            )

    def live_state(self) -> dict[str, Any]:
        """What the live commands changed (read from the desk's thread: a snapshot, maybe mid-sample)."""
        streamer = self.streamer
        start, stop = streamer.rc_schedule
        return {
            "gain": streamer.gain,
            "rc_start_cycle": start,
            "rc_stop_cycle": stop,
            "next_boundary_cycle": streamer.next_boundary_cycle(),
            "pending_changes": [{"cycle": c, "command": name} for c, name in streamer.pending_changes],
            "via_points_m": streamer.via_points.tolist(),
            "control_points_m": streamer.control_points.tolist(),
            "ideal_control_points_m": streamer.ideal_control_points.tolist(),
            "unstable_reason": streamer.unstable_reason,
        }

    def resume(self, seq: int) -> None:
        """At the first feedback: resume the saved state, or take only its control points."""
        state, self.saved = self.saved, None
        if state is None:
            return
        gap = seq - int(state["next_seq"])
        try:
            if 0 <= gap <= self.config.resume_max_gap_periods * self.config.streamer.period_samples:
                try:
                    self.streamer.load_state_dict(state)
                except ValueError as exc:  # e.g. saved with another lookahead: the control points still hold
                    _log.warning("cannot resume the saved timing (%s): taking its control points only", exc)
                    self.streamer.restore_control_points(state)
                    return
                _log.info("resumed the saved trajectory state at seq %d (gap %d samples)", seq, gap)
            else:
                self.streamer.restore_control_points(state)
                _log.info("took the saved control points only (feedback numbering restarted at %d)", seq)
        except ValueError as exc:  # saved for other via-points (e.g. changed live): nothing of it applies
            _log.warning("saved state not used (%s): starting from p*", exc)

    def answer(self, feedback: DriveFeedback) -> list[Setpoint]:
        """Step the streamer on one feedback; publish its knot/cycle frames, return its set-points."""
        if self.saved is not None:
            self.resume(feedback.seq)
        change = self.fault_gate.observe(feedback.state, feedback.error_code, feedback.seq)
        if change is not None:
            self._note_gate_change(change, feedback.seq)
        return self.publish(self.streamer.step(self.scale.to_metres(feedback.position_counts), feedback.seq))

    def _note_gate_change(self, change: GateChange, seq: int) -> None:
        if change is GateChange.FAULT:
            self.node.counters.add("drive_faults")
        elif change is GateChange.HELD:
            self.node.counters.add("drive_holds")
            _log.info("%s: RC update held while the drive does not operate", self.streamer.held_reason)
        else:
            _log.info("drive operating again at seq %d: RC update resumes", seq)

    def answer_record(self, payload: bytes) -> tuple[int, list[Setpoint]]:
        """Step the streamer on a record batch of feedback: (rows taken, their set-points).

        The common batch (columns, the drive operating throughout) goes to the streamer at once
        (:meth:`TrajectoryStreamer.step_many`); anything else row by row through :meth:`answer`.
        """
        try:
            table = decode_record_table(payload)
        except ProtocolError:
            table = None  # a FrameBatch of feedback, or not a record: decode_record says which
        if table is None or table.frame_type is not DriveFeedback:
            feedbacks = decode_record(DriveFeedback, payload)
        else:
            columns = table.columns
            if self.saved is None and self.fault_gate.steady_over(columns["state"], columns["error_code"]):
                seqs = columns["seq"].tolist()
                positions = self.scale.to_metres_list(columns["position_counts"])
                return table.rows, self.publish(self.streamer.step_many(seqs, positions))
            feedbacks = table.frames()  # type: ignore[assignment]
        setpoints: list[Setpoint] = []
        for feedback in feedbacks:
            setpoints += self.answer(feedback)
        return len(feedbacks), setpoints

    def publish(self, frames: list[Frame]) -> list[Setpoint]:
        """Publish the knot and cycle frames of a step; return its set-points (sent by the caller)."""
        self.frames_out += len(frames)
        if len(frames) == 1 and type(frames[0]) is Setpoint:  # all samples but the via-points'
            return frames  # type: ignore[return-value]
        setpoints: list[Setpoint] = []
        for frame in frames:
            if type(frame) is Setpoint:
                setpoints.append(frame)
                continue
            self.publishers[type(frame)].put(frame.encode())
            if isinstance(frame, KnotFrame):
                self.node.counters.add("knots")
            elif isinstance(frame, CycleFrame):
                self.cycle_done(frame)
        return setpoints

    def cycle_done(self, frame: CycleFrame) -> None:
        self.node.counters.add("cycles")
        self.node.figures.set("via_error_max_m", frame.via_error_max_m)
        self.node.figures.set("via_error_rms_m", frame.via_error_rms_m)
        self.node.figures.set("intersample_error_max_m", frame.intersample_error_max_m)
        if not frame.stable and self.node.status != HealthStatus.UNSTABLE:
            _log.warning("RC update stopped: %s", frame.reason)
        if self.config.state_file is not None:
            _write_state(self.config.state_file, self.streamer.state_dict())

    def sync(self) -> None:
        self.mirror.update(self.streamer.counters)
        status = self.streamer.status
        if status != self.node.status and not self.node.stop:
            self.node.set_status(status)

    def serve(self, running: Callable[[], bool], inbox: Any) -> None:
        """Answer drive A's feedback: frame by frame from its key, or a record batch at a time (L > 0).

        The set-points one message yields go out as one FrameBatch: with the record input that is one
        put per record batch (up to 100 samples) instead of one per sample.
        """
        setpoint_out = self.publishers[Setpoint]
        control = self.control
        counters = self.node.counters
        while running():
            message = inbox.recv(0.05)
            if control.pending:  # between two steps: a live change never lands mid-step
                control.apply_pending()
            if message is None:
                self.sync()
                continue
            rows = 0
            setpoints: list[Setpoint] = []
            try:
                if self.record_input:  # columns (or a FrameBatch), refused as a whole if one is bad
                    rows, setpoints = self.answer_record(message.payload)
                else:
                    feedback = DriveFeedback.decode(message.payload)
                    rows, setpoints = 1, self.answer(feedback)
            except ProtocolError:
                self.node.counters.add("rejected_frames")
            counters.add("frames_in", rows)  # once per message: the counter's lock is per call
            counters.add("frames_out", self.frames_out)
            self.frames_out = 0
            setpoint_out.put_frames(setpoints)
            self.sync()


def run(
    config: TrajectoryNodeConfig,
    *,
    bus: Bus | None = None,
    **shell: Unpack[ShellOptions],
) -> int:
    """Run the trajectory node until ``stop`` (or SIGINT/SIGTERM); exit code."""
    with open_node(SERVICE, config, counters=Counters(*_COUNTERS), bus=bus, **shell) as node:
        keys = node.keys
        feedback_key = keys.feedback(Axis.A)
        inbox = node.bus.inbox([keys.record(feedback_key) if config.uses_record_input else feedback_key])
        publishers: dict[type, Any] = {
            Setpoint: node.control_publisher(keys.setpoint(Axis.A)),
            KnotFrame: node.bus.publisher(keys.knot(Axis.A), StreamClass.MONITOR),
            CycleFrame: node.bus.publisher(keys.cycle(Axis.A), StreamClass.MONITOR),
        }
        loop = _Loop(node, config, publishers)
        node.control.describe = lambda: {**config.to_dict(), "live": loop.live_state()}
        try:
            loop.serve(lambda: not node.stop, inbox)
        finally:
            loop.sync()
            if config.state_file is not None and loop.streamer.next_seq is not None:
                _write_state(config.state_file, loop.streamer.state_dict())
            inbox.close()
    return 0


def main(config: TrajectoryNodeConfig) -> int:
    """Entry point of ``rc-hil trajectory``."""
    return node_main(run, config, log_format=LOG_FORMAT)
