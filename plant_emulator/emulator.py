"""The emulator step object: two drives on one rigid axis, one feedback frame per drive per sample.

Sample timing (docs/architecture.md, "Sample timing"): ``step`` number k returns ``DriveFeedback(seq=k)``
for A and B, the state at ``t = k·Ts``, then latches the commands handed to it (those answering feedback
k-1) and advances the axis over ``[k·Ts, (k+1)·Ts)`` with the latest valid command of each drive
(zero-order hold). A drive on a cyclic bus works so: what it latches at a cycle boundary acts from that
cycle on and shows in the next feedback, so the feedback of a cycle is ready at its boundary and leaves
before any computation (the real-time loop calls :meth:`PlantEmulator.feedback` and
:meth:`PlantEmulator.advance` apart). Seen from the controller, the plant has one sample of transport
delay more than a model that applies each answer over the period before it was computed.

Commands handed to ``step`` are everything that arrived for that drive since the previous step, in any
order. Per drive and sample:

- a command with ``seq == k-1`` is on time; the newest valid command (highest ``seq`` not yet applied) is
  held and its control word drives the state machine;
- a command with ``seq < k-1`` newer than the held one is *late* (it missed its deadline); it still
  counts as a valid command (and is applied if it is the newest) since it is what the controller said
  last; one not newer than the held command (a duplicate) is *stale* and ignored;
- a command with ``seq > k-1`` answers feedback that was never sent: rejected;
- once the first valid command of a drive has arrived, every sample without an on-time command is
  *missed*; a sample without any valid command feeds the drive's watchdog. Frames that failed to decode
  are reported through ``rejected`` and count as missing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

from protocols.frames import U32_MAX, DriveCommand, DriveFeedback
from protocols.keys import Axis

from .config import EmulatorConfig
from .drive import DemandLaw, LinMotDrive, Reported
from .physics import AxisState, Encoder, RigidAxis

AXES: tuple[Axis, Axis] = (Axis.A, Axis.B)
_A, _B = AXES  # module globals: an enum member read (Axis.A) costs ~130 ns on Python 3.11
# Counter-name suffix per axis, computed once (Axis.value is an enum property: slow per sample).
_SUFFIX = {axis: axis.value.lower() for axis in AXES}


class PlantEmulator:
    """Pure step object of the plant: drives A and B plus the rigid axis.

    Parameters
    ----------
    config
        The whole emulator configuration.
    laws
        Optional command-mode seam per axis (default: current mode for both).

    Notes
    -----
    No clock, no I/O: ``t_ns`` is only stamped into the feedback. Two emulators built from equal
    configurations and fed equal command sequences return equal feedback sequences.
    """

    def __init__(self, config: EmulatorConfig, laws: Mapping[Axis, DemandLaw] | None = None) -> None:
        self.config = config
        self._axis = RigidAxis(
            config.axis, config.motor_a, config.motor_b, config.drive_a, config.drive_b, config.substeps
        )
        # Each stator has its own encoder; with noise on, their noise is independent (seed, seed + 1).
        seed = config.encoder.noise_seed
        self._encoders = {
            Axis.A: Encoder(config.encoder),
            Axis.B: Encoder(dataclasses.replace(config.encoder, noise_seed=seed + 1)),
        }
        laws = laws or {}
        scale = self._encoders[Axis.A].scale
        self.drives: dict[Axis, LinMotDrive] = {
            Axis.A: LinMotDrive(config.drive_a, scale, config.period_s, laws.get(Axis.A)),
            Axis.B: LinMotDrive(config.drive_b, scale, config.period_s, laws.get(Axis.B)),
        }
        self._drive_pair = (self.drives[Axis.A], self.drives[Axis.B])
        self._read_pair = (self._encoders[Axis.A].reader(), self._encoders[Axis.B].reader())
        self._period_s = config.period_s
        self._sample = 0
        self._last_seq: dict[Axis, int] = {Axis.A: -1, Axis.B: -1}
        self.cycle_missed: dict[Axis, bool] = {Axis.A: False, Axis.B: False}
        """Per drive: the last ``step`` latched no on-time command (a *missed* slot)."""
        self.cycle_late: dict[Axis, int] = {Axis.A: 0, Axis.B: 0}
        """Per drive: commands of earlier samples the last ``step`` received (they missed their slot)."""
        self._counts: dict[str, int] = {}
        for axis in AXES:
            suffix = axis.value.lower()
            for name in ("missed", "late", "stale", "rejected"):
                self._counts[f"{name}_{suffix}"] = 0
        self._observed = self._observe()  # sample 0: the initial state, before any command

    @property
    def sample(self) -> int:
        """Index k of the next feedback ``step`` will return."""
        return self._sample

    @property
    def axis_state(self) -> AxisState:
        """True physical state (for tests and monitoring; the controller only sees the encoder)."""
        return self._axis.state

    @property
    def counters(self) -> dict[str, int]:
        """Samples produced and per-drive missed/late/rejected command counts, faults latched."""
        counts = dict(self._counts)
        counts["samples"] = self._sample
        for axis in AXES:
            drive = self.drives[axis]
            suffix = axis.value.lower()
            counts[f"rejected_{suffix}"] += drive.rejected
            counts[f"faults_{suffix}"] = drive.faults
        return counts

    def step(
        self,
        commands: Mapping[Axis, Sequence[DriveCommand]],
        t_ns: int,
        rejected: Mapping[Axis, int] | None = None,
    ) -> dict[Axis, DriveFeedback]:
        """Return feedback sample k, then latch ``commands`` and advance the axis to sample k+1.

        ``step`` is :meth:`feedback` followed by :meth:`advance`; the real-time loop calls the two apart,
        so that feedback k leaves at the cycle boundary before any of the period's computation.

        Parameters
        ----------
        commands
            Per axis, the commands received since the previous step (missing axes: none received): the
            commands latched at the boundary of sample k, answering feedback k-1.
        t_ns
            Time stamp of sample k in nanoseconds (written to ``DriveFeedback.timestamp_ns``).
        rejected
            Per axis, command frames received since the previous step that failed to decode.

        Returns
        -------
        dict[Axis, DriveFeedback]
            ``DriveFeedback(seq=k)`` for ``Axis.A`` and ``Axis.B``.
        """
        feedback = self.feedback(t_ns)
        self.advance(commands, rejected)
        return feedback

    def feedback(self, t_ns: int) -> dict[Axis, DriveFeedback]:
        """Feedback sample k, the state at ``t = k·Ts`` (computed by the previous :meth:`advance`).

        Nothing is computed here but the two frames, stamped ``t_ns``; calling it twice before an
        :meth:`advance` returns the same sample again.
        """
        if isinstance(t_ns, bool) or not isinstance(t_ns, int) or t_ns < 0:
            raise ValueError(f"t_ns: must be a non-negative int, got {t_ns!r}")
        k = self._sample
        if k > U32_MAX:
            raise OverflowError("sample: the u32 feedback sequence number is exhausted")
        observed_a, observed_b = self._observed
        return {_A: DriveFeedback(k, t_ns, *observed_a), _B: DriveFeedback(k, t_ns, *observed_b)}

    def advance(
        self, commands: Mapping[Axis, Sequence[DriveCommand]], rejected: Mapping[Axis, int] | None = None
    ) -> None:
        """Latch the commands of sample k's boundary and advance the axis over ``[k·Ts, (k+1)·Ts)``.

        Each drive holds the newest valid command (zero-order hold) over the next period, as a drive on
        a cyclic bus applies what it latched from its next cycle on; the state at ``(k+1)·Ts`` is what
        the next :meth:`feedback` returns.
        """
        if rejected:
            for axis, count in rejected.items():
                if count:  # the loop hands both drives' zeros every sample: no key to build for them
                    if count < 0:
                        raise ValueError(f"rejected[{axis}]: must be >= 0, got {count}")
                    self._counts[f"rejected_{_SUFFIX[axis]}"] += count
        k = self._sample
        drive_a, drive_b = self._drive_pair
        out_a = drive_a.apply(self._select(_A, commands.get(_A, ()), k - 1))
        out_b = drive_b.apply(self._select(_B, commands.get(_B, ()), k - 1))
        self._axis.advance(
            out_a.demand_current_ma * 1e-3,
            out_b.demand_current_ma * 1e-3,
            self._period_s,
            out_a.powered,
            out_b.powered,
        )
        self._observed = self._observe()
        self._sample = k + 1

    def _observe(self) -> tuple[Reported, Reported]:
        """Both drives observe the axis at the sample instant: each one's feedback fields but seq and time."""
        position_m, current_a_amp, current_b_amp = self._axis.position_and_currents()
        read_a, read_b = self._read_pair
        drive_a, drive_b = self._drive_pair
        return (
            drive_a.report(read_a(position_m), current_a_amp * 1e3),
            drive_b.report(read_b(position_m), current_b_amp * 1e3),
        )

    def _select(self, axis: Axis, received: Sequence[DriveCommand], expected_seq: int) -> DriveCommand | None:
        """Newest valid command among ``received`` for the sample answering feedback ``expected_seq``."""
        suffix = _SUFFIX[axis]
        last_seq = self._last_seq[axis]
        newest: DriveCommand | None = None
        on_time = False
        late = 0
        for command in received:
            seq = command.seq
            if seq > expected_seq:
                self._counts[f"rejected_{suffix}"] += 1
                continue
            if seq <= last_seq:
                # Older than the command already held: a duplicate (e.g. an answer to a repeated
                # feedback), or late behind a newer one; either way it changes nothing.
                if seq < expected_seq:
                    self._counts[f"stale_{suffix}"] += 1
                continue
            if seq == expected_seq:
                on_time = True
            else:
                self._counts[f"late_{suffix}"] += 1
                late += 1
            if newest is None or seq > newest.seq:
                newest = command
        missed = not on_time and (last_seq >= 0 or newest is not None)
        if missed:
            self._counts[f"missed_{suffix}"] += 1
        self.cycle_missed[axis] = missed
        self.cycle_late[axis] = late
        if newest is not None:
            self._last_seq[axis] = newest.seq
        return newest
