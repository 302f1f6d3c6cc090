"""``rc-hil emulator``: the thin Zenoh node around :class:`~plant_emulator.emulator.PlantEmulator`.

It publishes ``DriveFeedback`` for drives A and B every sample on ``hil/{rig}/drive/{axis}/feedback`` and
reads ``DriveCommand`` from ``hil/{rig}/drive/{axis}/command`` (docs/architecture.md, "Sample timing").

Real-time mode
    The emulator behaves like a drive's cycle: it sleeps to each absolute deadline ``start + k·Ts``
    (deadlines from the start time, so errors never accumulate), latches the commands that have arrived
    by then (a non-blocking read of each drive's inbox), steps and publishes sample k. Nothing in the
    period waits on a subscriber or on another thread. A command for sample k-1 not there at the
    boundary of k is a *missed* slot (and *late* if it comes afterwards). Measured here: the wake-up
    lateness of every sample (``jitter_*``, the longest and its sample as ``jitter_max_sample``),
    overruns (a wake-up more than one period late). The answer latency is measured where the answer is
    made, by the controller and the disturbance service (feedback time stamp -> command put), so no
    waiting is needed here. Feedback ``timestamp_ns`` is the nominal sample instant in wall-clock
    (``time.time_ns``) nanoseconds. Under a normal scheduling policy ``timing.spin_ns`` (default 0)
    can buy a precise wake-up with a busy wait; under SCHED_FIFO/RR there is never a busy wait.
Lockstep mode
    Sample k+1 is computed only after both commands for sample k arrived (the latency figures are the
    time from publishing feedback k to receiving command k), or after
    ``lockstep_timeout_s`` (a counted timeout; the missing command is then a miss for the drive's
    watchdog). Until the first commands arrive, sample 0 is re-published every 0.1 s (peers may subscribe
    late), for at most ``startup_timeout_s``. ``timestamp_ns`` is ``k·Ts``: the stream depends only on
    the configuration and the commands, so two runs with deterministic peers are identical.

Health frames (~2 Hz, service ``emulator``) carry the counters and the figures
``jitter_{p50,p99,max}_us``, ``jitter_max_sample``, lockstep ``latency_{p50,p99,max}_us`` (the whole
run), the same over the last health
period only as ``jitter_recent_*`` and ``latency_recent_*`` (what a window of a run did: a load that
starts mid-run hardly moves the whole-run percentiles), ``period_mean_us`` and ``samples_per_s``.

Command mode (``command_mode``)
    ``current``: both drives take the commanded current. ``position-stream``: drive A runs the emulated
    drive-internal position controller (:class:`~plant_emulator.linudp_face.PositionStreamDemand`) on
    ``DriveCommand.demand_position_counts``, as a LinMot drive fed streaming position commands.
LinUDP face (``linudp_ports``)
    The axes named there are served as LinMot drives over LinUDP V2 on UDP (a drive bridge,
    ``rc-hil bridge linudp``, puts them on Zenoh); the others stay on their Zenoh keys. Real time only
    (a LinUDP drive has no lockstep), paced by :func:`~plant_emulator.linudp_face.run_realtime`; the
    health frames then carry the counters ``samples`` and the per-drive ``missed``/``late``/... ones.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from protocols.bus import Bus, Inbox, RecordingPublisher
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
from protocols.node import Counters, NodeContext, NodeOptions, StopFlag, TotalsMirror, run_node
from protocols.timing import DurationHistogram

from .config import ConfigError, EmulatorConfig
from .drive import DemandLaw
from .emulator import AXES, PlantEmulator
from .linudp_face import LinUdpFace, LinUdpFaceConfig, PositionStreamDemand, run_realtime

SERVICE = "emulator"

_CORE_COUNTERS = tuple(
    f"{name}_{axis.value.lower()}"
    for name in ("missed", "late", "stale", "rejected", "faults")
    for axis in AXES
)
EXTRA_COUNTERS = ("samples", "overruns", "lockstep_timeouts", *_CORE_COUNTERS)
"""Counters beyond :data:`protocols.node.STANDARD_COUNTERS` in the emulator's health frames."""

