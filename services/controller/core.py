"""Position controller of motor A: the velocity/position cascade that, with drive and axis, is G(z).

The paper (§4) controls motor A with "a standard velocity/position cascade control scheme" at Ts = 500 µs,
with the integral term of the position control loop disabled (footnote 1). Here, per sample k:

.. math::

    v^{d}_k = K_q\\,(q^{r}_k - q_k) + K_{ff}\\,\\dot q^{r}_k, \\qquad
    i^{d}_k = \\operatorname{sat}_{I_{max}}\\Big(K_v\\,(v^{d}_k - \\hat v_k)
        + \\tfrac{K_v T_s}{T_i}\\sum_{j\\le k} (v^{d}_j - \\hat v_j)\\Big)

with :math:`q_k` the encoder position, :math:`\\hat v_k` the velocity estimated from the encoder counts by a
backward difference and a first-order low-pass filter, :math:`K_q` the position-loop gain [1/s], :math:`K_v`
the velocity-loop gain [A/(m/s)], :math:`T_i` the integral time (integral term off by default) and
:math:`K_{ff}` the velocity feed-forward (0 by default). The sum stops while the output saturates
(conditional integration, no wind-up).

:class:`PositionController` is the pure step object of the service: it pairs feedback ``seq = k`` with
``Setpoint(sample = k)`` (docs/architecture.md, "Sample timing") through :class:`SetpointSelector`, walks the
drive's state machine with :class:`DriveSequencer`, and answers with ``DriveCommand(seq = k)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, NamedTuple

from protocols.frames import DriveCommand, DriveFeedback, DriveState, Setpoint
from services.drive.errors import require, require_finite, require_positive_or_inf
from services.drive.sequencer import DriveSequencer
from services.drive.velocity import VelocityEstimator

__all__ = [
    "CascadeLaw",
    "ControllerConfig",
    "PositionController",
    "SetpointChoice",
    "SetpointSelector",
    "SetpointStatus",
]


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and limits of the position controller (motor A).

    The defaults were tuned on the default emulated bench (``plant_emulator.config``: 3.5 kg, 17 N/A,
    1 kHz current loop) with the default spring-damper load on motor B (k = 500 N/m, c = 100 N·s/m), so
    that the controlled plant set-point → position has a -3 dB bandwidth of about 63 rad/s as in the paper
    (§4) *and* the paper's stability picture holds: RC converges at T = 0.25 and 0.1 s and diverges at
    T = 0.05 s. See :mod:`services.experiments.frequency_response`, ``tests/test_controller_tuning.py`` and
    ``tests/test_experiments.py``.

    Why this tuning. RC acts on the via-point sequence, whose highest harmonic is π/T (62.8 rad/s at
    T = 0.05 s); there the error of a harmonic is multiplied per cycle by about |1 - K_p Re G(jπ/T)|
    (:func:`services.experiments.frequency_response.harmonic_convergence`), so the paper's T = 0.05 s
    divergence needs a phase lag beyond 90° at ω_c ≈ 63 rad/s. A well damped, nearly first-order loop
    (the earlier Kq = 86 1/s, Kv = 10 A·s/m on 1 kg: -57° at 63 rad/s) makes T = 0.05 s converge.
    Here the velocity loop is the slow one: :math:`K_v` = 5 A·s/m gives :math:`K_f K_v` = 85 N·s/m of
    electronic damping (with the load's 100 N·s/m and 5 N·s/m of friction, ~54 rad/s on 3.5 kg), and the
    velocity estimate is filtered at 100 rad/s (a quiet current demand: one 1 µm count at 2 kHz is
    2 mm/s, 10 mA of demand at this Kv); :math:`K_q` = 88 1/s then puts ω_c at ≈ 63 rad/s with a phase of
    ≈ -106° there, no resonant peak (|G| within 1 % of its static value) and a static gain of
    K_f K_v K_q / (K_f K_v K_q + k) = 7.5/(7.5 + 0.5) ≈ 0.94 against the spring (the static error the paper
    leaves to RC, with the integral off). Measured (stepped sines, 32 points 2..400 rad/s):
    ω_c = 63.2 rad/s, per-harmonic factors max λ ≈ 0.25 / 0.55 / 1.18 at T = 0.25 / 0.1 / 0.05 s.
    A 1 cm error asks 7.5 kN/m × 0.01 m = 75 N, well inside the 8 A × 17 N/A = 136 N peak.

    An alternative with the same outcome: 3 kg, :math:`K_q` = 115 1/s, :math:`K_v` = 4 A·s/m, filter at
    2000 rad/s (ω_c = 63.0 rad/s), at the price of a 3-4 % resonant peak near 20 rad/s.

    Parameters
    ----------
    period_ns
        Sample period Ts (paper: 500 µs).
    metres_per_count
        Encoder scale of drive A (1 µm per count: 1e-6), as in ``protocols.EncoderScale``.
    position_gain_1_s
        :math:`K_q`, velocity demand per metre of position error [1/s].
    velocity_gain_a_s_per_m
        :math:`K_v`, current per m/s of velocity error [A·s/m].
    integral_enabled
        Integral term of the velocity PI; off by default (paper, footnote 1).
    integral_time_s
        :math:`T_i` of the PI, used only when ``integral_enabled``.
    velocity_feedforward
        :math:`K_{ff}` in [0, 1]: fraction of the set-point velocity added to the velocity demand (0: off).
    velocity_filter_cutoff_rad_s
        Corner of the first-order filter on the differenced encoder velocity.
    current_limit_ma
        Symmetric limit of the demand current (at most the drive's peak current).
    setpoint_timeout_samples
        Samples without any new set-point after which the trajectory stream counts as lost and the drive
        is quick-stopped (the newest set-point is held until then).
    catch_up_speed_m_s
        When the drive enters operation away from the set-point stream (after a fault the axis coasted
        while the drive was off), the reference starts at the measured position and closes the gap at
        this speed relative to the stream (:class:`CatchUp`), as a drive's move to its initial position
        does, instead of taking the gap as one step (``inf``: one step).
    """

    period_ns: int = 500_000
    metres_per_count: float = 1.0e-6
    position_gain_1_s: float = 88.0  # was 86 (1 kg bench): ω_c ≈ 63 rad/s on 3.5 kg, see above
    velocity_gain_a_s_per_m: float = 5.0  # was 10: less velocity-loop damping (T = 0.05 s diverges)
    integral_enabled: bool = False
    integral_time_s: float = 0.02
    velocity_feedforward: float = 0.0
    velocity_filter_cutoff_rad_s: float = 100.0  # was 2000: quiet demand, phase lag near ω_c
    current_limit_ma: int = 8000
    setpoint_timeout_samples: int = 200
    catch_up_speed_m_s: float = 0.2

    def __post_init__(self) -> None:
        require(type(self.period_ns) is int and self.period_ns > 0, "period_ns", "must be an integer > 0")
        for name in (
            "metres_per_count",
            "position_gain_1_s",
            "velocity_gain_a_s_per_m",
            "integral_time_s",
            "velocity_feedforward",
        ):
            require_finite(getattr(self, name), name)
        require(self.metres_per_count > 0.0, "metres_per_count", "must be > 0")
        require(self.position_gain_1_s >= 0.0, "position_gain_1_s", "must be >= 0")
        require(self.velocity_gain_a_s_per_m > 0.0, "velocity_gain_a_s_per_m", "must be > 0")
        require(self.integral_time_s > 0.0, "integral_time_s", "must be > 0")
        require(type(self.integral_enabled) is bool, "integral_enabled", "must be a bool")
        require(0.0 <= self.velocity_feedforward <= 1.0, "velocity_feedforward", "must be in [0, 1]")
        cutoff = self.velocity_filter_cutoff_rad_s
        require_positive_or_inf(cutoff, "velocity_filter_cutoff_rad_s", "no filter")
        require(
            type(self.current_limit_ma) is int and self.current_limit_ma > 0,
            "current_limit_ma",
            "must be an integer > 0",
        )
        require(
            type(self.setpoint_timeout_samples) is int and self.setpoint_timeout_samples >= 1,
            "setpoint_timeout_samples",
            "must be an integer >= 1",
        )
        require_positive_or_inf(self.catch_up_speed_m_s, "catch_up_speed_m_s", "no catch-up")

    @property
    def period_s(self) -> float:
        """Sample period Ts in seconds."""
        return self.period_ns * 1e-9

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every field (``--check-config`` output, run summaries)."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> ControllerConfig:
        """Copy with fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


class CatchUp:
    """The reference's way back to the set-point stream when the drive (re-)enters operation.

    A drive enabled away from its trajectory (the axis coasted while the drive was off after a fault)
    would get the whole gap as a step of its reference: the position loop answers at the current limit
    and the axis overshoots, out of its stroke at worst (seen: ``POSITION_OUT_OF_STROKE`` 47 samples after
    an acknowledge). Here the reference starts at the measured position and the gap to the stream
    closes at ``speed_m_s`` relative to it; once closed, the reference is the stream itself.

    Parameters
    ----------
    speed_m_s
        Closing speed (``inf``: the gap goes in one step).
    period_s
        Sample period Ts.
    """

    __slots__ = ("_period_s", "_step_m", "_velocity_m_s", "gap_m", "pending")

    def __init__(self, speed_m_s: float, period_s: float) -> None:
        self._period_s = period_s
        self._step_m = speed_m_s * period_s
        self._velocity_m_s = speed_m_s
        self.gap_m = 0.0
        """Reference minus stream now (0: on the stream)."""
        self.pending = True
        """Operation (re-)entered: the gap is taken with the next set-point."""

    def restart(self) -> None:
        """The drive left operation: the next time it operates, the reference starts where the axis is."""
        self.pending = True
        self.gap_m = 0.0

    def start(self, gap_m: float) -> None:
        """Start at ``gap_m`` = measured position minus the stream's set-point."""
        self.pending = False
        self.gap_m = gap_m if math.isfinite(self._step_m) else 0.0

    def advance(self) -> float:
        """Close the gap by one sample; the velocity this adds to the stream's (m/s)."""
        gap, step = self.gap_m, self._step_m
        if gap > step:
            self.gap_m = gap - step
            return -self._velocity_m_s
        if gap < -step:
            self.gap_m = gap + step
            return self._velocity_m_s
        self.gap_m = 0.0
        return -gap / self._period_s


