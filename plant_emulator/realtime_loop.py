"""The emulator's real-time pacing: one drive cycle per sample.

The emulator behaves like a drive's cycle: it sleeps to each absolute deadline ``start + k·Ts``
(deadlines from the start time, so errors never accumulate), latches the commands that have arrived
by then (a non-blocking read of each drive's inbox), publishes sample k (computed in the cycle before),
then decodes what it latched and advances the emulator to sample k+1. Under SCHED_FIFO it computes
that below its own priority (``protocols.realtime.EMULATOR_COMPUTE_STEP_DOWN``), under the controller
and the disturbance answering sample k, and steps back up before it sleeps. Nothing in the
period waits on a subscriber or on another thread. A command for sample k-1 not there at the
boundary of k is a *missed* slot (and *late* if it comes afterwards). Measured here: the wake-up
lateness of every sample (``jitter_*``, the longest and its sample as ``jitter_max_sample``),
overruns (a wake-up more than one period late). After an overrun the schedule moves back by the whole
periods it lost (``slipped_us``, summed): emulated time stops while the emulator stalls, so its next
sample is the one after the last it published, latched and published at once, not a burst of samples
no peer could answer, each a missed command. The answer latency is measured where the answer is
made, by the controller and the disturbance service (feedback time stamp -> command put), so no
waiting is needed here. Feedback ``timestamp_ns`` is the nominal sample instant in wall-clock
(``time.time_ns``) nanoseconds. Under a normal scheduling policy ``timing.spin_ns`` (default 0)
can buy a precise wake-up with a busy wait; under SCHED_FIFO/RR there is never a busy wait.
"""

from __future__ import annotations

import ctypes
import os
import sys
import time

from protocols.realtime import EMULATOR_COMPUTE_STEP_DOWN

from .loop import DriveLoop

__all__ = ["RealtimeLoop"]

_SWITCH_INTERVAL_S = 50e-6
_TIMER_SLACK_NS = 1_000  # real time: the kernel's default 50 us timer slack would stretch every nap
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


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


class RealtimeLoop(DriveLoop):
    """:class:`DriveLoop` paced at Ts by an absolute schedule."""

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
        publishing = computing = None
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            spin_ns = 0  # the kernel wakes a real-time sleeper on time; a spin only starves the peers
            publishing = os.sched_getparam(0)
            computing = os.sched_param(max(publishing.sched_priority - EMULATOR_COMPUTE_STEP_DOWN, 1))
        clock_ns = time.monotonic_ns
        sleep = time.sleep
        start_ns = clock_ns() + period_ns
        wall_start_ns = time.time_ns() + period_ns
        k = 0
        self.node.figures.set("slipped_us", 0.0)  # a real-time figure: none in lockstep
        while not self._done(k):
            deadline_ns = start_ns + k * period_ns
            nap_ns = deadline_ns - spin_ns - clock_ns()
            if nap_ns > 0:
                sleep(nap_ns / 1e9)
            while spin_ns and clock_ns() < deadline_ns:
                pass
            wake_ns = clock_ns()
            behind = (wake_ns - deadline_ns) // period_ns
            if behind > 0:
                # The emulator itself stalled for whole periods: emulated time stops with it (the
                # schedule moves back), instead of a burst of samples no peer could answer in time,
                # each a missed command, until the drives' watchdogs tripped.
                slip_ns = behind * period_ns
                start_ns += slip_ns
                wall_start_ns += slip_ns
                self.note_slip(slip_ns)
            latched = self.latch()  # the commands that arrived by this cycle boundary
            feedback = self.publish(wall_start_ns + k * period_ns)  # ready since the last cycle
            lateness_ns = self.note_wake(wake_ns, deadline_ns, k)
            if computing is not None:  # the answers to this feedback first (this thread only)
                os.sched_setparam(0, computing)
            self.take_latched(latched)
            self.advance(feedback)
            self.record_timing(k, lateness_ns)
            if publishing is not None:
                os.sched_setparam(0, publishing)
            k += 1
