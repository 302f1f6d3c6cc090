"""Disturbance service (motor B): a mechanical load played by the second motor on the common axis.

Paper §4: motor B, "equipped with a force/current controller, is used to generate an external periodic
disturbance that emulates a mechanical load", the spring-damper

.. math::

    F_{dist} = -k\\,q_m(t) - c\\,\\dot q_m(t), \\qquad k = 500\\ \\mathrm{N/m},\\ c = 100\\ \\mathrm{N\\,s/m}.

Every load model here answers one question: the force :math:`F` [N] motor B must apply at sample k, given
drive B's own measured position and velocity. :class:`DisturbanceService` turns it into drive B's demand
current :math:`i = F / K_f` with drive B's force constant, limited to the drive's peak current.

Sign convention: positions and forces are those of drive B's own encoder axis; a positive force pushes the
axis toward +position (so a positive current in drive B moves its encoder count up). The spring-damper
therefore pulls the axis back toward ``rest_position_m`` and opposes its velocity.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from protocols.frames import DriveCommand, DriveFeedback, DriveState
from services.drive.errors import require, require_finite, require_positive_or_inf
from services.drive.sequencer import DriveSequencer
from services.drive.velocity import VelocityEstimator

__all__ = [
    "ConstantForce",
    "DisturbanceConfig",
    "DisturbanceService",
    "LoadModel",
    "PeriodicForce",
    "SpringDamper",
]

_ERROR = int(DriveState.ERROR)  # read once: an enum member costs ~130 ns a read on Python 3.11


@runtime_checkable
class LoadModel(Protocol):
    """A load: the force motor B applies at one sample, from the axis state it measures."""

    def force_n(self, sample: int, position_m: float, velocity_m_s: float) -> float:
        """Force [N] along drive B's +position direction at sample ``sample``."""
        ...


@dataclass(frozen=True)
class SpringDamper:
    """Spring-damper load of the paper (§4): :math:`F = -k (q - q_0) - c\\,\\dot q`.

    Parameters
    ----------
    stiffness_n_per_m
        :math:`k` (paper: 500 N/m).
    damping_n_s_per_m
        :math:`c` (paper: 100 N·s/m).
    rest_position_m
        :math:`q_0`, where the spring is relaxed (the encoder zero by default, as in the paper's formula).
    """

    stiffness_n_per_m: float = 500.0
    damping_n_s_per_m: float = 100.0
    rest_position_m: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            require_finite(getattr(self, f.name), f"spring_damper.{f.name}")
        require(self.stiffness_n_per_m >= 0.0, "spring_damper.stiffness_n_per_m", "must be >= 0")
        require(self.damping_n_s_per_m >= 0.0, "spring_damper.damping_n_s_per_m", "must be >= 0")

    def force_n(self, sample: int, position_m: float, velocity_m_s: float) -> float:
        """:math:`-k (q - q_0) - c\\,\\dot q`."""
        return (
            -self.stiffness_n_per_m * (position_m - self.rest_position_m)
            - self.damping_n_s_per_m * velocity_m_s
        )


@dataclass(frozen=True)
class ConstantForce:
    """A constant force (e.g. gravity on a vertical axis): :math:`F = F_0`.

    Parameters
    ----------
    value_n
        :math:`F_0`, positive toward +position.
    """

    value_n: float = 0.0

    def __post_init__(self) -> None:
        require_finite(self.value_n, "constant_force.value_n")

    def force_n(self, sample: int, position_m: float, velocity_m_s: float) -> float:
        """:math:`F_0`."""
        return self.value_n