class CascadeLaw:
    """The P position / PI velocity cascade of one axis, on floats in SI units (see the module docstring).

    Parameters
    ----------
    config
        Gains and limits.
    """

    def __init__(self, config: ControllerConfig) -> None:
        self._config = config
        self._kq = config.position_gain_1_s
        self._kv = config.velocity_gain_a_s_per_m
        self._ki = config.velocity_gain_a_s_per_m * config.period_s / config.integral_time_s
        self._kff = config.velocity_feedforward
        self._limit_a = config.current_limit_ma * 1e-3
        self.integral_a = 0.0
        self.saturated = False

    def reset(self) -> None:
        """Forget the integral (the drive was not in operation)."""
        self.integral_a = 0.0
        self.saturated = False

    def update(
        self, reference_m: float, reference_velocity_m_s: float, position_m: float, velocity_m_s: float
    ) -> float:
        """One sample of the cascade: the limited demand current in A.

        Parameters
        ----------
        reference_m, reference_velocity_m_s
            Set-point position :math:`q^r_k` and velocity :math:`\\dot q^r_k`.
        position_m, velocity_m_s
            Measured position :math:`q_k` and estimated velocity :math:`\\hat v_k`.
        """
        velocity_demand = self._kq * (reference_m - position_m) + self._kff * reference_velocity_m_s
        velocity_error = velocity_demand - velocity_m_s
        current = self._kv * velocity_error
        if self._config.integral_enabled:
            candidate = self.integral_a + self._ki * velocity_error
            unclamped = current + candidate
            # Conditional integration: only integrate while the output is inside the limit, or unwinding.
            if abs(unclamped) <= self._limit_a or (candidate * velocity_error < 0.0):
                self.integral_a = candidate
            current += self.integral_a
        self.saturated = abs(current) > self._limit_a
        return max(-self._limit_a, min(self._limit_a, current))


