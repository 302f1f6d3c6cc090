"""The RC-trajectory step object: measured position in, set-points and knot/cycle frames out (pure).

Sample timing (docs/architecture.md).  Trajectory sample ``j = seq - origin`` (``origin`` is the first
feedback ``seq`` seen, 0 in a normal run).  On feedback ``seq`` (sample ``j``, measured position ``y_j``):

1. the inter-sample error ``|ideal_j - y_j|`` is accumulated, where ``ideal`` is the generator driven by
   the ideal control points :math:`p^*` with the same start and delay;
2. if ``j = (g + m) N`` the measurement is via-point ``g = c n + i`` and goes to the
   :class:`~services.rc_trajectory.repetitive.RepetitiveUpdater` (eq. (8)), which corrects control point
   ``g - r`` for the next period: a :class:`~protocols.frames.KnotFrame` is returned;
3. if ``j + 1 = ((c + 1) n + m) N`` the period ``c`` (samples ``(c n + m) N .. ((c+1) n + m) N - 1``, from
   its via-point 0 to just before the next one) ends: a :class:`~protocols.frames.CycleFrame`;
4. the generator advances to sample ``j + 1 + L`` (``L = lookahead_samples``, default 0; it pushes
   control point ``i // N`` at the knot start of its step ``i``, after step 2, so an update with
   ``(n - r - m) N = L`` lands just in time): :class:`~protocols.frames.Setpoint` ``sample = seq + 1 + L``.
   The values of the set-points do not depend on L, only how early they are published.

The first call also returns ``Setpoint(sample=seq)`` (sample 0, the start value) and the L samples after
``seq + 1`` before the others.
A repeat of the last feedback ``seq`` gets the same set-points again (no knot/cycle frames): lockstep
re-publishes sample 0 until it is answered.  An older ``seq`` is ignored; one above the expected means
samples were lost: the generator catches up, lost via-points count as zero error (no correction from them).

Divergence: while RC is active, when the per-cycle max via-point error has grown in
``divergence_cycles`` consecutive cycles and exceeds ``divergence_bound_m``, the streamer stops modifying
control points (and by default reverts to :math:`p^*`, the trajectory known to be safe), and every later
CycleFrame says ``stable=False`` with the reason.

The drive (told by the node, :class:`~services.rc_trajectory.fault_gate.DriveFaultGate`): a fault
pauses the update and marks the run unstable until the drive operates again
(:meth:`TrajectoryStreamer.report_fault`); a drive that stops operating without a fault (a quick stop, a
freeze, a disable) holds the update and the run stays stable (:meth:`TrajectoryStreamer.report_hold`).
The axis then does not follow its set-points, so its via-point errors say nothing about the control
points: learning from them would wind the correction up until the divergence check stops RC for good.
Either way the learned control points are kept and the update resumes at the first period whose FIR
window was measured after the drive operated again.

Live changes (:meth:`TrajectoryStreamer.schedule`, the operator's commands): RC on / off (off also takes
the learned correction away: the control points go back to :math:`p^*`, so the error returns to its
no-RC level; on learns again from there), a new gain :math:`K_p`, a reset of the learned control points to
:math:`p^*`, new via-points (the same n). Each takes
effect at the next cycle boundary ``c``: the via-point measurements of cycle ``c`` on (from feedback
sample ``(c n + m) N``) are judged and used by the new rule, and the generator uses the new control
points from control point ``c n + m - 1`` on. A via-point depends on the p + 1 control points around it
(``i - (p-1)/2 .. i + (p-1)/2``), so every via-point of cycle ``c - 1`` is still the old rule's and the
spline moves smoothly to the new one over cycle ``c``'s first ``p - 1`` via-points: no cycle is half old
and half new. After a reset, new via-points or RC off, the updates still due from the measurements of
cycle ``c - 1`` are dropped and the FIR window starts from zero errors (they were made with the old
control points); a reset also ends a divergence stop.

Drive fault: when the node reports one, the update pauses and the learned control points are kept (a
fault, e.g. the command watchdog of a crashed controller, says nothing about them); CycleFrames say
``stable=False`` while it lasts. Once the node reports the drive operating again, the update resumes at
the first period whose FIR window (``2r + 1`` via-points) holds no measurement from before the recovery.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from protocols.frames import CycleFrame, Frame, HealthStatus, KnotFrame, Setpoint
from services.rc_trajectory.bspline import BSplineFilter, as_finite_vector, check_degree, check_positive_int
from services.rc_trajectory.repetitive import (
    CycleStats,
    RepetitiveUpdater,
    StabilityReport,
    check_positive_float,
    stability_from_response,
)

STATE_VERSION = 1


@dataclass
class _Change:
    """A live change waiting for its period boundary, on the generator, ideal and measurement sides."""

    cycle: int
    command: str
    value: Any
    generator_done: bool = False
    ideal_done: bool = False
    measurement_done: bool = False


@dataclass(frozen=True)
class StreamerConfig:
    """Configuration of the RC-trajectory streamer.

    Attributes
    ----------
    via_points_m : tuple of float, shape (n,)
        Via-points :math:`q^*_i` in metres, ``n >= 2``.
    degree : int
        Odd B-spline degree p.
    knot_span_s : float
        Knot span T (a multiple of ``ts_s``).
    ts_s : float
        Sample period Ts.
    gain : float
        RC gain :math:`K_p` (eq. (8)).
    r : int
        FIR half-length (eq. (6)); ``r + m <= n``.
    rc_start_cycle : int or None
        Cycle at which RC switches on (paper: 15); ``None`` for never.
    divergence_bound_m : float
        Via-point error (m) above which a growing error means divergence.
    divergence_cycles : int
        Consecutive cycles of growth required.
    initial_position_m : float or None
        Value the trajectory starts from (the control points before knot 0); ``None`` takes the first
        measured position, so the axis does not jump at start.
    on_divergence : {"revert", "freeze"}
        After divergence, go back to :math:`p^*` (safe) or keep the last control points.
    lookahead_samples : int
        L: the set-point generator runs L samples ahead of the measurements, so feedback ``seq`` is
        answered with ``Setpoint(sample=seq + 1 + L)`` and the set-points can travel in batches ahead of
        their use. The values do not depend on L: an RC update (eq. 8) made at the via-point of sample
        ``(g + m) N`` is needed by the generator at sample ``(g - r + n) N``, so
        ``L <= (n - r - m) N`` is required (0 answers each feedback with the next sample, as in Fig. 1).
    """

    via_points_m: tuple[float, ...]
    degree: int = 3
    knot_span_s: float = 0.25
    ts_s: float = 5e-4
    gain: float = 1.0
    r: int = 4
    rc_start_cycle: int | None = 15
    divergence_bound_m: float = 0.005
    divergence_cycles: int = 3
    initial_position_m: float | None = 0.0
    on_divergence: Literal["revert", "freeze"] = "revert"
    lookahead_samples: int = 0
    samples_per_knot: int = field(init=False)

    def __post_init__(self) -> None:
        via = as_finite_vector(self.via_points_m, "via_points_m", min_length=2)
        object.__setattr__(self, "via_points_m", tuple(via.tolist()))
        check_degree(self.degree, odd=True)
        knot_span = check_positive_float(self.knot_span_s, "knot_span_s")
        ts = check_positive_float(self.ts_s, "ts_s")
        ratio = knot_span / ts
        n_per = round(ratio)
        if n_per < 1 or abs(ratio - n_per) > 1e-9 * ratio:
            raise ValueError(f"knot_span_s / ts_s must be an integer >= 1, got {knot_span} / {ts} = {ratio}")
        object.__setattr__(self, "samples_per_knot", n_per)
        check_positive_float(self.gain, "gain")
        check_positive_int(self.r, "r", minimum=0)
        if self.rc_start_cycle is not None:
            check_positive_int(self.rc_start_cycle, "rc_start_cycle", minimum=0)
        check_positive_float(self.divergence_bound_m, "divergence_bound_m")
        check_positive_int(self.divergence_cycles, "divergence_cycles")
        if self.initial_position_m is not None and not math.isfinite(self.initial_position_m):
            raise ValueError(f"initial_position_m must be finite or None, got {self.initial_position_m!r}")
        if self.on_divergence not in ("revert", "freeze"):
            raise ValueError(f"on_divergence must be 'revert' or 'freeze', got {self.on_divergence!r}")
        # r + m <= n is checked by the updater with its explanation.
        RepetitiveUpdater(via, self.degree, self.r, self.gain, start_cycle=None)
        check_positive_int(self.lookahead_samples, "lookahead_samples", minimum=0)
        if self.lookahead_samples > self.max_lookahead_samples:
            raise ValueError(
                f"lookahead_samples must be <= (n - r - m) N = ({self.n} - {self.r} - {self.knot_delay}) "
                f"* {n_per} = {self.max_lookahead_samples}, got {self.lookahead_samples}: an RC update "
                "would reach the set-point generator after it passed that control point"
            )

    @property
    def n(self) -> int:
        """Via-points per period."""
        return len(self.via_points_m)

    @property
    def knot_delay(self) -> int:
        """m = (p + 1) // 2."""
        return (self.degree + 1) // 2

    @property
    def period_samples(self) -> int:
        """Samples per trajectory period, n N."""
        return self.n * self.samples_per_knot

    @property
    def max_lookahead_samples(self) -> int:
        """Largest ``lookahead_samples`` for which every RC update is in time: (n - r - m) N."""
        return max(0, (self.n - self.r - self.knot_delay) * self.samples_per_knot)