@dataclass(frozen=True)
class PeriodicForce:
    """A force locked to the trajectory period: :math:`F_k = F_0 + A \\sin(2\\pi k / N_{per} + \\varphi)`.

    Sample 0 is the first sample of trajectory cycle 0 (docs/architecture.md), so the force repeats
    exactly once per trajectory period :math:`N_{per} = n\\,T/T_s` samples, the disturbance class RC
    rejects (paper §3).

    Parameters
    ----------
    amplitude_n
        :math:`A`.
    period_samples
        :math:`N_{per}`, the trajectory period in samples (see :meth:`for_trajectory`).
    phase_rad
        :math:`\\varphi`.
    offset_n
        :math:`F_0`.
    """

    amplitude_n: float = 10.0
    period_samples: int = 10_000
    phase_rad: float = 0.0
    offset_n: float = 0.0

    def __post_init__(self) -> None:
        for name in ("amplitude_n", "phase_rad", "offset_n"):
            require_finite(getattr(self, name), f"periodic_force.{name}")
        require(
            type(self.period_samples) is int and self.period_samples >= 2,
            "periodic_force.period_samples",
            "must be an integer >= 2",
        )

    @classmethod
    def for_trajectory(
        cls,
        via_points: int,
        knot_span_s: float,
        period_ns: int,
        amplitude_n: float,
        phase_rad: float = 0.0,
        offset_n: float = 0.0,
    ) -> PeriodicForce:
        """The periodic force whose period is the trajectory's :math:`n T` (``via_points`` × knot span).

        Raises
        ------
        ConfigError
            If the knot span is not an integer number of samples (paper §2: N = T/Ts is an integer).
        """
        require(type(via_points) is int and via_points >= 1, "via_points", "must be an integer >= 1")
        require_finite(knot_span_s, "knot_span_s")
        require(type(period_ns) is int and period_ns > 0, "period_ns", "must be an integer > 0")
        samples_per_knot = knot_span_s * 1e9 / period_ns
        require(
            samples_per_knot >= 1 and abs(samples_per_knot - round(samples_per_knot)) < 1e-6,
            "knot_span_s",
            f"must be an integer multiple of the sample period ({period_ns} ns)",
        )
        return cls(
            amplitude_n=amplitude_n,
            period_samples=via_points * round(samples_per_knot),
            phase_rad=phase_rad,
            offset_n=offset_n,
        )

    def force_n(self, sample: int, position_m: float, velocity_m_s: float) -> float:
        """:math:`F_0 + A \\sin(2\\pi (k \\bmod N_{per}) / N_{per} + \\varphi)`."""
        phase = 2.0 * math.pi * (sample % self.period_samples) / self.period_samples
        return self.offset_n + self.amplitude_n * math.sin(phase + self.phase_rad)


@dataclass(frozen=True)
class DisturbanceConfig:
    """Configuration of the disturbance service (motor B).

    Parameters
    ----------
    period_ns
        Sample period Ts.
    metres_per_count
        Drive B's encoder scale (1 µm per count: 1e-6), as in ``protocols.EncoderScale``.
    force_constant_n_per_a
        Drive B's motor force constant :math:`K_f` (bench default: 17 N/A, ``plant_emulator.config``).
    current_limit_ma
        Symmetric limit of the demand current (drive B's peak current, bench default 8000 mA).
    velocity_filter_cutoff_rad_s
        Corner of the first-order filter on the differenced encoder velocity (for the damper term).
    load
        The load model (paper: spring-damper k = 500 N/m, c = 100 N·s/m).
    """

    period_ns: int = 500_000
    metres_per_count: float = 1.0e-6
    force_constant_n_per_a: float = 17.0
    current_limit_ma: int = 8000
    velocity_filter_cutoff_rad_s: float = 2000.0
    load: LoadModel = field(default_factory=SpringDamper)

    def __post_init__(self) -> None:
        require(type(self.period_ns) is int and self.period_ns > 0, "period_ns", "must be an integer > 0")
        require_finite(self.metres_per_count, "metres_per_count")
        require(self.metres_per_count > 0.0, "metres_per_count", "must be > 0")
        require_finite(self.force_constant_n_per_a, "force_constant_n_per_a")
        require(self.force_constant_n_per_a > 0.0, "force_constant_n_per_a", "must be > 0")
        require(
            type(self.current_limit_ma) is int and self.current_limit_ma > 0,
            "current_limit_ma",
            "must be an integer > 0",
        )
        cutoff = self.velocity_filter_cutoff_rad_s
        require_positive_or_inf(cutoff, "velocity_filter_cutoff_rad_s", "no filter")
        require(isinstance(self.load, LoadModel), "load", "must provide force_n(sample, position_m, ...)")

    @property
    def period_s(self) -> float:
        """Sample period Ts in seconds."""
        return self.period_ns * 1e-9

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every field, the load as ``{"model": class name, **parameters}``."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "load"}
        load = self.load
        params = dataclasses.asdict(load) if dataclasses.is_dataclass(load) else {}  # type: ignore[arg-type]
        out["load"] = {"model": type(load).__name__, **params}
        return out