class SetpointStatus(StrEnum):
    """How the set-point used for a sample was found."""

    EXACT = "exact"
    """``Setpoint.sample`` equals the feedback ``seq``."""
    STALE = "stale"
    """No set-point for this sample: the newest one received is used (real-time mode)."""
    WAITING = "waiting"
    """No set-point received yet: the controller holds the position where operation was enabled."""
    MISSING = "missing"
    """No set-point for ``setpoint_timeout_samples`` samples: the trajectory stream is lost."""


class SetpointChoice(NamedTuple):
    """The set-point chosen for one sample and how it was found (``setpoint`` is None unless EXACT/STALE).

    A named tuple, not a frozen dataclass: one is made per answer, and a frozen dataclass's ``__init__``
    (``object.__setattr__`` per field) costs several times a tuple's construction.
    """

    setpoint: Setpoint | None
    status: SetpointStatus


#: A set-point this many samples behind the served one is still a late live one, not a replay.
_LATE_SETPOINT_SAMPLES = 16
# Enum members read once (per sample, DriveState.ERROR costs ~130 ns on Python 3.11; a global ~20 ns).
_ERROR = int(DriveState.ERROR)
_EXACT, _STALE = SetpointStatus.EXACT, SetpointStatus.STALE
_WAITING, _MISSING = SetpointStatus.WAITING, SetpointStatus.MISSING
_CHOICE_WAITING = SetpointChoice(None, _WAITING)
_CHOICE_MISSING = SetpointChoice(None, _MISSING)
_new_tuple = tuple.__new__  # builds a named tuple without its Python-level __new__ frame


