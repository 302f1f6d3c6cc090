"""The emulator node's Zenoh loop body, shared by the real-time and the lockstep pacing.

Receives ``DriveCommand`` frames from ``hil/{rig}/drive/{axis}/command``, steps the
:class:`~plant_emulator.emulator.PlantEmulator`, publishes ``DriveFeedback`` on
``hil/{rig}/drive/{axis}/feedback`` (docs/architecture.md, "Sample timing") and keeps the timing figures
of the health frames.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

from protocols.bus import Inbox, Message, RecordingPublisher
from protocols.frames import (
    U16_MAX,
    U32_MAX,
    DriveCommand,
    DriveFeedback,
    DriveState,
    DriveTiming,
    HealthStatus,
    ProtocolError,
)
from protocols.keys import Axis
from protocols.node import NodeContext, TotalsMirror
from protocols.timing import WindowedHistogram

from .emulator import AXES, PlantEmulator
from .settings import CORE_COUNTERS, EmulatorNodeConfig, TimingMode, demand_laws

__all__ = ["DriveLoop"]

_ERROR = int(DriveState.ERROR)
_A, _B = Axis.A, Axis.B  # an enum member's class attribute costs ~0.13 us a lookup, a global ~0.01
_LATENCY_RING = 1024  # publish times kept for matching commands to their feedback


class DriveLoop:
    """The node body: receives commands, steps the emulator, publishes feedback, keeps the figures.

    What the real-time and the lockstep loop share (:mod:`~plant_emulator.realtime_loop`,
    :mod:`~plant_emulator.lockstep_loop` pace the samples).
    """

    def __init__(self, config: EmulatorNodeConfig, node: NodeContext) -> None:
        self.config = config
        self.node = node
        self.emulator = PlantEmulator(config.emulator, demand_laws(config.emulator, config.command_mode))
        keys = node.keys
        # One single-key inbox per drive: waiting for one drive's command then blocks inside Zenoh.
        self.inboxes: dict[Axis, Inbox] = {axis: node.bus.inbox([keys.command(axis)]) for axis in AXES}
        self.publishers: dict[Axis, RecordingPublisher] = {
            axis: node.control_publisher(keys.feedback(axis)) for axis in AXES
        }
        # Both feedback frames leave before either record batch is built (one in 50 samples builds one).
        self._put_a = self.publishers[Axis.A].put_control
        self._put_b = self.publishers[Axis.B].put_control
        self._hold_a = self.publishers[Axis.A].hold
        self._hold_b = self.publishers[Axis.B].hold
        # Real time: each sample's schedule (lateness, missed and late commands) for the recording.
        self.timing: dict[Axis, RecordingPublisher] = {
            axis: node.control_publisher(keys.timing(axis)) for axis in AXES
        }
        self._hold_timing_a = self.timing[Axis.A].hold
        self._hold_timing_b = self.timing[Axis.B].hold
        self.axis_of_key = {keys.command(axis): axis for axis in AXES}
        self.pending: dict[Axis, list[DriveCommand]] = {axis: [] for axis in AXES}
        self.rejected: dict[Axis, int] = dict.fromkeys(AXES, 0)
        # The run's and the latest health period's (one add a sample; the figures thread rolls them).
        self.jitter = WindowedHistogram()
        self.latency = WindowedHistogram()
        self._worst_lateness_ns = -(1 << 62)  # the first wake-up always sets the worst sample
        self._wakes = 0
        self._sent_seq = [-1] * _LATENCY_RING
        self._sent_ns = [0] * _LATENCY_RING
        self._mirror = TotalsMirror(node.counters)
        # Frame counts of the loop thread, plain ints: the node's locked counters take their growth with
        # the other totals (publish_figures), not three locked adds a sample on the loop's path.
        self._frames_in = 0
        self._frames_out = 0
        self._rejected_frames = 0
        self._period_ns = config.emulator.period_ns
        self._first_wake_ns: int | None = None
        self._last_wake_ns = 0
        self._started_ns = time.monotonic_ns()
        self._faulted = False
        self.worst_lateness_sample = -1
        self.slipped_ns = 0  # real time: periods the schedule moved back after overruns, summed
        self._lockstep = config.mode is TimingMode.LOCKSTEP  # the one mode that measures latency here

    # -- inputs ---------------------------------------------------------------------------------------
    def take(self, payload: bytes, key: str, now_ns: int | None) -> tuple[Axis, DriveCommand] | None:
        """Decode one received command; a frame that fails to decode counts as rejected (and missing).

        ``now_ns`` is its arrival time when it was waited for (lockstep: the latency figures), ``None``
        when it was latched at a cycle boundary (real time: its arrival time is not known there).
        """
        self._frames_in += 1
        axis = self.axis_of_key.get(key)
        if axis is None:
            return None
        try:
            command = DriveCommand.decode(payload)
        except ProtocolError:
            self.rejected[axis] += 1
            self._rejected_frames += 1
            return None
        slot = command.seq % _LATENCY_RING
        if now_ns is not None and self._sent_seq[slot] == command.seq:
            self.latency.add(now_ns - self._sent_ns[slot])
            # Only the first answer to a sample is its latency: a repeat (a re-answered duplicate
            # feedback, or a replayed old command) arriving later would count its age as latency.
            self._sent_seq[slot] = -1
        self.pending[axis].append(command)
        return axis, command

    def take_latched(self, latched: list[Message]) -> None:
        """Decode the commands latched at a cycle boundary (real time: :meth:`take` without the arrival
        time, in one call for the cycle); a frame that fails to decode counts as rejected (and missing)."""
        axis_of_key, pending, rejected = self.axis_of_key, self.pending, self.rejected
        decode = DriveCommand.decode
        for message in latched:
            axis = axis_of_key.get(message.key)
            if axis is None:
                continue
            try:
                pending[axis].append(decode(message.payload))
            except ProtocolError:
                rejected[axis] += 1
                self._rejected_frames += 1
        self._frames_in += len(latched)

    def wait_for_command(self, axis: Axis, timeout_s: float) -> tuple[Axis, DriveCommand] | None:
        """Wait up to ``timeout_s`` for one command of ``axis`` and take it; ``None`` if none or invalid."""
        message = self.inboxes[axis].recv(timeout_s)
        if message is None:
            return None
        return self.take(message.payload, message.key, time.monotonic_ns())

    def poll_all(self) -> None:
        """Take every command already received, of both drives, without waiting; each stamped with the
        time it was taken (the lockstep latency)."""
        for message in self.latch():
            self.take(message.payload, message.key, time.monotonic_ns())

    def latch(self) -> list[Message]:
        """The command frames of both drives received by now, not yet decoded (the cycle boundary)."""
        latched: list[Message] = []
        for inbox in self.inboxes.values():
            latched += inbox.drain()
        return latched

    def close(self) -> None:
        for inbox in self.inboxes.values():
            inbox.close()

    # -- one sample -------------------------------------------------------------------------------------
    def step_and_publish(self, t_ns: int) -> Mapping[Axis, DriveFeedback]:
        """Publish feedback sample k (A then B), then advance the emulator with everything received."""
        feedback = self.publish(t_ns)
        self.advance(feedback)
        return feedback

    def publish(self, t_ns: int) -> Mapping[Axis, DriveFeedback]:
        """Put feedback sample k of both drives on their control keys (A then B): it is ready at the
        cycle boundary, so nothing is computed before it leaves."""
        feedback = self.emulator.feedback(t_ns)
        # Within the fields' rules by construction: seq and stamp checked by feedback(), words and
        # state from the drive model, counts and currents from a bounded axis and clamped demands.
        self._put_a(feedback[_A], checked=True)
        self._put_b(feedback[_B], checked=True)
        if self._lockstep:
            self.note_sent(self.emulator.sample)
        return feedback

    def advance(self, feedback: Mapping[Axis, DriveFeedback]) -> None:
        """Advance the emulator to the next sample with the commands taken, then hold the published
        ``feedback`` for the record batches (after both puts: one sample in 50 builds a batch)."""
        pending, rejected = self.pending, self.rejected
        self.emulator.advance(pending, rejected)
        for commands in pending.values():  # advance is done with them: reuse the lists, no new objects
            commands.clear()
        rejected[_A] = rejected[_B] = 0
        frame_a, frame_b = feedback[_A], feedback[_B]
        self._hold_a(frame_a, checked=True)  # encoded by the put: within its fields' rules
        self._hold_b(frame_b, checked=True)
        self._frames_out += 2
        faulted = frame_a.state == _ERROR or frame_b.state == _ERROR
        if faulted != self._faulted:
            self._faulted = faulted
            self.node.set_status(HealthStatus.FAULTED if faulted else HealthStatus.RUNNING)

    def note_sent(self, seq: int) -> None:
        """Lockstep: feedback ``seq`` left now (its command's arrival then gives the latency)."""
        slot = seq % _LATENCY_RING
        self._sent_seq[slot] = seq
        self._sent_ns[slot] = time.monotonic_ns()

    def republish(self, feedback: Mapping[Axis, DriveFeedback]) -> None:
        for axis in AXES:
            self.publishers[axis].put_frame(feedback[axis])
        self._frames_out += len(AXES)

    def note_wake(self, wake_ns: int, deadline_ns: int, k: int) -> int:
        """Account the wake-up of sample ``k``; its lateness in ns."""
        lateness = wake_ns - deadline_ns
        if lateness > self._worst_lateness_ns:
            self._worst_lateness_ns = lateness
            self.worst_lateness_sample = k  # the sample of the histogram's maximum (jitter_max_us)
        self.jitter.add(lateness)
        self._wakes += 1
        if lateness > self._period_ns:
            self.node.counters.add("overruns")
        if self._first_wake_ns is None:
            self._first_wake_ns = wake_ns
        self._last_wake_ns = wake_ns
        return lateness

    def note_slip(self, slip_ns: int) -> None:
        """The schedule moved back by ``slip_ns`` after an overrun (emulated time stopped so long)."""
        self.slipped_ns += slip_ns
        self.node.figures.set("slipped_us", self.slipped_ns / 1e3)

    def record_timing(self, k: int, lateness_ns: int) -> None:
        """Hold sample ``k``'s schedule for the recording (per drive: missed slot, late commands)."""
        lateness = min(max(lateness_ns, 0), U32_MAX)
        emulator = self.emulator
        missed, late = emulator.cycle_missed, emulator.cycle_late
        # Within the fields' rules by construction (clamped here, bools): the fast column build.
        self._hold_timing_a(DriveTiming(k, lateness, missed[_A], min(late[_A], U16_MAX)), checked=True)
        self._hold_timing_b(DriveTiming(k, lateness, missed[_B], min(late[_B], U16_MAX)), checked=True)

    def publish_figures(self) -> None:
        """Move the core's counters and the timing figures into the node's health."""
        counts = self.emulator.counters
        totals = {name: counts[name] for name in CORE_COUNTERS}
        totals["samples"] = counts["samples"]
        totals["late_inputs"] = counts["late_a"] + counts["late_b"]
        totals["missing_inputs"] = counts["missed_a"] + counts["missed_b"]
        totals["frames_in"] = self._frames_in
        totals["frames_out"] = self._frames_out
        totals["rejected_frames"] = self._rejected_frames
        self._mirror.update(totals)
        figures = self.node.figures
        rolled = {
            **self.jitter.roll("jitter", "jitter_recent"),
            **self.latency.roll("latency", "latency_recent"),
        }
        for prefix in ("jitter_recent", "latency_recent"):
            if f"{prefix}_max_us" not in rolled:  # nothing in this window: no stale figure of an earlier one
                figures.discard(*(f"{prefix}_{q}_us" for q in ("p50", "p99", "max")))
        if self.worst_lateness_sample >= 0:
            figures.set("jitter_max_sample", self.worst_lateness_sample)
        for name, value in rolled.items():
            figures.set(name, value)
        samples = counts["samples"]
        wakes = self._wakes
        if self._first_wake_ns is not None and wakes > 1:
            mean_ns = (self._last_wake_ns - self._first_wake_ns) / (wakes - 1)
            figures.set("period_mean_us", mean_ns / 1e3)
        elapsed_s = (time.monotonic_ns() - self._started_ns) / 1e9
        if elapsed_s > 0:
            figures.set("samples_per_s", samples / elapsed_s)

    def summary(self) -> dict[str, Any]:
        """Counters and figures at the end of the run (printed as JSON by the CLI)."""
        self.publish_figures()
        return {"counters": self.node.counters.snapshot(), "figures": self.node.figures.snapshot()}

    # -- pacing -----------------------------------------------------------------------------------------
    def _done(self, k: int) -> bool:
        return bool(self.node.stop) or (self.config.samples is not None and k >= self.config.samples)