class DisturbanceService:
    """Step object of the disturbance service: drive B's feedback k in, ``DriveCommand(seq=k)`` out.

    Per sample: position from counts, velocity by a filtered backward difference
    (:class:`services.drive.velocity.VelocityEstimator`), force from the load model, current
    :math:`i = \\operatorname{sat}(F/K_f)`; the drive's state machine is walked with
    :class:`DriveSequencer` exactly as the position controller does for drive A.

    Parameters
    ----------
    config
        Load, drive constants and filter.
    """

    def __init__(self, config: DisturbanceConfig | None = None) -> None:
        self.config = config if config is not None else DisturbanceConfig()
        self._velocity = VelocityEstimator(
            self.config.period_s, self.config.metres_per_count, self.config.velocity_filter_cutoff_rad_s
        )
        self._m_per_count = self.config.metres_per_count
        self._a_per_n = 1.0 / self.config.force_constant_n_per_a
        self._limit_a = self.config.current_limit_ma * 1e-3
        self.sequencer = DriveSequencer()
        self.last_state = int(DriveState.NOT_READY)
        self.last_force_n = 0.0
        self.steps = 0
        self.saturated_samples = 0
        self.faults_seen = 0

    def acknowledge_fault(self) -> None:
        """Acknowledge drive B's latched fault and enable it again."""
        self.sequencer.acknowledge_fault()

    def shutdown(self) -> None:
        """Quick-stop drive B from the next sample on."""
        self.sequencer.request_quick_stop()

    @property
    def stopped(self) -> bool:
        """After :meth:`shutdown`: whether drive B reports that it no longer operates."""
        return self.sequencer.quick_stop_requested and self.last_state != DriveState.OPERATION_ENABLED

    def counters(self) -> dict[str, int]:
        """Health counters (non-negative ints) for the node's HealthFrame."""
        return {
            "steps": self.steps,
            "saturated_samples": self.saturated_samples,
            "faults_seen": self.faults_seen,
            "fault_acknowledges_sent": self.sequencer.acknowledges_sent,
        }

    def step(self, feedback: DriveFeedback) -> DriveCommand:
        """Answer drive B's feedback ``k`` with ``DriveCommand(seq=k)``: the load's force as a current."""
        self.steps += 1
        position_m = feedback.position_counts * self._m_per_count
        velocity_m_s = self._velocity.update(feedback.position_counts, feedback.seq)
        if feedback.state == _ERROR and self.last_state != _ERROR:
            self.faults_seen += 1
        self.last_state = feedback.state
        control_word = self.sequencer.control_word(feedback.state)
        if not DriveSequencer.current_allowed(feedback.state) or self.sequencer.quick_stop_requested:
            self.last_force_n = 0.0
            return DriveCommand(seq=feedback.seq, control_word=control_word, demand_current_ma=0)
        force_n = self.config.load.force_n(feedback.seq, position_m, velocity_m_s)
        current_a = force_n * self._a_per_n
        if abs(current_a) > self._limit_a:
            self.saturated_samples += 1
            current_a = math.copysign(self._limit_a, current_a)
        self.last_force_n = current_a * self.config.force_constant_n_per_a
        return DriveCommand(
            seq=feedback.seq, control_word=control_word, demand_current_ma=round(current_a * 1000.0)
        )