class SetpointSelector:
    """Pair feedback ``seq = k`` with ``Setpoint(sample = k)`` (docs/architecture.md, "Sample timing").

    Keeps the set-points received for the samples not yet served, up to ``depth`` of them (the trajectory
    sends them ahead, ``lookahead_samples`` and a batch early). For sample k, the one with ``sample == k``
    is used if it is there (EXACT); otherwise the newest one is held and counted as stale (STALE), until no
    set-point at all has been received during ``timeout_samples`` calls of :meth:`select` (MISSING: the
    trajectory stream is lost).
    Before the first set-point the status is WAITING.

    Parameters
    ----------
    timeout_samples
        Samples without a fresh set-point after which the stream counts as missing.
    depth
        Most set-points kept; one further behind the newest is refused as a replay.
    """

    def __init__(self, timeout_samples: int, depth: int = 1024) -> None:
        require(type(timeout_samples) is int and timeout_samples >= 1, "timeout_samples", "must be >= 1")
        require(type(depth) is int and depth >= 1, "depth", "must be >= 1")
        self._timeout = timeout_samples
        self._by_sample: dict[int, Setpoint] = {}
        self._served = -1  # the last sample select() was called for
        self._newest: Setpoint | None = None
        self._samples_since_receive = 0
        self._samples_since_exact = 0
        self.exact = 0
        """Samples paired with their own set-point."""
        self.stale = 0
        """Samples that had to use an older (or newer) set-point."""
        self.missing = 0
        """Samples for which the stream counted as lost."""
        self.received = 0
        """Set-points offered."""
        self.out_of_order = 0
        """Set-points refused for lying more than 16 samples behind the one served, or ``depth`` or more
        behind the newest (a replay)."""
        self.repeated = 0
        """Set-points refused as a second arrival of a sample already received (a replay)."""
        self._depth = depth
        # The newest sample received per residue modulo ``depth``: every sample received within
        # ``depth`` of the newest is found here, so a repeat is told from a late first arrival.
        self._received_at = [-1] * depth

    def offer(self, setpoint: Setpoint) -> None:
        """Store a received set-point; one far behind the sample served or the newest is counted and
        dropped.

        One trajectory service publishes the set-points in order and ahead of their use, so such a
        set-point can only be a replay (or hopelessly late): keeping it would push live ones out of the
        window, and taking it as a sign of life would hide a dead trajectory stream. So is a second one
        for a sample already received (counted in ``repeated``; the first one stands): a replay that is
        still ahead of the served sample, as set-points sent far ahead are for a while.
        """
        self.received += 1
        sample = setpoint.sample
        newest = self._newest
        if sample < self._served - _LATE_SETPOINT_SAMPLES or (
            newest is not None and sample <= newest.sample - self._depth
        ):
            self.out_of_order += 1
            return
        slot = sample % self._depth
        if self._received_at[slot] == sample:
            self.repeated += 1
            return
        self._received_at[slot] = sample
        self._samples_since_receive = 0
        if sample > self._served:
            held = self._by_sample
            held[sample] = setpoint
            if len(held) > self._depth:
                del held[min(held)]
        # A late one (its sample already served) still tells the trajectory is alive and may be the
        # newest to hold (real time without lookahead).
        if newest is None or sample >= newest.sample:
            self._newest = setpoint

    @property
    def newest_sample(self) -> int | None:
        """Sample of the newest set-point received (``None`` before the first)."""
        return None if self._newest is None else self._newest.sample

    def has(self, sample: int) -> bool:
        """Whether the set-point for ``sample`` has been received (lockstep waits on this)."""
        return sample in self._by_sample

    @property
    def started(self) -> bool:
        """Whether any set-point has been received."""
        return self._newest is not None

    def select(self, seq: int) -> SetpointChoice:
        """Choose the set-point for feedback ``seq`` and count how it was found."""
        # Lost once no set-point came for ``timeout`` samples *and* none was there for its sample that
        # long: set-points sent ahead keep a dead trajectory's path going, then the hold starts.
        waited = min(self._samples_since_receive, self._samples_since_exact)
        self._samples_since_receive += 1
        self._samples_since_exact += 1
        held = self._by_sample
        if seq > self._served:
            # Served samples are past: drop them (one at a time, in order, so this stays O(1) per call).
            for past in range(self._served + 1, min(seq, self._served + 1 + len(held))):
                held.pop(past, None)
            self._served = seq
        sp = held.pop(seq, None)
        if sp is not None:
            self._samples_since_exact = 1  # counted like an arrival just before this select
            self.exact += 1
            return _new_tuple(SetpointChoice, (sp, _EXACT))
        if self._newest is None:
            return _CHOICE_WAITING
        if waited > self._timeout:
            self.missing += 1
            return _CHOICE_MISSING
        self.stale += 1
        return _new_tuple(SetpointChoice, (self._newest, _STALE))