class TrajectoryStreamer:
    """Pure RC-trajectory step object (no clock, no I/O): see the module docstring for the timing.

    Parameters
    ----------
    config : StreamerConfig
        The trajectory and RC parameters.
    frequency_response : tuple of arrays (omega_rad_s, response) or None
        Samples of the controlled plant's :math:`G(e^{j\\omega T_s})`; when given, :attr:`stability` holds
        the eq. (9) prediction.
    """

    def __init__(
        self,
        config: StreamerConfig,
        frequency_response: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    ) -> None:
        self._config = config
        self._n_per = config.samples_per_knot
        self._m = config.knot_delay
        self._n = config.n
        self._updater = RepetitiveUpdater(
            config.via_points_m, config.degree, config.r, config.gain, start_cycle=config.rc_start_cycle
        )
        self._p_star = self._updater.ideal_control_points.tolist()
        self._stability: StabilityReport | None = None
        if frequency_response is not None:
            omega, response = frequency_response
            self._stability = stability_from_response(omega, response, config.knot_span_s, config.gain)
        self._filter = BSplineFilter(config.degree, self._n_per)
        self._ideal = BSplineFilter(config.degree, self._n_per)
        self._lookahead = config.lookahead_samples
        self._knot_span_s = config.knot_span_s
        self._origin: int | None = None
        self._next_seq = 0
        self._generator_step = 0  # next step of _filter: it pushes knot step // N, yields sample step + 1
        self._filter_sample = 0.0
        self._ideal_sample = 0.0
        self._intersample_max = 0.0
        self._unstable_reason = ""
        self._paused_reason = ""
        self._held_reason = ""
        self._growth = 0
        self._last_active_max: float | None = None
        self._last_stats: CycleStats | None = None
        self._last_frames: list[Frame] = []  # the last step's frames: its set-points answer a repeat
        self._counters = {"duplicate_feedback": 0, "lost_feedback": 0, "missed_via_points": 0}
        # The RC schedule the operator wants (rc_start_cycle, then live commands); a fault pause or a
        # divergence stop overrides it in the updater, a recovery or reset restores it.
        self._rc_start: int | None = config.rc_start_cycle
        self._rc_stop: int | None = None
        self._changes: list[_Change] = []

    # --- read-only views ----------------------------------------------------------------------------------

    @property
    def config(self) -> StreamerConfig:
        """The configuration."""
        return self._config

    @property
    def stability(self) -> StabilityReport | None:
        """Eq. (9) prediction from the frequency response given at construction, else ``None``."""
        return self._stability

    @property
    def control_points(self) -> npt.NDArray[np.float64]:
        """Current control points :math:`p^r`, shape (n,)."""
        return self._updater.control_points

    @property
    def ideal_control_points(self) -> npt.NDArray[np.float64]:
        """:math:`p^*`, shape (n,)."""
        return self._updater.ideal_control_points

    @property
    def next_seq(self) -> int | None:
        """The feedback seq expected next (``None`` before the first one)."""
        return None if self._origin is None else self._next_seq

    @property
    def unstable_reason(self) -> str:
        """Why the streamer stopped (divergence) or paused (drive fault) the RC update ("" while stable)."""
        return self._unstable_reason or self._paused_reason

    @property
    def paused_reason(self) -> str:
        """Why a drive fault paused the update ("" otherwise)."""
        return self._paused_reason

    @property
    def held_reason(self) -> str:
        """Why the update is held while the drive does not operate (a quick stop; "" otherwise)."""
        return self._held_reason

    @property
    def status(self) -> HealthStatus:
        """``running`` or ``unstable``."""
        return HealthStatus.UNSTABLE if self.unstable_reason else HealthStatus.RUNNING

    @property
    def counters(self) -> dict[str, int]:
        """Duplicate/lost feedback and missed via-point counts."""
        return dict(self._counters)

    @property
    def cycle_history(self) -> list[CycleStats]:
        """Via-point statistics of every finished cycle."""
        return self._updater.cycle_history

    @property
    def gain(self) -> float:
        """:math:`K_p` in use now."""
        return self._updater.gain

    @property
    def via_points(self) -> npt.NDArray[np.float64]:
        """:math:`q^*` in use now (the measurements' targets), shape (n,)."""
        return self._updater.via_points

    @property
    def rc_schedule(self) -> tuple[int | None, int | None]:
        """(first cycle with RC on, first cycle with it off again) as the operator set them."""
        return self._rc_start, self._rc_stop

    @property
    def pending_changes(self) -> list[tuple[int, str]]:
        """Scheduled live changes not fully applied yet: (cycle, command)."""
        return [(change.cycle, change.command) for change in self._changes]

    # --- live changes -----------------------------------------------------------------------------------

    def _cut_index(self, cycle: int) -> int:
        """First control point a change of ``cycle`` replaces: c n + m - 1. Via-point i depends on control
        points i - (p-1)/2 .. i + (p-1)/2, so every via-point of cycle c - 1 still sees only old ones."""
        return cycle * self._n + self._m - 1

    def next_boundary_cycle(self) -> int:
        """The first cycle whose control points from :meth:`_cut_index` on are not in the generator yet."""
        if self._origin is None or self._generator_step == 0:
            return 0
        last_pushed = (self._generator_step - 1) // self._n_per  # pushes happen at steps 0, N, 2N, ...
        return max(0, (last_pushed - self._m + 1) // self._n + 1)

    def boundary_sample(self, cycle: int) -> int:
        """Feedback seq of cycle ``cycle``'s first via-point, (c n + m) N after the origin: where its
        CycleFrame period begins. Its set-points change from (c n + m - 1) N on, one knot before."""
        return (self._origin or 0) + (cycle * self._n + self._m) * self._n_per

    def schedule(self, command: str, value: Any = None, cycle: int | None = None) -> int:
        """Schedule a live change for the next period boundary (or the later ``cycle``); returns its cycle.

        ``command``: ``"rc"`` (``value`` True / False), ``"gain"`` (:math:`K_p` > 0), ``"reset"`` (learned
        control points back to :math:`p^*`), ``"via_points"`` (n new via-points). Raises ``ValueError``
        naming what is wrong (also a ``cycle`` whose set-points are already generated); nothing changes.
        """
        earliest = self.next_boundary_cycle()
        if cycle is not None:
            cycle = check_positive_int(cycle, "cycle", minimum=0)
            if cycle < earliest:
                raise ValueError(
                    f"cycle {cycle}: its set-points are already out; the earliest cycle now is {earliest}"
                )
        if command == "rc":
            if not isinstance(value, bool):
                raise ValueError(f"rc: expected True or False, got {value!r}")
            if value and self._unstable_reason:
                raise ValueError(f"RC stopped ({self._unstable_reason}); send reset first")
        elif command == "gain":
            value = check_positive_float(value, "gain")
        elif command == "via_points":
            via = as_finite_vector(value, "via_points_m", min_length=2)
            if via.size != self._n:
                raise ValueError(f"via_points_m: expected n = {self._n} via-points, got {via.size}")
            value = (tuple(via.tolist()), self._updater.ideal_for(via).tolist())
        elif command == "reset":
            value = None
        else:
            raise ValueError(f"unknown change {command!r} (rc, gain, reset, via_points)")
        cycle = earliest if cycle is None else cycle
        self._changes.append(_Change(cycle, command, value))
        self._changes.sort(key=lambda change: change.cycle)  # stable: same-cycle changes keep their order
        if self._origin is None:  # before the first sample: everything takes effect at once
            self._apply_generator_side(0)
            self._apply_ideal_side(0)
            self._apply_measurement_side(0)
        return cycle

    def _apply_generator_side(self, index: int) -> None:
        """Control point ``index`` is about to be pushed: changes of its period replace the control points."""
        for change in self._changes:
            if change.generator_done or index < self._cut_index(change.cycle):
                continue
            change.generator_done = True
            if change.command == "reset" or (change.command == "rc" and not change.value):
                self._updater.revert_to_ideal()
            elif change.command == "via_points":
                self._updater.set_control_points(change.value[1])
            else:
                continue
            self._updater.hold_updates_before(change.cycle * self._n)
        self._forget_done()

    def _apply_ideal_side(self, index: int) -> None:
        for change in self._changes:
            if change.ideal_done or index < self._cut_index(change.cycle):
                continue
            change.ideal_done = True
            if change.command == "via_points":
                self._p_star = list(change.value[1])
        self._forget_done()

    def _apply_measurement_side(self, measurement: int) -> None:
        """Via-point ``measurement`` is about to be fed: changes of its cycle take the measurement side."""
        for change in self._changes:
            if change.measurement_done or measurement < change.cycle * self._n:
                continue
            change.measurement_done = True
            cycle = change.cycle
            if change.command == "rc":
                if change.value:
                    self._rc_start, self._rc_stop = cycle, None
                else:
                    self._rc_stop = cycle if self._rc_start is not None else None
                    self._updater.forget_errors()
                self._restore_schedule()
            elif change.command == "gain":
                self._updater.set_gain(change.value)
            elif change.command == "via_points":
                self._updater.set_via_points(change.value[0])
                self._updater.forget_errors()
                self._config = dataclasses.replace(self._config, via_points_m=change.value[0])
            elif change.command == "reset":
                self._updater.forget_errors()
                self._unstable_reason = ""
                self._growth = 0
                self._last_active_max = None
                self._restore_schedule()
        self._forget_done()

    def _restore_schedule(self) -> None:
        """Give the updater the operator's schedule, unless a fault pause, hold or divergence stop is on."""
        if self.unstable_reason or self._held_reason:
            return
        start, stop = self._rc_start, self._rc_stop
        if start is not None and stop is not None and stop < start:
            stop = start
        self._updater.set_schedule(start, stop)

    def _forget_done(self) -> None:
        if any(c.generator_done and c.ideal_done and c.measurement_done for c in self._changes):
            self._changes = [
                c for c in self._changes if not (c.generator_done and c.ideal_done and c.measurement_done)
            ]

    # --- the step ---------------------------------------------------------------------------------------

    def report_fault(self, reason: str) -> None:
        """The drive faulted (told by the node): pause the update, keep the control points; unstable."""
        if self.unstable_reason:
            return
        self._paused_reason = f"drive fault: {reason}" if reason else "drive fault"
        self._held_reason = ""  # the fault's pause holds from now on, and its recovery ends it
        self._updater.switch_off(self._updater.measurements // self._n)

    def report_recovered(self) -> None:
        """The drive operates again after a reported fault: resume the update (see the module docstring).

        Updates restart at the first period ``c`` whose FIR window, the ``2r + 1`` via-points before
        each of its updates, was measured after now; never before ``rc_start_cycle``.
        """
        if not self._paused_reason:
            return
        self._paused_reason = ""
        self._resume_schedule()

    def report_hold(self, reason: str) -> None:
        """The drive stopped operating without a fault (a quick stop): hold the update, keep the control
        points; the run stays stable (see the module docstring). No-op while paused, stopped or held."""
        if self.unstable_reason or self._held_reason:
            return
        self._held_reason = reason or "drive not operating"
        self._updater.switch_off(self._updater.measurements // self._n)

    def report_released(self) -> None:
        """The drive operates again after a hold: resume the update as :meth:`report_recovered` does."""
        if not self._held_reason:
            return
        self._held_reason = ""
        if self._paused_reason:
            return  # a fault came meanwhile: its recovery resumes
        self._resume_schedule()

    def _resume_schedule(self) -> None:
        """The operator's schedule again, from the first period with a clean FIR window."""
        if self._unstable_reason:
            return  # diverged meanwhile: that stop is final
        start, stop = self._rc_start, self._rc_stop
        if start is None:
            self._updater.set_schedule(None)
            return
        cycle, knot = divmod(self._updater.measurements, self._n)
        resume = cycle + 1 if self._n - knot >= 2 * self._config.r + 1 else cycle + 2
        first = max(start, resume)
        self._updater.set_schedule(first, None if stop is None else max(stop, first))

    def step(self, feedback_position_m: float, seq: int) -> list[Frame]:
        """Handle drive feedback ``seq`` with its measured position; return the frames to publish."""
        if type(seq) is not int or seq < 0:  # the common case without the general check's isinstance()
            seq = check_positive_int(seq, "seq", minimum=0)
        measured = float(feedback_position_m)
        if not math.isfinite(measured):
            raise ValueError(f"feedback_position_m must be finite, got {feedback_position_m!r}")
        frames: list[Frame] = []
        if self._origin is None:
            self._start(seq, measured)
            frames.append(self._setpoint(0, self._filter_sample))
        elif seq < self._next_seq:
            self._counters["duplicate_feedback"] += 1
            # A repeat of the last feedback (lockstep re-publishes sample 0 until answered) gets the same
            # set-points again, in case the first answer reached nobody; older ones get nothing.
            if seq != self._next_seq - 1:
                return []
            return [f for f in self._last_frames if type(f) is Setpoint]
        for lost in range(self._next_seq, seq):
            self._counters["lost_feedback"] += 1
            self._sample(lost, None, frames, seq)
        self._sample(seq, measured, frames, seq)
        self._last_frames = frames  # filtered only on a repeat, which is rare
        return list(frames)

    def step_many(self, seqs: Sequence[int], positions_m: Sequence[float]) -> list[Frame]:
        """:meth:`step` on each feedback in turn (``seqs[i]`` measured at ``positions_m[i]``): their frames.

        ``seqs`` and ``positions_m`` are lists of Python ints and floats (a numpy column's ``tolist()``).

        The same frames and state as the single steps (tested). A run of consecutive samples that holds
        no via-point, no period end and no knot start on either generator goes a piece of a knot at a
        time: the samples are list slices of the knot's evaluated block (:meth:`BSplineFilter.take`).
        """
        count = len(seqs)
        if len(positions_m) != count:
            raise ValueError(f"seqs and positions_m differ in length: {count} and {len(positions_m)}")
        frames: list[Frame] = []
        i = 0
        while i < count:
            run = self._steady_run(seqs, positions_m, i)
            if run:
                self._steady(seqs[i], positions_m[i : i + run], frames)
                i += run
            else:
                frames += self.step(positions_m[i], seqs[i])
                i += 1
        return frames

    def _steady_run(self, seqs: Sequence[int], positions_m: Sequence[float], start: int) -> int:
        """How many feedbacks from ``start`` on :meth:`_steady` may take (0: the next one goes alone)."""
        seq = seqs[start]
        origin = self._origin
        if origin is None or self._next_seq != seq or type(seq) is not int:
            return 0
        j = seq - origin
        n_per, period = self._n_per, self._n * self._n_per
        offset = j - self._m * n_per
        if offset < 0 or self._generator_step != j + self._lookahead:
            return 0  # start-up, or the generator not one step per sample (caught up, resumed)
        offset_in_knot = offset % n_per
        if offset_in_knot == 0:
            return 0  # a via-point
        first_setpoint = j + 1 + self._lookahead
        first_period = self._m * n_per  # the set-points' cycle_of() changes at first_period + c * period
        next_cycle_change = first_period + (max(first_setpoint - first_period, 0) // period + 1) * period
        run = min(
            len(seqs) - start,
            n_per - offset_in_knot,  # up to the next via-point
            period - 1 - offset % period,  # up to the period's end
            self._ideal.block_remaining,
            self._filter.block_remaining,
            next_cycle_change - first_setpoint,  # the set-points' cycle is one per run
        )
        if run <= 0:
            return 0
        if seqs[start : start + run] != list(range(seq, seq + run)):
            return 0  # a gap or a repeat: the next feedback goes alone
        try:
            if not math.isfinite(sum(positions_m[start : start + run])):  # finite sum: all values finite
                return 0
        except TypeError:
            return 0  # not numbers: step() names the bad one
        return run

    def _steady(self, seq: int, measured: Sequence[float], frames: list[Frame]) -> None:
        """:meth:`_sample` for the feedbacks ``seq ..`` of a run :meth:`_steady_run` allowed."""
        assert self._origin is not None
        run = len(measured)
        ideal = self._ideal.take(run)  # the ideal samples after each measured one
        before = [self._ideal_sample, *ideal[:-1]]  # ... and the one each is compared with
        self._intersample_max = max(self._intersample_max, *map(abs, map(operator.sub, before, measured)))
        self._ideal_sample = ideal[-1]
        values, slopes = self._filter.take_with_slopes(run)
        self._filter_sample = values[-1]
        first = self._generator_step + 1  # the trajectory sample of the run's first set-point
        self._generator_step += run
        self._next_seq = seq + run
        cycle = self._cycle_of(first)
        active = self._rc_active(cycle)
        span = self._knot_span_s
        sample = self._origin + first
        setpoints = [
            Setpoint(sample + t, value, slope / span, cycle, active)
            for t, (value, slope) in enumerate(zip(values, slopes, strict=True))
        ]
        frames += setpoints
        self._last_frames = setpoints[-1:]

    def _start(self, seq: int, measured: float) -> None:
        start = self._config.initial_position_m
        initial = measured if start is None else float(start)
        self._origin = seq
        self._next_seq = seq
        self._filter.reset(initial)
        self._ideal.reset(initial)
        self._filter_sample = self._filter.step()
        self._ideal_sample = self._ideal.step()
        self._generator_step = 0

    def _cycle_of(self, j: int) -> int:
        return max(0, (j - self._m * self._n_per) // (self._n * self._n_per))

    def _rc_active(self, cycle: int) -> bool:
        return not self.unstable_reason and self._updater.is_active(cycle)

    def _setpoint(self, j: int, value: float) -> Setpoint:
        assert self._origin is not None
        cycle = self._cycle_of(j)
        return Setpoint(
            self._origin + j,
            value,
            self._filter.derivative_per_knot() / self._knot_span_s,
            cycle,
            self._rc_active(cycle),
        )

    def _sample(self, seq: int, measured: float | None, frames: list[Frame], answering: int) -> None:
        """Measurement ``seq`` (None: lost); the generator then runs to ``seq + 1 + L``. Set-points of
        samples from ``answering`` (the feedback being answered) on are published, older ones are past."""
        assert self._origin is not None
        j = seq - self._origin
        n_per, m, n = self._n_per, self._m, self._n
        offset = j - m * n_per
        if measured is not None and offset >= 0:
            self._intersample_max = max(self._intersample_max, abs(self._ideal_sample - measured))
        if offset >= 0 and offset % n_per == 0:
            frames.append(self._via_point(seq, measured))
        if offset >= 0 and (offset + 1) % (n * n_per) == 0:
            frames.append(self._cycle_frame((offset + 1) // (n * n_per) - 1))
        if self._ideal.needs_control_point:
            if self._changes:
                self._apply_ideal_side(j // n_per)
            self._ideal.push(self._p_star[(j // n_per) % n])
        self._ideal_sample = self._ideal.step()
        self._next_seq = seq + 1
        # After the via-point above: an update with (n - r - m) N = L reaches the generator just in time.
        first_published = answering - self._origin
        while self._generator_step <= j + self._lookahead:
            step = self._generator_step
            if self._filter.needs_control_point:
                if self._changes:
                    self._apply_generator_side(step // n_per)
                self._filter.push(self._updater.control_point(step // n_per))
            self._filter_sample = self._filter.step()
            self._generator_step = step + 1
            if step + 1 >= first_published:
                frames.append(self._setpoint(step + 1, self._filter_sample))

    def _via_point(self, seq: int, measured: float | None) -> KnotFrame:
        if measured is None:
            self._counters["missed_via_points"] += 1
            # A lost measurement must not drive a correction: feed the target (zero error).
            measured = self._config.via_points_m[self._updater.measurements % self._n]
        if self._changes:
            self._apply_measurement_side(self._updater.measurements)
        update = self._updater.feed(measured)
        if update.cycle_stats is not None:
            self._last_stats = update.cycle_stats
            self._check_divergence(update.cycle_stats)
        return KnotFrame(
            cycle=update.cycle,
            knot=update.knot,
            sample=seq,
            target_m=update.target_m,
            measured_m=update.measured_m,
            error_m=update.error_m,
            updated_index=update.updated_index,
            control_point_before_m=update.control_point_before_m,
            control_point_after_m=update.control_point_after_m,
            rc_active=update.rc_active,
        )

    def _check_divergence(self, stats: CycleStats) -> None:
        if self._unstable_reason or not stats.rc_active:
            self._growth = 0
            self._last_active_max = None
            return
        last = self._last_active_max
        self._growth = self._growth + 1 if last is not None and stats.via_error_max_m > last else 0
        self._last_active_max = stats.via_error_max_m
        bound = self._config.divergence_bound_m
        if self._growth >= self._config.divergence_cycles and stats.via_error_max_m > bound:
            self._go_unstable(
                f"via-point error grew over {self._growth} consecutive cycles to "
                f"{stats.via_error_max_m:.6g} m > divergence bound {bound:.6g} m (cycle {stats.cycle})"
            )

    def _go_unstable(self, reason: str) -> None:
        if self._unstable_reason:
            return
        self._unstable_reason = reason
        self._updater.switch_off(self._updater.measurements // self._n)
        if self._config.on_divergence == "revert":
            self._updater.revert_to_ideal()

    def _cycle_frame(self, cycle: int) -> CycleFrame:
        stats = self._last_stats if self._last_stats and self._last_stats.cycle == cycle else None
        frame = CycleFrame(
            cycle=cycle,
            via_error_max_m=stats.via_error_max_m if stats else 0.0,
            via_error_rms_m=stats.via_error_rms_m if stats else 0.0,
            intersample_error_max_m=self._intersample_max,
            rc_active=stats.rc_active if stats else False,
            stable=not self.unstable_reason,
            reason=self.unstable_reason,
        )
        self._intersample_max = 0.0
        return frame

    # --- save / restore ---------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything a restarted service needs to resume (JSON-serialisable plain values)."""
        cfg = self._config
        return {
            "version": STATE_VERSION,
            "config": {
                "via_points_m": list(cfg.via_points_m),
                "degree": cfg.degree,
                "samples_per_knot": cfg.samples_per_knot,
                "r": cfg.r,
            },
            "origin": self._origin,
            "next_seq": self._next_seq,
            "lookahead_samples": self._lookahead,
            "generator_step": self._generator_step,
            "filter": self._filter.state_dict(),
            "ideal": self._ideal.state_dict(),
            "filter_sample": self._filter_sample,
            "ideal_sample": self._ideal_sample,
            "updater": self._updater.state_dict(),
            "intersample_max_m": self._intersample_max,
            "unstable_reason": self._unstable_reason,
            "paused_reason": self._paused_reason,
            "held_reason": self._held_reason,
            "growth": self._growth,
            "last_active_max_m": self._last_active_max,
            "last_stats": None if self._last_stats is None else dataclasses.asdict(self._last_stats),
            "counters": dict(self._counters),
        }

    def restore_control_points(self, state: dict[str, Any]) -> None:
        """Take only the learned control points of a saved state (the timing starts afresh).

        For a restart where the sample numbering did not continue (the drive or emulator restarted too).
        """
        self._check_saved_config(state)
        self._updater.set_control_points(state["updater"]["control_points_m"])

    def _check_saved_config(self, state: dict[str, Any]) -> None:
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"state version {state.get('version')!r} is not {STATE_VERSION}")
        cfg = self._config
        expected = {
            "via_points_m": list(cfg.via_points_m),
            "degree": cfg.degree,
            "samples_per_knot": cfg.samples_per_knot,
            "r": cfg.r,
        }
        for key, value in expected.items():
            if state["config"].get(key) != value:
                raise ValueError(f"saved state has a different {key}; it cannot resume this trajectory")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume from :meth:`state_dict` output saved with the same via-points, degree, N, r and L."""
        self._check_saved_config(state)
        saved_lookahead = int(state.get("lookahead_samples", 0))
        if saved_lookahead != self._lookahead:
            raise ValueError(
                f"saved state has lookahead_samples {saved_lookahead}, not {self._lookahead}; "
                "it cannot resume this trajectory (take its control points only)"
            )
        self._updater.load_state_dict(state["updater"])
        self._filter.load_state_dict(state["filter"])
        self._ideal.load_state_dict(state["ideal"])
        self._origin = state["origin"]
        self._next_seq = int(state["next_seq"])
        self._generator_step = int(state.get("generator_step", self._next_seq - (self._origin or 0)))
        self._filter_sample = float(state["filter_sample"])
        self._ideal_sample = float(state["ideal_sample"])
        self._intersample_max = float(state["intersample_max_m"])
        self._unstable_reason = str(state["unstable_reason"])
        self._paused_reason = str(state.get("paused_reason", ""))
        self._held_reason = str(state.get("held_reason", ""))
        self._growth = int(state["growth"])
        last = state["last_active_max_m"]
        self._last_active_max = None if last is None else float(last)
        self._counters = {key: int(value) for key, value in state["counters"].items()}
        stats = state["last_stats"]
        self._last_stats = None if stats is None else CycleStats(**stats)
        if self.unstable_reason or self._held_reason:
            self._updater.switch_off(self._updater.measurements // self._n)


def default_via_points(n: int = 20, stroke_m: tuple[float, float] = (0.0, 0.1)) -> tuple[float, ...]:
    """A built-in cyclic profile of ``n`` via-points inside the stroke (10 %..90 % of it).

    Two harmonics, so the path has a fast and a slow part and visits both ends of the stroke.
    """
    n = check_positive_int(n, "n", minimum=2)
    low, high = float(stroke_m[0]), float(stroke_m[1])
    if not (math.isfinite(low) and math.isfinite(high) and high > low):
        raise ValueError(f"stroke_m must be a finite (low, high) with high > low, got {stroke_m!r}")
    phase = 2 * math.pi * np.arange(n) / n
    shape = 0.7 * np.sin(phase) + 0.3 * np.sin(2 * phase + 0.6)
    shape = (shape - shape.min()) / (shape.max() - shape.min())
    return tuple((low + (0.1 + 0.8 * shape) * (high - low)).tolist())


def via_points_tuple(values: Sequence[float] | npt.ArrayLike) -> tuple[float, ...]:
    """Finite 1-D via-points as a tuple of floats (raises ``ValueError`` naming ``via_points_m``)."""
    return tuple(as_finite_vector(values, "via_points_m", min_length=2).tolist())
