"""The emulator's lockstep pacing: sample k+2 only once both commands for sample k arrived.

A command answering feedback k is latched at the boundary of sample k+1 and acts over
``[(k+1)·Ts, (k+2)·Ts)`` (:mod:`plant_emulator.emulator`): it first shows in feedback k+2. So the
emulator publishes feedback k+1 without waiting for the answers to k, then waits for them (bounded by
``lockstep_timeout_s``; a timeout is counted and the missing command is a miss for the drive's
watchdog) before it computes sample k+2. Two samples are in flight, as on a drive's cyclic bus, and
the stream is the one a strict round trip per sample would give: each sample is computed from the
same commands. The latency figures are the time from publishing feedback k to taking command k.

Until the first commands arrive, sample 0 is re-published every 0.1 s (peers may subscribe late), for
at most ``startup_timeout_s``; sample 1 leaves only after that handshake, so no peer misses it.
``timestamp_ns`` is ``k·Ts``: the stream depends only on the configuration and the commands, so two
runs with deterministic peers are identical.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

from protocols.frames import DriveCommand, DriveFeedback
from protocols.keys import Axis

from .emulator import AXES
from .loop import DriveLoop

__all__ = ["LockstepLoop"]

_STARTUP_REPUBLISH_S = 0.1


class LockstepLoop(DriveLoop):
    """:class:`DriveLoop` paced by the commands: as fast as the loop answers, deterministic."""

    def run_lockstep(self) -> None:
        period_ns = self.config.emulator.period_ns
        if self._done(0):
            return
        feedback = self.step_and_publish(0)
        if self._done(1):
            return
        self._await_commands(0, feedback, startup=True)
        k = 1
        while not self._done(k):
            # Feedback k was computed from the commands answering k-2: it leaves before the answers
            # to k-1, which the advance to sample k+1 needs, are waited for.
            feedback = self.publish(k * period_ns)
            self._await_commands(k - 1, feedback, startup=False)
            self._advance_before_answers_to(k, feedback)
            k += 1

    def _advance_before_answers_to(self, k: int, feedback: Mapping[Axis, DriveFeedback]) -> None:
        """Advance to sample k+1 with the commands answering up to k-1. Answers to feedback k already
        taken (it left before the wait) are held for the next advance, whose boundary latches them: in
        this one they would answer a sample not yet due and be refused."""
        pending = self.pending
        early: list[tuple[Axis, list[DriveCommand]]] = []
        for axis in AXES:
            commands = pending[axis]
            if any(command.seq == k for command in commands):
                early.append((axis, [command for command in commands if command.seq == k]))
                commands[:] = [command for command in commands if command.seq != k]
        self.advance(feedback)
        for axis, commands in early:
            pending[axis].extend(commands)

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
