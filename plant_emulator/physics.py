"""Rigid-axis mechanics, drive current loops and encoder of the emulated bench (pure, deterministic).

One moving mass m carries both sliders (paper Fig. 7); both motors push on it:

.. math:: m \\ddot q = K_A i_A(t) + K_B i_B(t) - b \\dot q - F_c \\operatorname{sign}(\\dot q)

with end stops at the stroke limits. Each drive's current loop is first order with bandwidth ω_c,
tracking a demand held constant over a sample (zero-order hold) and saturated at the peak current:

.. math:: i(t) = d + (i_0 - d) e^{-\\omega_c t}, \\quad |d| \\le i_{peak}

Both are solved exactly on each sub-step (the mechanics are linear once the direction of the dry friction
is fixed): the only approximation is that the friction direction is re-decided per sub-step, so a stop
or reversal is resolved to one sub-step (stick when the motor force cannot overcome F_c). End stops are
perfectly plastic: the position is clamped and the velocity into the stop is removed, so an impact only
ever loses kinetic energy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from protocols.units import EncoderScale

from .config import AxisConfig, DriveConfig, EncoderConfig, MotorConfig


@dataclass(frozen=True)
class AxisState:
    """Physical state of the axis at a sample instant.

    Parameters
    ----------
    position_m, velocity_m_s
        Position and velocity of the rigid moving part.
    current_drive_a_amp, current_drive_b_amp
        Actual phase current of drive A / drive B in amperes.
    """

    position_m: float
    velocity_m_s: float
    current_drive_a_amp: float
    current_drive_b_amp: float


class CurrentLoop:
    """First-order closed current loop of one drive, saturated at the peak current.

    Parameters
    ----------
    config
        The drive's configuration (bandwidth, peak current).
    """

    def __init__(self, config: DriveConfig) -> None:
        self.omega_rad_s = 2.0 * math.pi * config.current_loop_bandwidth_hz
        self.peak_current_amp = config.peak_current_ma * 1e-3

    def saturate(self, demand_amp: float) -> float:
        """Demand clipped to ±peak current: what the loop actually tracks."""
        return min(max(demand_amp, -self.peak_current_amp), self.peak_current_amp)

    def current_at(self, start_amp: float, demand_amp: float, elapsed_s: float) -> float:
        """Closed-form response :math:`d + (i_0 - d) e^{-\\omega_c t}` to a held, saturated demand."""
        return demand_amp + (start_amp - demand_amp) * math.exp(-self.omega_rad_s * elapsed_s)


class Encoder:
    """Incremental encoder: position quantised to integer counts, optional seeded Gaussian noise.

    .. math:: c_k = \\operatorname{round}(q(kT_s) / s + n_k), \\quad n_k \\sim \\mathcal{N}(0, \\sigma^2)

    Parameters
    ----------
    config
        Scale (metres per count) and noise (σ in counts, seed).
    """

    def __init__(self, config: EncoderConfig) -> None:
        self.scale = EncoderScale(config.metres_per_count)
        self.noise_std_counts = config.noise_std_counts
        self._rng = np.random.default_rng(config.noise_seed)

    def read(self, position_m: float) -> int:
        """Encoder counts of ``position_m`` (nearest count, after adding noise if configured)."""
        if self.noise_std_counts > 0.0:
            noise_m = float(self._rng.normal(0.0, self.noise_std_counts)) * self.scale.metres_per_count
            position_m += noise_m
        return self.scale.to_counts(position_m)

    def reader(self) -> Callable[[float], int]:
        """The function :meth:`read` amounts to: the scale's ``to_counts`` itself without noise (the
        emulator reads both encoders every sample; this saves it a call each)."""
        return self.read if self.noise_std_counts > 0.0 else self.scale.to_counts


class RigidAxis:
    """Two motors rigidly coupled on one moving mass, with their drives' current loops.

    Parameters
    ----------
    axis
        Mass, friction, end stops, initial state.
    motor_a, motor_b
        Force constants of the two motors.
    drive_a, drive_b
        Current-loop bandwidth and peak current of each drive.
    substeps
        Sub-steps per call of :meth:`step` (resolution of friction reversals and end-stop impacts);
        an interval the mass slides through one way is one exact step (see ``_advance_whole``).
    """

    def __init__(
        self,
        axis: AxisConfig,
        motor_a: MotorConfig,
        motor_b: MotorConfig,
        drive_a: DriveConfig,
        drive_b: DriveConfig,
        substeps: int,
    ) -> None:
        if substeps < 1:
            raise ValueError(f"substeps: must be >= 1, got {substeps}")
        self._axis = axis
        self._k_a = motor_a.force_constant_n_per_a
        self._k_b = motor_b.force_constant_n_per_a
        self.loop_a = CurrentLoop(drive_a)
        self.loop_b = CurrentLoop(drive_b)
        self.substeps = substeps
        self._x = axis.initial_position_m
        self._v = axis.initial_velocity_m_s
        self._i_a = 0.0
        self._i_b = 0.0
        self._cache: dict[float, _SubstepCoefficients] = {}
        self._peak_a = self.loop_a.peak_current_amp
        self._peak_b = self.loop_b.peak_current_amp
        # _advance_whole's two coefficient sets for the last interval (the emulator's is always Ts).
        self._whole_for: float | None = None
        self._whole_pair: tuple[_SubstepCoefficients, _SubstepCoefficients] | None = None

    @property
    def state(self) -> AxisState:
        """Current state (position, velocity, both actual currents)."""
        return AxisState(self._x, self._v, self._i_a, self._i_b)

    def step(
        self,
        demand_a_amp: float,
        demand_b_amp: float,
        duration_s: float,
        *,
        powered_a: bool = True,
        powered_b: bool = True,
    ) -> AxisState:
        """Advance the axis by ``duration_s`` with both current demands held (zero-order hold).

        Parameters
        ----------
        demand_a_amp, demand_b_amp
            Current demands of drive A and B in amperes (saturated at each drive's peak current).
        duration_s
            Time to advance (one sample period Ts for the emulator).
        powered_a, powered_b
            Whether each drive's power stage is on. An unpowered drive carries no current at all (the
            bridge is off), whatever its demand.

        Returns
        -------
        AxisState
            The state at the end of the interval.
        """
        self.advance(demand_a_amp, demand_b_amp, duration_s, powered_a, powered_b)
        return self.state

    def advance(
        self, demand_a_amp: float, demand_b_amp: float, duration_s: float, powered_a: bool, powered_b: bool
    ) -> None:
        """:meth:`step` without building the returned state (the emulator's per-sample call)."""
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise ValueError(f"duration_s: must be finite and > 0, got {duration_s!r}")
        # An unpowered drive's bridge is off: no demand, and its current is gone at once.
        # CurrentLoop.saturate inlined (same min/max, so a NaN passes as it would): two calls a sample.
        if powered_a:
            peak = self._peak_a
            d_a = min(max(demand_a_amp, -peak), peak)
        else:
            d_a = self._i_a = 0.0
        if powered_b:
            peak = self._peak_b
            d_b = min(max(demand_b_amp, -peak), peak)
        else:
            d_b = self._i_b = 0.0
        if self.substeps > 1 and self._advance_whole(d_a, d_b, duration_s):
            return
        h = duration_s / self.substeps
        self._advance(d_a, d_b, self._coefficients(h), self.substeps)

    def position_and_currents(self) -> tuple[float, float, float]:
        """Position (m) and the actual currents of drive A and B (A): what the encoders and drives see."""
        return self._x, self._i_a, self._i_b

    def _advance_whole(self, d_a: float, d_b: float, duration_s: float) -> bool:
        """One exact step over the whole interval, taken only where sub-steps cannot change the result.

        A sub-step is exact for a fixed friction direction, so while the mass slides one way through
        the interval (velocity of the same sign at its start, middle and end) and stays off the end
        stops, ``substeps`` sub-steps compute the same solution as this single step, up to rounding. It
        is the common case and costs 2 evaluations instead of ``substeps``; otherwise (at rest, a
        reversal, a stop) nothing is changed and the caller sub-steps. Returns whether it advanced.
        """
        v0 = self._v
        if v0 == 0.0:
            return False
        direction = 1.0 if v0 > 0.0 else -1.0
        axis = self._axis
        m = axis.moving_mass_kg
        x0, i_a0, i_b0 = self._x, self._i_a, self._i_b
        k_a, k_b = self._k_a, self._k_b
        accel_const = (k_a * d_a + k_b * d_b - axis.coulomb_friction_n * direction) / m
        accel_a = k_a * (i_a0 - d_a) / m
        accel_b = k_b * (i_b0 - d_b) / m
        if duration_s == self._whole_for and self._whole_pair is not None:
            half, c = self._whole_pair
        else:
            half, c = self._coefficients(0.5 * duration_s), self._coefficients(duration_s)
            self._whole_for, self._whole_pair = duration_s, (half, c)
        v_mid = v0 * half.decay_v + accel_const * half.v_from_const + accel_a * half.v_from_a
        if (v_mid + accel_b * half.v_from_b) * direction <= 0.0:
            return False
        v1 = v0 * c.decay_v + accel_const * c.v_from_const + accel_a * c.v_from_a + accel_b * c.v_from_b
        x1 = (
            x0
            + v0 * c.v_from_const
            + accel_const * c.x_from_const
            + accel_a * c.x_from_a
            + accel_b * c.x_from_b
        )
        if v1 * direction <= 0.0 or not axis.stroke_min_m < x1 < axis.stroke_max_m:
            return False
        self._x, self._v = x1, v1
        self._i_a = d_a + (i_a0 - d_a) * c.decay_a
        self._i_b = d_b + (i_b0 - d_b) * c.decay_b
        return True

    def _coefficients(self, h: float) -> _SubstepCoefficients:
        cached = self._cache.get(h)
        if cached is None:
            beta = self._axis.viscous_friction_n_s_per_m / self._axis.moving_mass_kg
            a_a, a_b = self.loop_a.omega_rad_s, self.loop_b.omega_rad_s
            cached = _SubstepCoefficients(
                decay_v=math.exp(-beta * h),
                v_from_const=_phi1(beta, h),
                x_from_const=_phi2(beta, h),
                decay_a=math.exp(-a_a * h),
                decay_b=math.exp(-a_b * h),
                half_decay_a=math.exp(-0.5 * a_a * h),
                half_decay_b=math.exp(-0.5 * a_b * h),
                v_from_a=_psi1(a_a, beta, h),
                v_from_b=_psi1(a_b, beta, h),
                x_from_a=_psi2(a_a, beta, h),
                x_from_b=_psi2(a_b, beta, h),
            )
            self._cache[h] = cached
        return cached

    def _advance(self, d_a: float, d_b: float, c: _SubstepCoefficients, count: int) -> None:
        # ``count`` sub-steps, each the exact solution of m v' = K_A i_A(t) + K_B i_B(t) - b v - F_c s
        # with the currents' closed-form exponentials and the friction direction s fixed for the sub-step.
        # One loop over local variables (the hot path of every emulated sample).
        axis = self._axis
        m = axis.moving_mass_kg
        f_c = axis.coulomb_friction_n
        x_max, x_min = axis.stroke_max_m, axis.stroke_min_m
        k_a, k_b = self._k_a, self._k_b
        half_a, half_b = c.half_decay_a, c.half_decay_b
        decay_v, v_const, x_const = c.decay_v, c.v_from_const, c.x_from_const
        v_a, v_b, x_a, x_b = c.v_from_a, c.v_from_b, c.x_from_a, c.x_from_b
        decay_a, decay_b = c.decay_a, c.decay_b
        x0, v0, i_a0, i_b0 = self._x, self._v, self._i_a, self._i_b
        for _ in range(count):
            if v0 != 0.0:
                direction = 1.0 if v0 > 0.0 else -1.0
            else:
                # At rest: dry friction holds the mass unless the motor force (mid sub-step) overcomes it.
                f_mid = k_a * (d_a + (i_a0 - d_a) * half_a) + k_b * (d_b + (i_b0 - d_b) * half_b)
                direction = 0.0 if abs(f_mid) <= f_c else (1.0 if f_mid > 0.0 else -1.0)
            if direction == 0.0:
                x1, v1 = x0, 0.0
            else:
                accel_const = (k_a * d_a + k_b * d_b - f_c * direction) / m
                accel_a = k_a * (i_a0 - d_a) / m
                accel_b = k_b * (i_b0 - d_b) / m
                v1 = v0 * decay_v + accel_const * v_const + accel_a * v_a + accel_b * v_b
                x1 = x0 + v0 * v_const + accel_const * x_const + accel_a * x_a + accel_b * x_b
                if v1 * direction < 0.0:
                    # The velocity reached zero inside the sub-step: friction cannot push the mass backwards.
                    v1 = 0.0
            if x1 >= x_max:
                x1 = x_max
                v1 = min(v1, 0.0)
            elif x1 <= x_min:
                x1 = x_min
                v1 = max(v1, 0.0)
            x0, v0 = x1, v1
            i_a0 = d_a + (i_a0 - d_a) * decay_a
            i_b0 = d_b + (i_b0 - d_b) * decay_b
        self._x, self._v, self._i_a, self._i_b = x0, v0, i_a0, i_b0


@dataclass(frozen=True)
class _SubstepCoefficients:
    decay_v: float
    v_from_const: float
    x_from_const: float
    decay_a: float
    decay_b: float
    half_decay_a: float
    half_decay_b: float
    v_from_a: float
    v_from_b: float
    x_from_a: float
    x_from_b: float


_SERIES_LIMIT = 1e-4


def _phi1(beta: float, h: float) -> float:
    """Integral over [0, h] of exp(-beta s): the velocity gained from a unit constant acceleration."""
    if beta * h < _SERIES_LIMIT:
        return h * (1.0 - beta * h / 2.0 + (beta * h) ** 2 / 6.0)
    return -math.expm1(-beta * h) / beta


def _phi2(beta: float, h: float) -> float:
    """Integral over [0, h] of _phi1(beta, t) dt: the displacement from a unit constant acceleration."""
    if beta * h < _SERIES_LIMIT:
        return h * h * (0.5 - beta * h / 6.0 + (beta * h) ** 2 / 24.0)
    return (h - _phi1(beta, h)) / beta


def _psi1(a: float, beta: float, h: float) -> float:
    """Integral over [0, h] of exp(-a s) exp(-beta (h - s)) ds: velocity from a unit decaying acceleration."""
    if abs(a - beta) * h < _SERIES_LIMIT:
        return h * math.exp(-a * h)
    return (math.exp(-a * h) - math.exp(-beta * h)) / (beta - a)


def _psi2(a: float, beta: float, h: float) -> float:
    """Integral over [0, h] of _psi1(a, beta, t) dt: displacement from a unit decaying acceleration."""
    if abs(a - beta) * h < _SERIES_LIMIT:
        return (1.0 - math.exp(-a * h) * (1.0 + a * h)) / (a * a) if a * h > _SERIES_LIMIT else h * h / 2.0
    return (_phi1(a, h) - _phi1(beta, h)) / (beta - a)