class PositionController:
    """Step object of the position controller (motor A): feedback and set-points in, drive command out.

    Per feedback frame ``k`` (:meth:`step`): estimate the velocity from the counts, walk the drive's state
    machine (:class:`DriveSequencer`), choose the set-point of sample k (:class:`SetpointSelector`) and, when
    the drive is in operation, compute the demand current of the cascade (:class:`CascadeLaw`).

    Before the first set-point arrives the axis holds the position it had when operation was enabled.
    While set-points are late the newest one is held with zero velocity feed-forward; when none has come for
    ``setpoint_timeout_samples`` samples the trajectory stream counts as lost, the drive is quick-stopped
    and stays stopped until :meth:`acknowledge_fault` (which also acknowledges a drive fault).

    Parameters
    ----------
    config
        Gains, limits and timeouts.
    """

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config if config is not None else ControllerConfig()
        self._law = CascadeLaw(self.config)
        self._velocity = VelocityEstimator(
            self.config.period_s, self.config.metres_per_count, self.config.velocity_filter_cutoff_rad_s
        )
        self._m_per_count = self.config.metres_per_count
        self.selector = SetpointSelector(self.config.setpoint_timeout_samples)
        self.sequencer = DriveSequencer()
        self._hold_position_m: float | None = None
        self.catch_up = CatchUp(self.config.catch_up_speed_m_s, self.config.period_s)
        self._trajectory_lost = False
        self._shutdown = False
        self.last_state = int(DriveState.NOT_READY)
        self.last_position_m = 0.0
        self.last_reference_m = 0.0
        self.steps = 0
        self.saturated_samples = 0
        self.faults_seen = 0

    # -- commands from the node / operator ------------------------------------------------------------
    def offer_setpoint(self, setpoint: Setpoint) -> None:
        """Store a set-point received from the trajectory service."""
        self.selector.offer(setpoint)

    def setpoint_passed(self, sample: int) -> bool:
        """Whether the set-point stream is already past ``sample`` (its set-point will not come any more)."""
        newest = self.selector.newest_sample
        return newest is not None and newest > sample

    def has_setpoint(self, sample: int) -> bool:
        """Whether ``Setpoint(sample=sample)`` has been received (the lockstep wait condition)."""
        return self.selector.has(sample)

    def acknowledge_fault(self) -> None:
        """Acknowledge a latched drive fault, or a lost-trajectory stop, and enable the drive again."""
        self.sequencer.acknowledge_fault()
        if self._trajectory_lost and not self._shutdown:
            self._trajectory_lost = False
            self.sequencer.resume()

    def shutdown(self) -> None:
        """Quick-stop the drive from the next sample on (the node calls this on SIGINT/SIGTERM)."""
        self._shutdown = True
        self.sequencer.request_quick_stop()

    # -- state ----------------------------------------------------------------------------------------
    @property
    def trajectory_lost(self) -> bool:
        """Whether the set-point stream timed out and the drive was quick-stopped for it."""
        return self._trajectory_lost

    @property
    def stopped(self) -> bool:
        """After :meth:`shutdown`: whether the drive reports that it no longer operates."""
        return self.sequencer.quick_stop_requested and self.last_state != DriveState.OPERATION_ENABLED

    def counters(self) -> dict[str, int]:
        """Health counters (non-negative ints) for the node's HealthFrame."""
        return {
            "steps": self.steps,
            "setpoints_received": self.selector.received,
            "setpoints_exact": self.selector.exact,
            "setpoints_stale": self.selector.stale,
            "setpoints_missing": self.selector.missing,
            "setpoints_out_of_order": self.selector.out_of_order,
            "setpoints_repeated": self.selector.repeated,
            "trajectory_lost": int(self._trajectory_lost),
            "saturated_samples": self.saturated_samples,
            "faults_seen": self.faults_seen,
            "fault_acknowledges_sent": self.sequencer.acknowledges_sent,
        }

    # -- the step -------------------------------------------------------------------------------------
    def _observe(self, feedback: DriveFeedback) -> tuple[float, SetpointChoice, int, bool]:
        """What every control law does first with feedback k: count it and a new fault, pick its
        set-point (a lost stream requests the quick stop), and the control word.

        Returns the measured position [m], the set-point choice, the control word and whether the drive
        may carry current (operating and no quick stop requested).
        """
        self.steps += 1
        position_m = feedback.position_counts * self._m_per_count
        if feedback.state == _ERROR and self.last_state != _ERROR:
            self.faults_seen += 1
        self.last_state = feedback.state
        self.last_position_m = position_m

        choice = self.selector.select(feedback.seq)
        if choice.status is _MISSING and not self._trajectory_lost:
            self._trajectory_lost = True
            self.sequencer.request_quick_stop()

        control_word = self.sequencer.control_word(feedback.state)
        operating = DriveSequencer.current_allowed(feedback.state) and not self.sequencer.quick_stop_requested
        return position_m, choice, control_word, operating

    def _left_operation(self) -> None:
        """The drive does not operate: the next operation holds, then catches up, from where it begins."""
        self._hold_position_m = None
        self.catch_up.restart()

    def _caught_up(
        self, reference_m: float, reference_velocity: float, position_m: float, choice: SetpointChoice
    ) -> tuple[float, float]:
        """The reference on its way back to the stream after the drive (re-)entered operation (CatchUp)."""
        catch_up = self.catch_up
        if catch_up.pending:
            if choice.setpoint is None:
                return reference_m, reference_velocity  # holding where operation began: no stream yet
            catch_up.start(position_m - reference_m)
        if catch_up.gap_m == 0.0:
            return reference_m, reference_velocity
        extra_velocity = catch_up.advance()
        return reference_m + catch_up.gap_m, reference_velocity + extra_velocity

    def step(self, feedback: DriveFeedback) -> DriveCommand:
        """Answer feedback ``k`` of drive A with ``DriveCommand(seq=k)``.

        Parameters
        ----------
        feedback
            Drive A's feedback of sample k.

        Returns
        -------
        DriveCommand
            Control word and demand current for sample k (zero unless the drive is in operation).
        """
        velocity_m_s = self._velocity.update(feedback.position_counts, feedback.seq)
        position_m, choice, control_word, operating = self._observe(feedback)
        if not operating:
            self._law.reset()
            self._left_operation()
            return DriveCommand(seq=feedback.seq, control_word=control_word, demand_current_ma=0)

        if self._hold_position_m is None:
            self._hold_position_m = position_m
        if choice.setpoint is None:  # WAITING (MISSING has stopped the drive above)
            reference_m, reference_velocity = self._hold_position_m, 0.0
        elif choice.status is _EXACT:
            reference_m, reference_velocity = choice.setpoint.position_m, choice.setpoint.velocity_m_s
        else:  # STALE: hold the newest position, without feed-forward of a velocity no longer current
            reference_m, reference_velocity = choice.setpoint.position_m, 0.0
        catch_up = self.catch_up
        if catch_up.pending or catch_up.gap_m != 0.0:  # else _caught_up changes nothing (most samples)
            reference_m, reference_velocity = self._caught_up(
                reference_m, reference_velocity, position_m, choice
            )
        self.last_reference_m = reference_m
        current_a = self._law.update(reference_m, reference_velocity, position_m, velocity_m_s)
        if self._law.saturated:
            self.saturated_samples += 1
        return DriveCommand(
            seq=feedback.seq, control_word=control_word, demand_current_ma=round(current_a * 1000.0)
        )