_ERROR = int(DriveState.ERROR)
_LATENCY_RING = 1024  # publish times kept for matching commands to their feedback
_STARTUP_REPUBLISH_S = 0.1
_SWITCH_INTERVAL_S = 50e-6
_TIMER_SLACK_NS = 1_000  # real time: the kernel's default 50 us timer slack would stretch every nap
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


class RunMode(StrEnum):
    """How the emulator paces the samples."""

    REALTIME = "realtime"
    LOCKSTEP = "lockstep"


class CommandMode(StrEnum):
    """What drive A does with a command (issue 9's two ways to close the loop)."""

    CURRENT = "current"
    POSITION_STREAM = "position-stream"


def _set_timer_slack_ns(slack_ns: int) -> int | None:
    """Set this thread's timer slack (Linux ``prctl``); the previous value, or None where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        previous = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
        if previous < 0 or libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) != 0:
            return None
    except (OSError, AttributeError):
        return None
    return int(previous)


def demand_laws(config: EmulatorConfig, mode: CommandMode) -> dict[Axis, DemandLaw]:
    """The drives' command-mode laws: position-stream puts the drive's position loop on axis A."""
    if CommandMode(mode) is CommandMode.POSITION_STREAM:
        return {Axis.A: PositionStreamDemand.for_bench(config, Axis.A)}
    return {}


@dataclass(frozen=True)
class EmulatorNodeConfig:
    """Everything ``rc-hil emulator`` runs with.

    Parameters
    ----------
    emulator
        Bench, drive and timing configuration (``period_ns`` is Ts).
    node
        Rig and Zenoh session options shared by every node.
    mode
        Real-time or lockstep pacing.
    samples
        Number of feedback samples to publish, ``None`` to run until stopped.
    startup_timeout_s
        Lockstep: longest wait for the first commands (sample 0) before running on regardless.
    health_period_s
        Period of the health frames.
    command_mode
        ``current`` or ``position-stream`` (drive A's internal position controller).
    linudp_ports
        Axes served over LinUDP V2 instead of Zenoh, with their UDP port (real time only).
    linudp_host
        Address the LinUDP face binds.
    """

    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)
    node: NodeOptions = field(default_factory=NodeOptions)
    mode: RunMode = RunMode.REALTIME
    samples: int | None = None
    startup_timeout_s: float = 30.0
    health_period_s: float = 0.5
    command_mode: CommandMode = CommandMode.CURRENT
    linudp_ports: Mapping[Axis, int] = field(default_factory=dict)
    linudp_host: str = "127.0.0.1"

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", RunMode(self.mode))
        try:
            object.__setattr__(self, "command_mode", CommandMode(self.command_mode))
        except ValueError:
            raise ConfigError(
                f"command_mode: must be 'current' or 'position-stream', got {self.command_mode!r}"
            ) from None
        ports = {Axis(axis): port for axis, port in self.linudp_ports.items()}
        object.__setattr__(self, "linudp_ports", ports)
        for axis, port in ports.items():
            if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
                raise ConfigError(f"linudp_port_{axis.value.lower()}: not a UDP port: {port!r}")
        if ports and self.mode is RunMode.LOCKSTEP:
            raise ConfigError("linudp_ports: the LinUDP face runs in real time only (no lockstep)")
        if self.samples is not None and (isinstance(self.samples, bool) or self.samples < 1):
            raise ConfigError(f"samples: must be >= 1 (or None to run forever), got {self.samples!r}")
        if not self.startup_timeout_s > 0:
            raise ConfigError(f"startup_timeout_s: must be > 0, got {self.startup_timeout_s!r}")
        if not self.health_period_s > 0:
            raise ConfigError(f"health_period_s: must be > 0, got {self.health_period_s!r}")

    def to_dict(self) -> dict[str, Any]:
        """Effective configuration, JSON-ready (``--check-config``)."""
        return {
            "service": SERVICE,
            "mode": self.mode.value,
            "samples": self.samples,
            "startup_timeout_s": self.startup_timeout_s,
            "health_period_s": self.health_period_s,
            "command_mode": self.command_mode.value,
            "linudp_ports": {axis.value: port for axis, port in self.linudp_ports.items()},
            "linudp_host": self.linudp_host,
            "emulator": self.emulator.to_dict(),
            "node": self.node.to_dict(),
        }


class _Loop:
    """The node body: receives commands, steps the emulator, publishes feedback, keeps the figures."""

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
        self.axis_of_key = {keys.command(axis): axis for axis in AXES}
        self.pending: dict[Axis, list[DriveCommand]] = {axis: [] for axis in AXES}
        self.rejected: dict[Axis, int] = dict.fromkeys(AXES, 0)
        self.jitter = DurationHistogram()
        self.latency = DurationHistogram()
        self._recent_jitter = DurationHistogram()  # since the last health figures (swapped, not cleared)
        self._recent_latency = DurationHistogram()
        self._sent_seq = [-1] * _LATENCY_RING
        self._sent_ns = [0] * _LATENCY_RING
        self._mirror = TotalsMirror(node.counters)
        self._first_wake_ns: int | None = None
        self._last_wake_ns = 0
        self._started_ns = time.monotonic_ns()
        self._faulted = False
        self.worst_lateness_sample = -1
        self._lockstep = config.mode is RunMode.LOCKSTEP  # the one mode that measures latency here

    # -- inputs ---------------------------------------------------------------------------------------
    def take(self, payload: bytes, key: str, now_ns: int | None) -> tuple[Axis, DriveCommand] | None:
        """Decode one received command; a frame that fails to decode counts as rejected (and missing).

        ``now_ns`` is its arrival time when it was waited for (lockstep: the latency figures), ``None``
        when it was latched at a cycle boundary (real time: its arrival time is not known there).
        """
        self.node.counters.add("frames_in")
        axis = self.axis_of_key.get(key)
        if axis is None:
            return None
        try:
            command = DriveCommand.decode(payload)
        except ProtocolError:
            self.rejected[axis] += 1
            self.node.counters.add("rejected_frames")
            return None
        slot = command.seq % _LATENCY_RING
        if now_ns is not None and self._sent_seq[slot] == command.seq:
            latency_ns = now_ns - self._sent_ns[slot]
            self.latency.add(latency_ns)
            self._recent_latency.add(latency_ns)
            # Only the first answer to a sample is its latency: a repeat (a re-answered duplicate
            # feedback, or a replayed old command) arriving later would count its age as latency.
            self._sent_seq[slot] = -1
        self.pending[axis].append(command)
        return axis, command

    def wait_for_command(self, axis: Axis, timeout_s: float) -> tuple[Axis, DriveCommand] | None:
        """Wait up to ``timeout_s`` for one command of ``axis`` and take it; ``None`` if none or invalid."""
        message = self.inboxes[axis].recv(timeout_s)
        if message is None:
            return None
        return self.take(message.payload, message.key, time.monotonic_ns())

    def poll_all(self, timed: bool = True) -> None:
        """Take every command already received, of both drives, without waiting (``timed``: stamp each
        with the time it was taken, for the lockstep latency)."""
        for inbox in self.inboxes.values():
            for message in inbox.drain():
                self.take(message.payload, message.key, time.monotonic_ns() if timed else None)

    def close(self) -> None:
        for inbox in self.inboxes.values():
            inbox.close()

    # -- one sample -------------------------------------------------------------------------------------
    def step_and_publish(self, t_ns: int) -> Mapping[Axis, DriveFeedback]:
        """Step the emulator with everything received, publish both feedback frames (A then B)."""
        pending, rejected = self.pending, self.rejected
        feedback = self.emulator.step(pending, t_ns, rejected)
        for commands in pending.values():  # step is done with them: reuse the lists, no new objects
            commands.clear()
        for axis in AXES:
            rejected[axis] = 0
        frame_a, frame_b = feedback[Axis.A], feedback[Axis.B]
        self._put_a(frame_a)
        self._put_b(frame_b)
        self._hold_a(frame_a, checked=True)  # encoded above: within its fields' rules
        self._hold_b(frame_b, checked=True)
        if self._lockstep:
            self.note_sent(frame_a.seq)
        self.node.counters.add("frames_out", 2)
        faulted = frame_a.state == _ERROR or frame_b.state == _ERROR
        if faulted != self._faulted:
            self._faulted = faulted
            self.node.set_status(HealthStatus.FAULTED if faulted else HealthStatus.RUNNING)
        return feedback

    def note_sent(self, seq: int) -> None:
        """Lockstep: feedback ``seq`` left now (its command's arrival then gives the latency)."""
        slot = seq % _LATENCY_RING
        self._sent_seq[slot] = seq
        self._sent_ns[slot] = time.monotonic_ns()

    def republish(self, feedback: Mapping[Axis, DriveFeedback]) -> None:
        for axis in AXES:
            self.publishers[axis].put_frame(feedback[axis])
        self.node.counters.add("frames_out", len(AXES))

    def note_wake(self, wake_ns: int, deadline_ns: int, k: int) -> int:
        """Account the wake-up of sample ``k``; its lateness in ns."""
        lateness = wake_ns - deadline_ns
        if self.worst_lateness_sample < 0 or lateness > self.jitter.max_ns:
            self.worst_lateness_sample = k  # the sample of the histogram's maximum (jitter_max_us)
        self.jitter.add(lateness)
        self._recent_jitter.add(lateness)
        if lateness > self.config.emulator.period_ns:
            self.node.counters.add("overruns")
        if self._first_wake_ns is None:
            self._first_wake_ns = wake_ns
        self._last_wake_ns = wake_ns
        return lateness

    def record_timing(self, k: int, lateness_ns: int) -> None:
        """Hold sample ``k``'s schedule for the recording (per drive: missed slot, late commands)."""
        lateness = min(max(lateness_ns, 0), U32_MAX)
        emulator = self.emulator
        missed, late = emulator.cycle_missed, emulator.cycle_late
        for axis, recorder in self.timing.items():
            # Within the fields' rules by construction (clamped above, bools): the fast column build.
            recorder.hold(DriveTiming(k, lateness, missed[axis], min(late[axis], U16_MAX)), checked=True)

    def publish_figures(self) -> None:
        """Move the core's counters and the timing figures into the node's health."""
        counts = self.emulator.counters
        totals = {name: counts[name] for name in _CORE_COUNTERS}
        totals["samples"] = counts["samples"]
        totals["late_inputs"] = counts["late_a"] + counts["late_b"]
        totals["missing_inputs"] = counts["missed_a"] + counts["missed_b"]
        self._mirror.update(totals)
        figures = self.node.figures
        # A swap, not a clear: the loop thread may be adding to the old one right now (one value lost).
        recent_jitter, self._recent_jitter = self._recent_jitter, DurationHistogram()
        recent_latency, self._recent_latency = self._recent_latency, DurationHistogram()
        for prefix, histogram in (("jitter_recent", recent_jitter), ("latency_recent", recent_latency)):
            if histogram.count == 0:  # nothing in this window: no stale figure of an earlier one
                figures.discard(*(f"{prefix}_{q}_us" for q in ("p50", "p99", "max")))
        if self.worst_lateness_sample >= 0:
            figures.set("jitter_max_sample", self.worst_lateness_sample)
        for name, value in {
            **self.jitter.summary_us("jitter"),
            **self.latency.summary_us("latency"),
            **recent_jitter.summary_us("jitter_recent"),
            **recent_latency.summary_us("latency_recent"),
        }.items():
            figures.set(name, value)
        samples = counts["samples"]
        if self._first_wake_ns is not None and self.jitter.count > 1:
            mean_ns = (self._last_wake_ns - self._first_wake_ns) / (self.jitter.count - 1)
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

    def run_realtime(self) -> None:
        # A thread of ours that holds the GIL when the loop wakes (health, record flush) would make the
        # loop wait up to the default 5 ms switch interval for it. A short interval bounds that wait.
        previous_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(min(previous_interval_s, _SWITCH_INTERVAL_S))
        previous_slack_ns = _set_timer_slack_ns(_TIMER_SLACK_NS)
        try:
            self._run_realtime()
        finally:
            sys.setswitchinterval(previous_interval_s)
            if previous_slack_ns is not None:
                _set_timer_slack_ns(previous_slack_ns)

    def _run_realtime(self) -> None:
        """One drive cycle per sample: sleep to the deadline, latch what arrived, step, publish."""
        period_ns = self.config.emulator.period_ns
        spin_ns = self.config.emulator.timing.spin_ns
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            spin_ns = 0  # the kernel wakes a real-time sleeper on time; a spin only starves the peers
        clock_ns = time.monotonic_ns
        sleep = time.sleep
        start_ns = clock_ns() + period_ns
        wall_start_ns = time.time_ns() + period_ns
        k = 0
        while not self._done(k):
            deadline_ns = start_ns + k * period_ns
            nap_ns = deadline_ns - spin_ns - clock_ns()
            if nap_ns > 0:
                sleep(nap_ns / 1e9)
            while spin_ns and clock_ns() < deadline_ns:
                pass
            lateness_ns = self.note_wake(clock_ns(), deadline_ns, k)
            self.poll_all(timed=False)  # the commands latched at this cycle boundary
            self.step_and_publish(wall_start_ns + k * period_ns)
            self.record_timing(k, lateness_ns)
            k += 1

    def run_lockstep(self) -> None:
        period_ns = self.config.emulator.period_ns
        k = 0
        while not self._done(k):
            feedback = self.step_and_publish(k * period_ns)
            k += 1
            if self._done(k):
                break
            self._await_commands(k - 1, feedback, startup=(k == 1))

    def _await_commands(self, seq: int, feedback: Mapping[Axis, DriveFeedback], *, startup: bool) -> None:
        """Lockstep: wait (bounded) until commands with ``seq`` arrived for both drives."""
        self.poll_all()
        have = {axis: any(c.seq == seq for c in self.pending[axis]) for axis in AXES}
        limit_s = self.config.startup_timeout_s if startup else self.config.emulator.timing.lockstep_timeout_s
        deadline = time.monotonic() + limit_s
        next_republish = time.monotonic() + _STARTUP_REPUBLISH_S
        while not all(have.values()):
            if self.node.stop:
                return
            now = time.monotonic()
            if now >= deadline:
                self.node.counters.add("lockstep_timeouts")
                return
            wait_s = deadline - now
            if startup:
                if now >= next_republish:
                    self.republish(feedback)
                    next_republish = now + _STARTUP_REPUBLISH_S
                wait_s = min(wait_s, max(next_republish - now, 0.0))
            # Bounded by the stop check too: a stop request ends the wait within 0.1 s.
            waiting_for = next(axis for axis in AXES if not have[axis])
            taken = self.wait_for_command(waiting_for, min(wait_s, 0.1))
            if taken is not None and taken[1].seq == seq:
                have[taken[0]] = True


def run(config: EmulatorNodeConfig, node: NodeContext) -> dict[str, Any]:
    """Run the emulator loop on an already set-up node context until done or stopped.

    Returns
    -------
    dict
        ``{"counters": ..., "figures": ...}`` at the end of the run.
    """
    if config.linudp_ports:
        return run_linudp(config, node)
    loop = _Loop(config, node)
    done = threading.Event()

    def refresh_figures() -> None:
        # Percentiles cost ~0.1 ms: computed here, off the sample loop, so they never delay a sample.
        while not done.wait(config.health_period_s):
            loop.publish_figures()

    thread = threading.Thread(target=refresh_figures, name=f"{SERVICE}-figures", daemon=True)
    thread.start()
    try:
        if config.mode is RunMode.LOCKSTEP:
            loop.run_lockstep()
        else:
            loop.run_realtime()
    finally:
        done.set()
        thread.join(timeout=2.0)
        loop.close()
    return loop.summary()


def run_linudp(config: EmulatorNodeConfig, node: NodeContext) -> dict[str, Any]:
    """Run the emulator with ``config.linudp_ports``' axes behind a LinUDP face, the others on Zenoh.

    Prints ``linudp face ready: {"A": [host, port], ...}`` on stdout once the sockets are bound (the
    ports actually bound, for a port of 0). Returns the final counters and figures.
    """
    emulator = PlantEmulator(config.emulator, demand_laws(config.emulator, config.command_mode))
    native = [axis for axis in AXES if axis not in config.linudp_ports]
    keys = node.keys
    inbox = node.bus.inbox([keys.command(axis) for axis in native]) if native else None
    publishers = {axis: node.control_publisher(keys.feedback(axis)) for axis in native}
    axis_of_key = {keys.command(axis): axis for axis in native}
    mirror = TotalsMirror(node.counters)
    started_ns = time.monotonic_ns()
    next_sync_ns = started_ns

    def sync() -> None:
        counts = emulator.counters
        mirror.update({name: counts[name] for name in ("samples", *_CORE_COUNTERS)})
        elapsed_s = (time.monotonic_ns() - started_ns) / 1e9
        if elapsed_s > 0:
            node.figures.set("samples_per_s", counts["samples"] / elapsed_s)

    def native_commands() -> dict[Axis, list[DriveCommand]]:
        pending: dict[Axis, list[DriveCommand]] = {axis: [] for axis in native}
        while inbox is not None and (message := inbox.recv(0)) is not None:
            node.counters.add("frames_in")
            try:
                pending[axis_of_key[message.key]].append(DriveCommand.decode(message.payload))
            except (ProtocolError, KeyError):
                node.counters.add("rejected_frames")
        return pending

    def on_feedback(feedback: Mapping[Axis, Any]) -> None:
        nonlocal next_sync_ns
        for axis in native:
            publishers[axis].put_frame(feedback[axis])
        if native:
            node.counters.add("frames_out", len(native))
        now_ns = time.monotonic_ns()
        if now_ns >= next_sync_ns:
            next_sync_ns = now_ns + round(config.health_period_s * 1e9)
            sync()
            faulted = any(frame.state == DriveState.ERROR for frame in feedback.values())
            status = HealthStatus.FAULTED if faulted else HealthStatus.RUNNING
            if status != node.status:
                node.set_status(status)

    face_config = LinUdpFaceConfig(
        ports=config.linudp_ports,
        host=config.linudp_host,
        metres_per_count=config.emulator.encoder.metres_per_count,
    )
    try:
        with LinUdpFace(face_config) as face:
            bound = {axis.value: list(face.address(axis)) for axis in config.linudp_ports}
            print(f"linudp face ready: {json.dumps(bound)}", flush=True)
            run_realtime(
                emulator,
                face,
                node.stop,
                native_commands=native_commands,
                on_feedback=on_feedback,
                samples=config.samples,
            )
            face_counters = face.counters()
    finally:
        if inbox is not None:
            inbox.close()
    sync()
    return {
        "counters": node.counters.snapshot(),
        "figures": node.figures.snapshot(),
        "linudp": face_counters,
    }


def main(
    config: EmulatorNodeConfig,
    *,
    bus: Bus | None = None,
    stop: StopFlag | None = None,
    print_summary: bool = True,
) -> int:
    """Entry point of ``rc-hil emulator``: run until ``samples`` are published or SIGINT/SIGTERM.

    Parameters
    ----------
    config
        Node configuration.
    bus
        A bus to use (tests: :class:`~protocols.bus.InprocBus`); a Zenoh bus from ``config.node`` if None.
    stop
        Stop flag a test or runner can set.
    print_summary
        Print the final counters and figures as one JSON line on stdout.

    Returns
    -------
    int
        Process exit status (0).
    """
    counters = Counters(*EXTRA_COUNTERS)
    with run_node(
        SERVICE,
        config.node,
        bus=bus,
        counters=counters,
        health_period_s=config.health_period_s,
        stop=stop,
        describe=config.to_dict,
    ) as node:
        summary = run(config, node)
    if print_summary:
        print(
            json.dumps({"service": SERVICE, "mode": config.mode.value, **summary}, sort_keys=True), flush=True
        )
    return 0


def config_with_period(config: EmulatorConfig, period_s: float | None) -> EmulatorConfig:
    """``config`` with Ts replaced by ``period_s`` seconds (a whole number of nanoseconds), if given."""
    if period_s is None:
        return config
    period_ns = round(period_s * 1e9)
    if not (period_s > 0 and abs(period_ns - period_s * 1e9) < 1e-3):
        raise ConfigError(f"ts: must be a positive whole number of nanoseconds in seconds, got {period_s!r}")
    return dataclasses.replace(config, period_ns=period_ns)
