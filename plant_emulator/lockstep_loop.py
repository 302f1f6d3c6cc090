"""The emulator's lockstep pacing: sample k+1 only once both commands for sample k arrived.

Sample k+1 is computed only after both commands for sample k arrived (the latency figures are the
time from publishing feedback k to receiving command k), or after
``lockstep_timeout_s`` (a counted timeout; the missing command is then a miss for the drive's
watchdog). Until the first commands arrive, sample 0 is re-published every 0.1 s (peers may subscribe
late), for at most ``startup_timeout_s``. ``timestamp_ns`` is ``k·Ts``: the stream depends only on
the configuration and the commands, so two runs with deterministic peers are identical.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

from protocols.frames import DriveFeedback
from protocols.keys import Axis

from .emulator import AXES
from .loop import DriveLoop

__all__ = ["LockstepLoop"]

_STARTUP_REPUBLISH_S = 0.1


class LockstepLoop(DriveLoop):
    """:class:`DriveLoop` paced by the commands: as fast as the loop answers, deterministic."""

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
