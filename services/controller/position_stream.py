"""Position-stream mode: the drive's own position controller closes the loop; rc-hil streams set-points.

The paper's point (§1, §3) is that the repetitive scheme needs no access to the plant's control law: it
only shapes the reference of whatever closed loop is there. Here that closed loop is the drive's factory
position controller (LinMot streaming position commands, issue 9), so per feedback frame k

.. math:: \\text{demand\\_position\\_counts}_k = \\operatorname{round}(q^{r}_k / s)

with :math:`q^r_k` the RC-trajectory set-point of sample k and :math:`s` metres per count; the demand
current of the command is 0 (the drive computes its own). The drive's state machine is sequenced exactly
as in current mode (:class:`~services.drive.sequencer.DriveSequencer`), set-points are paired
with feedback by :class:`~services.controller.core.SetpointSelector`, a lost trajectory quick-stops.
"""

from __future__ import annotations

from enum import StrEnum

from protocols.frames import I32_MAX, I32_MIN, DriveCommand, DriveFeedback
from services.controller.core import ControllerConfig, PositionController

__all__ = ["ControlLaw", "PositionStreamController", "make_controller"]


class ControlLaw(StrEnum):
    """Which law the controller service runs (``rc-hil controller --law``)."""

    CASCADE = "cascade"
    """rc-hil's velocity/position cascade computes the demand current (current mode)."""
    POSITION_STREAM = "position-stream"
    """The set-points go to the drive as position demands; the drive's controller closes the loop."""


class PositionStreamController(PositionController):
    """Step object of position-stream mode: feedback and set-points in, ``DriveCommand`` with a position out.

    Same inputs, counters, fault and shutdown behaviour as :class:`PositionController`; only the output
    differs: ``demand_current_ma = 0`` and ``demand_position_counts`` the set-point of sample k (the
    position held where operation was enabled while no set-point has arrived; the measured position while
    the drive does not operate, so it never jumps when it is enabled).
    """

    def step(self, feedback: DriveFeedback) -> DriveCommand:
        """Answer feedback ``k`` of drive A with ``DriveCommand(seq=k, demand_position_counts=...)``."""
        position_m, choice, control_word, operating = self._observe(feedback)
        if not operating:
            self._left_operation()
            return DriveCommand(feedback.seq, control_word, 0, feedback.position_counts)
        if self._hold_position_m is None:
            self._hold_position_m = position_m
        reference_m = self._hold_position_m if choice.setpoint is None else choice.setpoint.position_m
        reference_m, _ = self._caught_up(reference_m, 0.0, position_m, choice)
        self.last_reference_m = reference_m
        counts = round(reference_m / self._m_per_count)
        if not I32_MIN <= counts <= I32_MAX:
            # Beyond the wire's i32: clamp (the drive's stroke limit then faults it); counted as saturated.
            self.saturated_samples += 1
            counts = min(max(counts, I32_MIN), I32_MAX)
        return DriveCommand(feedback.seq, control_word, 0, counts)


def make_controller(law: ControlLaw, config: ControllerConfig | None = None) -> PositionController:
    """The step object of ``law`` (both share :class:`PositionController`'s interface)."""
    if ControlLaw(law) is ControlLaw.POSITION_STREAM:
        return PositionStreamController(config)
    return PositionController(config)
