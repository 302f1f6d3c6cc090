"""Frequency response of the controlled plant G(z): set-point position -> measured position.

The paper's stability condition (eq. 9) and its bandwidth figure (ω_c ≈ 63 rad/s, §4) both come from
:math:`G(e^{j\\omega T_s})`. This module measures it on any loop that can be stepped one sample at a time
(:class:`SampleLoop`): the emulated bench wired in-process (:class:`EmulatedBenchLoop`), or the real loop
over the bus in ``rc-hil bandwidth``.

Method: stepped sines. For each :math:`\\omega` the set-point is
:math:`q^r_k = q_0 + A \\sin(\\omega k T_s)` with :math:`\\dot q^r_k = A\\omega\\cos(\\omega k T_s)`; after a
settling time, over an integer number of periods of :math:`K` samples,

.. math::

    G(e^{j\\omega T_s}) = \\frac{\\sum_k (q_k - \\bar q)\\, e^{-j\\omega k T_s}}
                             {\\sum_k (q^r_k - q_0)\\, e^{-j\\omega k T_s}}

(the single DFT bin of output and input). :math:`q_k` is the position of feedback ``seq = k`` and
:math:`q^r_k` the set-point of ``sample = k`` (docs/architecture.md, "Sample timing"), so the response
includes the loop's one-sample transport delay. The cutoff :math:`\\omega_c` is where :math:`|G|` first falls
3 dB below its low-frequency gain.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from plant_emulator.config import EmulatorConfig
from plant_emulator.emulator import PlantEmulator
from protocols.errors import ConfigError
from protocols.frames import DriveFeedback, DriveState, Setpoint
from protocols.keys import Axis
from services.controller.core import ControllerConfig, PositionController
from services.disturbance.core import DisturbanceConfig, DisturbanceService
from services.rc_trajectory.frequency_response import load_frequency_response, save_frequency_response

__all__ = [
    "EmulatedBenchLoop",
    "FrequencyResponse",
    "SampleLoop",
    "cutoff_frequency",
    "default_omegas",
    "harmonic_convergence",
    "measure_emulated_bench",
    "measure_frequency_response",
    "single_bin_response",
]


class SampleLoop(Protocol):
    """A closed loop stepped one sample at a time: set-point of sample k in, measured position k out."""

    @property
    def period_s(self) -> float:
        """Sample period Ts."""
        ...

    def step(self, reference_m: float, reference_velocity_m_s: float) -> float:
        """Apply the set-point of the next sample k and return the measured position of sample k [m]."""
        ...


@dataclass(frozen=True)
class FrequencyResponse:
    """A measured frequency response.

    Parameters
    ----------
    omega_rad_s
        Angular frequencies, shape ``(m,)``, increasing.
    response
        Complex :math:`G(e^{j\\omega T_s})`, shape ``(m,)``.
    omega_c_rad_s
        -3 dB cutoff relative to the gain at ``omega_rad_s[0]`` (``None`` if not reached in the range).
    """

    omega_rad_s: np.ndarray
    response: np.ndarray
    omega_c_rad_s: float | None

    @property
    def magnitude_db(self) -> np.ndarray:
        """:math:`20 \\log_{10} |G|`, shape ``(m,)``."""
        return 20.0 * np.log10(np.abs(self.response))

    @property
    def phase_rad(self) -> np.ndarray:
        """Unwrapped phase of :math:`G`, shape ``(m,)``."""
        return np.unwrap(np.angle(self.response))

    def save(self, path: str | Path) -> None:
        """Write the response as CSV (``omega_rad_s,re,im``) or ``.npz``, by suffix: the file format the
        trajectory service loads for its eq. (9) prediction
        (:func:`services.rc_trajectory.frequency_response.save_frequency_response`)."""
        save_frequency_response(path, self.omega_rad_s, self.response)

    @classmethod
    def load(cls, path: str | Path, drop_db: float = 3.0) -> FrequencyResponse:
        """Read a file written by :meth:`save` (the cutoff is recomputed)."""
        omega, response = load_frequency_response(path)
        return cls(omega, response, cutoff_frequency(omega, response, drop_db))


def default_omegas(low_rad_s: float = 3.0, high_rad_s: float = 400.0, count: int = 24) -> np.ndarray:
    """Log-spaced frequencies for a sweep, shape ``(count,)``."""
    if not (0.0 < low_rad_s < high_rad_s and math.isfinite(high_rad_s)):
        raise ConfigError(f"low_rad_s, high_rad_s: need 0 < low < high, got {low_rad_s}, {high_rad_s}")
    if count < 2:
        raise ConfigError(f"count: must be >= 2, got {count}")
    return np.geomspace(low_rad_s, high_rad_s, count)


def single_bin_response(
    reference: np.ndarray, measured: np.ndarray, omega_rad_s: float, period_s: float, start_sample: int = 0
) -> complex:
    """Ratio of the DFT bins at :math:`\\omega` of output and input (means removed), see module docstring.

    Parameters
    ----------
    reference, measured
        Set-point and measured position over the measuring window, shape ``(K,)``; ``K`` should span an
        integer number of periods (then the bin is exact for a pure sine).
    omega_rad_s
        Excitation frequency.
    period_s
        Sample period Ts.
    start_sample
        Sample index of the window's first element (sets the phase reference; cancels in the ratio).
    """
    reference = np.asarray(reference, dtype=float)
    measured = np.asarray(measured, dtype=float)
    if reference.shape != measured.shape or reference.ndim != 1 or reference.size < 2:
        raise ConfigError("reference, measured: need two 1-D arrays of equal length >= 2")
    k = start_sample + np.arange(reference.size)
    kernel = np.exp(-1j * omega_rad_s * period_s * k)
    u = np.dot(reference - reference.mean(), kernel)
    y = np.dot(measured - measured.mean(), kernel)
    if abs(u) == 0.0:
        raise ConfigError("reference: no excitation at omega_rad_s")
    return complex(y / u)


def cutoff_frequency(
    omega_rad_s: np.ndarray, response: np.ndarray, drop_db: float = 3.0, reference_gain: float | None = None
) -> float | None:
    """First frequency where :math:`|G|` falls ``drop_db`` below the reference gain.

    Parameters
    ----------
    omega_rad_s
        Increasing frequencies, shape ``(m,)``.
    response
        Complex responses, shape ``(m,)``.
    drop_db
        Drop defining the cutoff (3 dB: :math:`|G| = |G_{ref}|/\\sqrt 2`).
    reference_gain
        :math:`|G_{ref}|`; by default :math:`|G|` at the lowest frequency (the static gain of a
        low-pass plant, which is not exactly 1 here: the spring load leaves a static error).

    Returns
    -------
    float or None
        The crossing, interpolated linearly in (log ω, dB); ``None`` if the magnitude never drops so far.
    """
    omega = np.asarray(omega_rad_s, dtype=float)
    magnitude_db = 20.0 * np.log10(np.abs(np.asarray(response)))
    if omega.ndim != 1 or omega.shape != magnitude_db.shape or omega.size < 2:
        raise ConfigError("omega_rad_s, response: need two 1-D arrays of equal length >= 2")
    if np.any(np.diff(omega) <= 0.0):
        raise ConfigError("omega_rad_s: must be strictly increasing")
    ref_db = magnitude_db[0] if reference_gain is None else 20.0 * math.log10(reference_gain)
    level = ref_db - drop_db
    below = np.nonzero(magnitude_db < level)[0]
    if below.size == 0:
        return None
    i = int(below[0])
    if i == 0:
        return float(omega[0])
    x0, x1 = math.log(omega[i - 1]), math.log(omega[i])
    y0, y1 = magnitude_db[i - 1], magnitude_db[i]
    return float(math.exp(x0 + (level - y0) * (x1 - x0) / (y1 - y0)))


def harmonic_convergence(
    omega_rad_s: np.ndarray,
    response: np.ndarray,
    knot_span_s: float,
    degree: int = 3,
    via_points: int = 20,
    gain: float = 1.0,
    aliases: int = 6,
) -> np.ndarray:
    r"""Cycle-to-cycle error factor of each via-point harmonic under RC, from a measured G (a prediction).

    Eq. (9) is a sufficient condition taken over :math:`\omega \le \omega_0 = 2\pi/T`; this evaluates the
    loop per harmonic instead. Control points act on the via-points through the B-spline kernel
    :math:`\operatorname{sinc}^{p+1}` (the ZOH staircase and p filters M(s)) and the plant, sampled at the
    knots, so for harmonic :math:`\theta_k = 2\pi k/n` (rad per knot) the aliases add up:

    .. math::

        G_{eff}(\theta) = \frac{\sum_l G(j(\theta + 2\pi l)/T)\,
            \operatorname{sinc}^{p+1}(\theta/2\pi + l)}{\sum_l \operatorname{sinc}^{p+1}(\theta/2\pi + l)},
        \qquad \lambda_k = |1 - K_p\,G_{eff}(\theta_k)|

    (the denominator is :math:`A_p(e^{j\theta})`, which the FIR H of eq. (6) inverts, to within its
    approximation). The error of harmonic k is multiplied by about :math:`\lambda_k` per cycle: RC
    converges when every :math:`\lambda_k < 1`.

    Parameters
    ----------
    omega_rad_s, response
        Measured :math:`G(e^{j\omega T_s})`, shape ``(m,)``; linearly interpolated, 0 above the last
        frequency, the first gain below the first.
    knot_span_s
        T.
    degree
        B-spline degree p.
    via_points
        n.
    gain
        :math:`K_p`.
    aliases
        Alias terms :math:`|l| \le` ``aliases`` in the sum.

    Returns
    -------
    numpy.ndarray
        :math:`\lambda_k`, shape ``(n,)``.
    """
    omega = np.asarray(omega_rad_s, dtype=float)
    g = np.asarray(response, dtype=complex)
    theta = 2.0 * np.pi * np.arange(via_points) / via_points
    numerator = np.zeros(via_points, dtype=complex)
    denominator = np.zeros(via_points)
    for alias in range(-aliases, aliases + 1):
        x = theta + 2.0 * np.pi * alias
        kernel = np.sinc(x / (2.0 * np.pi)) ** (degree + 1)
        w = np.abs(x) / knot_span_s
        g_w = np.interp(w, omega, g.real, right=0.0) + 1j * np.interp(w, omega, g.imag, right=0.0)
        g_w = np.where(x < 0.0, np.conj(g_w), g_w)  # G(-jw) = conj G(jw) for a real system
        numerator += g_w * kernel
        denominator += kernel
    return np.abs(1.0 - gain * numerator / denominator)


def measure_frequency_response(
    loop: SampleLoop,
    omegas_rad_s: Sequence[float] | np.ndarray,
    amplitude_m: float = 0.005,
    offset_m: float = 0.05,
    settle_s: float = 0.15,
    min_measure_s: float = 0.2,
    drop_db: float = 3.0,
) -> FrequencyResponse:
    """Measure :math:`G(e^{j\\omega T_s})` of ``loop`` by stepped sines (see the module docstring).

    Parameters
    ----------
    loop
        The closed loop, already enabled and resting near ``offset_m``.
    omegas_rad_s
        Excitation frequencies, increasing, below the Nyquist frequency :math:`\\pi/T_s`.
    amplitude_m, offset_m
        Sine amplitude :math:`A` and centre :math:`q_0`.
    settle_s
        Time (at least one period) given to each frequency before measuring, to let transients decay.
    min_measure_s
        The measuring window is the smallest whole number of periods at least this long.
    drop_db
        The cutoff's drop from the lowest-frequency gain.

    Returns
    -------
    FrequencyResponse
        Frequencies, complex responses and the cutoff.
    """
    omegas = np.asarray(omegas_rad_s, dtype=float)
    ts = loop.period_s
    if omegas.ndim != 1 or omegas.size < 2 or np.any(np.diff(omegas) <= 0.0) or omegas[0] <= 0.0:
        raise ConfigError("omegas_rad_s: need >= 2 positive, strictly increasing frequencies")
    if omegas[-1] >= math.pi / ts:
        raise ConfigError(f"omegas_rad_s: {omegas[-1]} is at or above the Nyquist frequency {math.pi / ts}")
    if not (amplitude_m > 0.0 and math.isfinite(amplitude_m)):
        raise ConfigError(f"amplitude_m: must be finite and > 0, got {amplitude_m!r}")
    responses = np.empty(omegas.size, dtype=complex)
    k = 0
    for index, omega in enumerate(omegas):
        samples_per_period = 2.0 * math.pi / (omega * ts)
        settle = max(round(settle_s / ts), math.ceil(samples_per_period))
        periods = max(1, math.ceil(min_measure_s / ts / samples_per_period))
        window = round(periods * samples_per_period)
        # Continue the sine from the current sample: the phase is referred to sample k of the whole run.
        ref = np.empty(window)
        out = np.empty(window)
        for j in range(settle + window):
            angle = omega * ts * k
            r = offset_m + amplitude_m * math.sin(angle)
            y = loop.step(r, amplitude_m * omega * math.cos(angle))
            if j >= settle:
                ref[j - settle] = r
                out[j - settle] = y
            k += 1
        responses[index] = single_bin_response(ref, out, omega, ts, start_sample=k - window)
    return FrequencyResponse(omegas, responses, cutoff_frequency(omegas, responses, drop_db))


class EmulatedBenchLoop:
    """The controlled plant on the emulated bench, wired in-process: controller + drives + axis + load.

    Each :meth:`step` plays one sample of docs/architecture.md's timing with the step objects called
    directly (no bus): the controller gets ``Setpoint(sample=k)`` and feedback A k, the disturbance service
    feedback B k, and the emulator applies both commands over the next period.

    Parameters
    ----------
    emulator
        Bench configuration (default: the emulator's defaults).
    controller
        Controller configuration (default: :class:`ControllerConfig`); its period must equal the bench's.
    disturbance
        Load configuration (default: :class:`DisturbanceConfig`, the paper's spring-damper).
    """

    def __init__(
        self,
        emulator: EmulatorConfig | None = None,
        controller: ControllerConfig | None = None,
        disturbance: DisturbanceConfig | None = None,
    ) -> None:
        self.emulator_config = emulator if emulator is not None else EmulatorConfig()
        period_ns = self.emulator_config.period_ns
        self.controller = PositionController(controller or ControllerConfig(period_ns=period_ns))
        self.disturbance = DisturbanceService(disturbance or DisturbanceConfig(period_ns=period_ns))
        for name, cfg in (("controller", self.controller.config), ("disturbance", self.disturbance.config)):
            if cfg.period_ns != period_ns:
                raise ConfigError(f"{name}.period_ns: {cfg.period_ns} differs from the bench's {period_ns}")
        self.emulator = PlantEmulator(self.emulator_config)
        self._period_ns = period_ns
        self._m_per_count = self.controller.config.metres_per_count
        self._feedback = self.emulator.step({}, t_ns=0)
        self.sample = 0

    @property
    def period_s(self) -> float:
        """Sample period Ts."""
        return self._period_ns * 1e-9

    @property
    def feedback(self) -> dict[Axis, DriveFeedback]:
        """The feedback of the current sample (both drives)."""
        return self._feedback

    def step(self, reference_m: float, reference_velocity_m_s: float) -> float:
        """Play sample k with set-point ``reference_m``; return the measured position of sample k."""
        k = self.sample
        fb_a, fb_b = self._feedback[Axis.A], self._feedback[Axis.B]
        position_m = fb_a.position_counts * self._m_per_count
        self.controller.offer_setpoint(
            Setpoint(
                sample=k,
                position_m=reference_m,
                velocity_m_s=reference_velocity_m_s,
                cycle=0,
                rc_active=False,
            )
        )
        commands = {Axis.A: [self.controller.step(fb_a)], Axis.B: [self.disturbance.step(fb_b)]}
        self.sample = k + 1
        self._feedback = self.emulator.step(commands, t_ns=self.sample * self._period_ns)
        return position_m

    def enable(self, position_m: float, max_samples: int = 20_000, settle_samples: int = 400) -> None:
        """Enable both drives and bring the axis to ``position_m`` (a 0.5 m/s ramp, then ``settle_samples``).

        Raises
        ------
        ConfigError
            If the drives do not reach OPERATION_ENABLED within ``max_samples``.
        """
        for _ in range(max_samples):
            if all(fb.state == DriveState.OPERATION_ENABLED for fb in self._feedback.values()):
                break
            self.step(position_m, 0.0)
        else:
            states = {axis.value: DriveState(fb.state).name for axis, fb in self._feedback.items()}
            raise ConfigError(f"drives not enabled after {max_samples} samples: {states}")
        start_m = self._feedback[Axis.A].position_counts * self._m_per_count
        speed = math.copysign(0.5, position_m - start_m)
        ramp = math.floor(abs(position_m - start_m) / 0.5 / self.period_s)
        for j in range(ramp):
            self.step(start_m + speed * j * self.period_s, speed)
        for _ in range(settle_samples):
            self.step(position_m, 0.0)


def measure_emulated_bench(
    emulator: EmulatorConfig | None = None,
    controller: ControllerConfig | None = None,
    disturbance: DisturbanceConfig | None = None,
    omegas_rad_s: Sequence[float] | np.ndarray | None = None,
    amplitude_m: float = 0.005,
    offset_m: float = 0.05,
) -> FrequencyResponse:
    """The controlled plant's response on the emulated bench, in-process (:class:`EmulatedBenchLoop`).

    With every argument left at its default this measures the default tuning: ω_c ≈ 63 rad/s (paper §4).
    ``omegas_rad_s`` defaults to :func:`default_omegas` (24 points, 3..400 rad/s, about 40k samples).
    """
    loop = EmulatedBenchLoop(emulator, controller, disturbance)
    loop.enable(offset_m)
    omegas = default_omegas() if omegas_rad_s is None else omegas_rad_s
    return measure_frequency_response(loop, omegas, amplitude_m=amplitude_m, offset_m=offset_m)
