"""The repetitive update of B-spline control points (§3, Fig. 5, eq. (8)) and its stability test (eq. (9)).

The loop of Fig. 5, per via-point instant: the interpolation error :math:`\\tilde q_g = q^*_i - q_g`
(``g = c n + i``: via-point ``i`` of cycle ``c``) is filtered by the FIR :math:`H` of eq. (6), which is
non-causal by ``r`` and therefore applied ``r`` knots late (eq. (7)); the result, scaled by :math:`K_p`,
is added to control point ``u = g - r`` of the next period through the periodic integrator of eq. (8):

.. math:: p^r_{u+n} = p^r_u + K_p \\sum_{k=-r}^{r} h(k)\\, \\tilde q_{u-k}, \\qquad p^r_{j} = p^*_j
          \\text{ initially.}

Via-point ``g`` is measured ``m`` knots after its own control point starts (Fig. 2), so the update of
``u`` is ready ``r + m`` knots after ``u`` started and must land before ``u + n`` starts: ``r + m <= n``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from services.rc_trajectory.bspline import (
    as_finite_vector,
    check_degree,
    check_positive_int,
    interpolation_fir,
    periodic_control_points,
)


def check_positive_float(value: object, name: str) -> float:
    """Return ``value`` as a finite float > 0, else raise ``ValueError`` naming it."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class CycleStats:
    """Interpolation error over the n via-points of one cycle.

    Attributes
    ----------
    cycle : int
        Cycle index c.
    via_error_max_m, via_error_rms_m : float
        :math:`\\max_i |\\tilde q_i|` and :math:`\\sqrt{\\frac1n\\sum_i \\tilde q_i^2}` over the cycle.
    rc_active : bool
        Whether the update was active during this cycle.
    """

    cycle: int
    via_error_max_m: float
    via_error_rms_m: float
    rc_active: bool


@dataclass(frozen=True)
class KnotUpdate:
    """What one via-point measurement did.

    Attributes
    ----------
    cycle, knot : int
        Cycle c and via-point index i in ``0..n-1``.
    target_m, measured_m, error_m : float
        :math:`q^*_i`, the measured position and :math:`\\tilde q = q^*_i - q`.
    updated_index : int
        Control point index (``0..n-1``) changed for the next period, ``-1`` if none.
    control_point_before_m, control_point_after_m : float
        That control point before and after (equal, and of ``knot``, when nothing was updated).
    rc_active : bool
        Whether the update is active in this cycle.
    cycle_stats : CycleStats or None
        The finished cycle's statistics when this was its last via-point.
    """

    cycle: int
    knot: int
    target_m: float
    measured_m: float
    error_m: float
    updated_index: int
    control_point_before_m: float
    control_point_after_m: float
    rc_active: bool
    cycle_stats: CycleStats | None


class RepetitiveUpdater:
    """Repetitive control on the control points of a periodic B-spline (Fig. 5, eq. (8)).

    Parameters
    ----------
    via_points : array_like, shape (n,)
        Desired via-points :math:`q^*_i` in metres.
    degree : int
        Odd spline degree p.
    r : int
        Half-length of the FIR interpolator :math:`H` (eq. (6)), ``r >= 0``, ``r + m <= n``.
    gain : float
        :math:`K_p`, finite and > 0 (the paper uses 1; eq. (9) bounds it).
    start_cycle : int or None
        First cycle in which updates are applied (paper: 15); ``None`` keeps the updater off until
        :meth:`switch_on`.
    stop_cycle : int or None
        First cycle in which updates are no longer applied; ``None`` for never.

    Notes
    -----
    An update is applied when the measurement that completes its window belongs to an active cycle.
    Errors of via-points never measured (before the first one) count as zero.
    """

    def __init__(
        self,
        via_points: npt.ArrayLike,
        degree: int,
        r: int,
        gain: float = 1.0,
        start_cycle: int | None = 0,
        stop_cycle: int | None = None,
    ) -> None:
        self._p = check_degree(degree, odd=True)
        self._r = check_positive_int(r, "r", minimum=0)
        self._q_star = as_finite_vector(via_points, "via_points", min_length=2)
        self._n = self._q_star.size
        self._m = (self._p + 1) // 2
        if self._r + self._m > self._n:
            raise ValueError(
                f"r + m = {self._r} + {self._m} = {self._r + self._m} exceeds n = {self._n} via_points: the "
                f"update of control point i is ready r + m knots after it starts and must land before it is "
                f"used again one period (n knots) later; lower r or use more via-points"
            )
        self._gain = check_positive_float(gain, "gain")
        self._h = interpolation_fir(self._p, self._r)
        self._h_list = tuple(self._h.tolist())
        self._p_star = periodic_control_points(self._q_star, self._p)
        self._q_star_list = tuple(self._q_star.tolist())
        self._start_cycle: int | None = None
        self._stop_cycle: int | None = None
        self.set_schedule(start_cycle, stop_cycle)
        self.reset()

    # --- configuration ---------------------------------------------------------------------------------

    @property
    def n(self) -> int:
        """Number of via-points (and control points) per period."""
        return self._n

    @property
    def degree(self) -> int:
        """Spline degree p."""
        return self._p

    @property
    def r(self) -> int:
        """FIR half-length r (the update delay in knots)."""
        return self._r

    @property
    def knot_delay(self) -> int:
        """m = (p + 1) // 2: via-point i is reached m knots after control point i starts."""
        return self._m

    @property
    def gain(self) -> float:
        """:math:`K_p`."""
        return self._gain

    @property
    def fir(self) -> npt.NDArray[np.float64]:
        """``h(-r..r)``, shape (2r + 1,)."""
        return self._h.copy()

    @property
    def via_points(self) -> npt.NDArray[np.float64]:
        """:math:`q^*`, shape (n,)."""
        return self._q_star.copy()

    @property
    def ideal_control_points(self) -> npt.NDArray[np.float64]:
        """:math:`p^*` (the exact solution of eq. (3)), shape (n,)."""
        return self._p_star.copy()

    @property
    def control_points(self) -> npt.NDArray[np.float64]:
        """:math:`p^r` for the next use of each index, shape (n,)."""
        return np.array(self._p_r)

    def control_point(self, index: int) -> float:
        """:math:`p^r_{index \\bmod n}` (cheap accessor for the streaming loop)."""
        return self._p_r[index % self._n]

    def set_schedule(self, start_cycle: int | None, stop_cycle: int | None = None) -> None:
        """Apply updates in cycles ``start_cycle <= c < stop_cycle`` (``None``: never on / never off)."""
        for name, value in (("start_cycle", start_cycle), ("stop_cycle", stop_cycle)):
            if value is not None:
                check_positive_int(value, name, minimum=0)
        if start_cycle is not None and stop_cycle is not None and stop_cycle < start_cycle:
            raise ValueError(f"stop_cycle ({stop_cycle}) must not be before start_cycle ({start_cycle})")
        self._start_cycle, self._stop_cycle = start_cycle, stop_cycle

    def switch_on(self, cycle: int) -> None:
        """Apply updates from ``cycle`` on (clears a stop before it)."""
        stop = self._stop_cycle if self._stop_cycle is not None and self._stop_cycle > cycle else None
        self.set_schedule(cycle, stop)

    def switch_off(self, cycle: int) -> None:
        """Apply no updates from ``cycle`` on (control points keep their values)."""
        start = self._start_cycle if self._start_cycle is not None else cycle
        self.set_schedule(min(start, cycle), cycle)

    def is_active(self, cycle: int) -> bool:
        """Whether updates are applied in ``cycle``."""
        if self._start_cycle is None or cycle < self._start_cycle:
            return False
        return self._stop_cycle is None or cycle < self._stop_cycle

    # --- state -----------------------------------------------------------------------------------------

    @property
    def measurements(self) -> int:
        """Via-points measured so far (the global index g of the next one)."""
        return self._g

    @property
    def cycle_history(self) -> list[CycleStats]:
        """Statistics of every finished cycle, oldest first."""
        return list(self._history)

    def set_control_points(self, control_points_m: npt.ArrayLike) -> None:
        """Replace :math:`p^r` (e.g. with values learned by an earlier run), shape (n,)."""
        values = as_finite_vector(control_points_m, "control_points_m")
        if values.size != self._n:
            raise ValueError(f"control_points_m must have n = {self._n} entries, got {values.size}")
        self._p_r = values.tolist()

    def revert_to_ideal(self) -> None:
        """Set :math:`p^r = p^*` again, keeping the measurement count, history and schedule."""
        self._p_r = list(self._p_star.tolist())

    def set_gain(self, gain: float) -> None:
        """Use :math:`K_p` = ``gain`` for the updates from now on (finite, > 0)."""
        self._gain = check_positive_float(gain, "gain")

    def set_via_points(self, via_points: npt.ArrayLike) -> None:
        """Take new via-points :math:`q^*` (the same n): their :math:`p^*` (eq. 3) becomes the ideal, and
        the targets of the measurements from now on. The control points :math:`p^r` are not touched (the
        caller moves them when its generator reaches a period boundary, :meth:`set_control_points`)."""
        values = as_finite_vector(via_points, "via_points")
        if values.size != self._n:
            raise ValueError(f"via_points must have n = {self._n} entries, got {values.size}")
        self._q_star = values
        self._q_star_list = tuple(values.tolist())
        self._p_star = periodic_control_points(values, self._p)

    def ideal_for(self, via_points: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """:math:`p^*` of other via-points of the same n (the exact solution of eq. 3), not taking them."""
        values = as_finite_vector(via_points, "via_points")
        if values.size != self._n:
            raise ValueError(f"via_points must have n = {self._n} entries, got {values.size}")
        return periodic_control_points(values, self._p)

    def forget_errors(self) -> None:
        """Zero the FIR window's errors: measurements made with other control points must not drive the
        next updates (as before the first measurement, eq. 8's errors count as zero)."""
        self._errors = deque([0.0] * (2 * self._r + 1), maxlen=2 * self._r + 1)

    def hold_updates_before(self, measurement: int) -> None:
        """Apply no update from a measurement with global index below ``measurement`` (the control
        points were replaced for the period those updates would change)."""
        self._hold_before = check_positive_int(measurement, "measurement", minimum=0)

    def reset(self) -> None:
        """Back to :math:`p^r = p^*`, no measurements, empty history (the schedule is kept)."""
        self._p_r = list(self._p_star.tolist())
        self._errors: deque[float] = deque([0.0] * (2 * self._r + 1), maxlen=2 * self._r + 1)
        self._hold_before = 0
        self._g = 0
        self._cycle_errors: list[float] = []
        self._history: list[CycleStats] = []

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume after a restart (plain Python types, JSON-serialisable)."""
        return {
            "n": self._n,
            "degree": self._p,
            "r": self._r,
            "control_points_m": list(self._p_r),
            "recent_errors_m": list(self._errors),
            "measurements": self._g,
            "cycle_errors_m": list(self._cycle_errors),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output of an updater with the same n, degree and r."""
        for key, expected in (("n", self._n), ("degree", self._p), ("r", self._r)):
            if state.get(key) != expected:
                raise ValueError(f"state {key} = {state.get(key)!r} does not match this updater ({expected})")
        control = as_finite_vector(state["control_points_m"], "control_points_m")
        errors = as_finite_vector(state["recent_errors_m"], "recent_errors_m")
        if control.size != self._n or errors.size != 2 * self._r + 1:
            raise ValueError("state control_points_m / recent_errors_m have the wrong length")
        g = check_positive_int(state["measurements"], "measurements", minimum=0)
        cycle_errors = [float(e) for e in state["cycle_errors_m"]]
        if len(cycle_errors) != g % self._n:
            raise ValueError("state cycle_errors_m does not match measurements")
        self._p_r = control.tolist()
        self._errors = deque(errors.tolist(), maxlen=2 * self._r + 1)
        self._g = g
        self._cycle_errors = cycle_errors
        self._history = []

    # --- the update ------------------------------------------------------------------------------------

    def feed(self, measured_m: float) -> KnotUpdate:
        """Take the measured position at the next via-point instant and update the control points.

        Via-point ``g = c n + i`` (g counts calls) is reached at sample ``(g + m) N`` of the generator.
        """
        measured = float(measured_m)
        if not math.isfinite(measured):
            raise ValueError(f"measured_m must be finite, got {measured_m!r}")
        g = self._g
        cycle, knot = divmod(g, self._n)
        target = self._q_star_list[knot]
        error = target - measured
        self._errors.append(error)  # now holds errors g-2r .. g
        active = self.is_active(cycle)
        updated = -1
        u = g - self._r
        index = u % self._n if u >= 0 else knot
        before = self._p_r[index]
        after = before
        if active and u >= 0 and g >= self._hold_before:
            # p~_u = sum_k h(k) e_{u-k}; the deque runs e_{u-r} .. e_{u+r}, h is symmetric.
            correction = 0.0
            for tap, err in zip(self._h_list, self._errors, strict=True):
                correction += tap * err
            after = before + self._gain * correction
            self._p_r[index] = after
            updated = index
        self._g = g + 1
        self._cycle_errors.append(error)
        stats = None
        if knot == self._n - 1:
            errs = np.asarray(self._cycle_errors)
            stats = CycleStats(
                cycle=cycle,
                via_error_max_m=float(np.max(np.abs(errs))),
                via_error_rms_m=float(np.sqrt(np.mean(errs * errs))),
                rc_active=active,
            )
            self._history.append(stats)
            self._cycle_errors = []
        return KnotUpdate(
            cycle=cycle,
            knot=knot,
            target_m=target,
            measured_m=measured,
            error_m=error,
            updated_index=updated,
            control_point_before_m=before,
            control_point_after_m=after,
            rc_active=active,
            cycle_stats=stats,
        )


# --------------------------------------------------------------------------------------------------------
# Stability, eq. (9)
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StabilityReport:
    """The eq. (9) test :math:`|K_p G_{wc} - 1| < 1`.

    Attributes
    ----------
    omega0_rad_s : float
        :math:`\\omega_0 = 2\\pi/T`, the upper end of the band considered.
    gain_max : float
        :math:`\\max_{\\omega \\le \\omega_0} |G(e^{j\\omega T_s})|`.
    phase_min_rad : float
        :math:`\\min_{\\omega \\le \\omega_0} \\arg G(e^{j\\omega T_s})`, unwrapped from the lowest
        frequency.
    g_wc : complex
        :math:`G_{wc}` = ``gain_max * exp(1j * phase_min_rad)``.
    rc_gain : float
        :math:`K_p`.
    margin : float
        :math:`|K_p G_{wc} - 1|`; the scheme is stable (sufficient condition) when it is below 1.
    stable : bool
        ``margin < 1``.
    """

    omega0_rad_s: float
    gain_max: float
    phase_min_rad: float
    g_wc: complex
    rc_gain: float
    margin: float
    stable: bool


def stability_from_response(
    omega_rad_s: npt.ArrayLike,
    response: npt.ArrayLike,
    knot_span_s: float,
    gain: float = 1.0,
) -> StabilityReport:
    """Eq. (9) from samples of the controlled plant's frequency response :math:`G(e^{j\\omega T_s})`.

    .. math:: G_{wc} = \\max_{\\omega\\le\\omega_0}|G|\\; e^{j \\min_{\\omega\\le\\omega_0} \\arg G},
              \\qquad \\text{stable if } |K_p G_{wc} - 1| < 1

    Parameters
    ----------
    omega_rad_s : array_like, shape (k,)
        Strictly increasing angular frequencies >= 0; must reach :math:`\\omega_0 = 2\\pi/T`.
    response : array_like of complex, shape (k,)
        :math:`G(e^{j\\omega T_s})` at those frequencies.
    knot_span_s : float
        Knot span T.
    gain : float
        :math:`K_p`.
    """
    knot_span = check_positive_float(knot_span_s, "knot_span_s")
    kp = check_positive_float(gain, "gain")
    omega = as_finite_vector(omega_rad_s, "omega_rad_s")
    g = np.asarray(response, dtype=np.complex128)
    if g.shape != omega.shape:
        raise ValueError(f"response must have the shape of omega_rad_s {omega.shape}, got {g.shape}")
    if not np.all(np.isfinite(g)):
        raise ValueError("response must be finite")
    if omega[0] < 0 or np.any(np.diff(omega) <= 0):
        raise ValueError("omega_rad_s must be >= 0 and strictly increasing")
    omega0 = 2.0 * math.pi / knot_span
    if omega[-1] < omega0 * (1 - 1e-9):
        raise ValueError(
            f"omega_rad_s must reach omega0 = 2*pi/knot_span_s = {omega0:.6g} rad/s, ends at {omega[-1]:.6g}"
        )
    magnitude = np.abs(g)
    phase = np.unwrap(np.angle(g))
    inside = omega <= omega0
    mags = list(magnitude[inside])
    phases = list(phase[inside])
    if not inside[-1] or omega[inside][-1] < omega0:
        # Close the band exactly at omega0 by linear interpolation between the straddling samples.
        mags.append(float(np.interp(omega0, omega, magnitude)))
        phases.append(float(np.interp(omega0, omega, phase)))
    gain_max = float(max(mags))
    phase_min = float(min(phases))
    g_wc = complex(gain_max * np.exp(1j * phase_min))
    margin = abs(kp * g_wc - 1.0)
    return StabilityReport(
        omega0_rad_s=omega0,
        gain_max=gain_max,
        phase_min_rad=phase_min,
        g_wc=g_wc,
        rc_gain=kp,
        margin=float(margin),
        stable=bool(margin < 1.0),
    )


def frequency_response(
    numerator: npt.ArrayLike, denominator: npt.ArrayLike, omega_rad_s: npt.ArrayLike, ts_s: float
) -> npt.NDArray[np.complex128]:
    """:math:`G(e^{j\\omega T_s}) = \\sum_k b_k e^{-jk\\omega T_s} / \\sum_k a_k e^{-jk\\omega T_s}`.

    ``numerator`` and ``denominator`` hold the coefficients of powers of :math:`z^{-1}` (index = power).
    """
    b = as_finite_vector(numerator, "numerator")
    a = as_finite_vector(denominator, "denominator")
    if not np.any(a != 0):
        raise ValueError("denominator must not be all zero")
    ts = check_positive_float(ts_s, "ts_s")
    omega = as_finite_vector(omega_rad_s, "omega_rad_s")
    zinv = np.exp(-1j * omega * ts)
    den = np.polynomial.polynomial.polyval(zinv, a)
    if np.any(den == 0):
        raise ValueError("denominator vanishes on the unit circle at a requested frequency")
    return np.polynomial.polynomial.polyval(zinv, b) / den


def stability_from_transfer_function(
    numerator: npt.ArrayLike,
    denominator: npt.ArrayLike,
    ts_s: float,
    knot_span_s: float,
    gain: float = 1.0,
    points: int = 4096,
) -> StabilityReport:
    """Eq. (9) for a controlled plant given as :math:`G(z) = B(z^{-1})/A(z^{-1})` (coefficients of
    :math:`z^{-k}`), sampled on ``points`` frequencies over :math:`[0, \\omega_0]`."""
    knot_span = check_positive_float(knot_span_s, "knot_span_s")
    count = check_positive_int(points, "points", minimum=2)
    omega = np.linspace(0.0, 2.0 * math.pi / knot_span, count)
    return stability_from_response(
        omega, frequency_response(numerator, denominator, omega, ts_s), knot_span, gain
    )
