"""Discrete-time uniform B-spline generation, periodic control points and the online interpolator.

This module implements §2 of Biagiotti, Moriello & Melchiorri (the paper in ``docs``):

* the B-spline filter of Fig. 1 (up-sampling with replication, eq. (1), the FIR :math:`F_p(z^{-1})` of
  Table 1 and :math:`p` moving averages of length :math:`N`), for any degree :math:`p \\ge 1`;
* the periodic control points through :math:`n` via-points, eqs. (2)-(3) and Appendix A;
* the FIR approximation :math:`H(z)` of the interpolation filters (4)-(5), eqs. (6)-(7) and Appendix B.

How the filter chain is evaluated
---------------------------------
The chain of Fig. 1 is linear and time-invariant between knots, and its output is the sampled continuous
spline :math:`q(kT_s) = \\sum_j p_j B^p(k/N - j)`.  Running the chain sample by sample costs
:math:`p` recursive passes over the signal.  Instead, both :func:`generate` and :class:`BSplineFilter` use
the equivalent per-knot polynomial form: the samples :math:`k = iN + s`, :math:`s = 1 \\dots N`, lie on one
polynomial piece determined by the window :math:`(p_i, p_{i-1}, \\dots, p_{i-p})`,

.. math:: q_{iN+s} = \\sum_{d=0}^{p} c_{i,d}\\, \\tau_s^d, \\qquad
          c_{i,d} = \\sum_{l=0}^{p} M_{l,d}\\, p_{i-l}, \\qquad \\tau_s = s/N,

where :math:`M_{l,d}` is the :math:`\\tau^d` coefficient of :math:`B^p(l + \\tau)` (an exact rational,
rounded once).  :func:`generate` evaluates this with Horner's rule over blocks of knots (2p numpy passes
over cache-sized chunks); :class:`BSplineFilter` performs the same IEEE operations in the same order, one
sample per call (p multiplications and p additions), so both produce bit-for-bit identical samples.
The weight of :math:`p_i` on sample :math:`iN` is :math:`B^p(0) = 0`, so a knot's control point is needed
only from sample :math:`iN + 1` on: the block of knot :math:`i` is samples :math:`iN+1 \\dots iN+N`
(this is the one-sample delay of :math:`F_p`, whose index-0 coefficient is zero).

The r = 4 claim of §2.1
-----------------------
The paper states that :math:`r = 4` keeps the error of the FIR interpolator under 0.5 %.  Measured with
:func:`fir_approximation_error` (bi-infinite sequences, checked against the dense inverse of
:math:`\\mathbf{A}_p` in the tests):

=====  =====  ===============================  ==============================  ===========================
 p      r      via-point error                  control-point error              largest omitted |h|/h(0)
                :math:`\\|A_p H_r - I\\|_\\infty`   :math:`\\sum_{|k|>r}|h|/\\sum|h|`
=====  =====  ===============================  ==============================  ===========================
 3      4      0.377 %                          0.218 %                          0.138 %
 5      4      6.40 %                           2.15 %                           1.61 %
=====  =====  ===============================  ==============================  ===========================

So the claim holds for cubic splines and does **not** hold for quintic ones under any of the three
measures: the quintic's dominant stable root :math:`\\alpha_1 \\approx -0.4306` decays far slower than the
cubic's :math:`\\alpha \\approx -0.2679`.  The smallest r for 0.5 % is 4 (p = 3) and 8 (p = 5) for the
via-point error, 6 (p = 5) for the control-point error (:func:`smallest_r`).  Inside the repetitive loop the
FIR error only slows convergence (the per-cycle contraction of an ideal plant is the via-point error); it
does not change the fixed point, which the internal model of eq. (8) drives to zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

# Knots per Horner chunk in generate(): 64 knots x N=500 samples x 8 bytes = 256 kB stays in L2.
_CHUNK_SAMPLES = 32768


# --------------------------------------------------------------------------------------------------------
# Validation helpers (shared with repetitive.py and streamer.py)
# --------------------------------------------------------------------------------------------------------


def check_degree(degree: object, *, odd: bool = False, name: str = "degree") -> int:
    """Return ``degree`` as an int >= 1 (odd if ``odd``), else raise ``ValueError`` naming it."""
    if isinstance(degree, bool) or not isinstance(degree, int | np.integer):
        raise ValueError(f"{name} must be an integer >= 1, got {degree!r}")
    p = int(degree)
    if p < 1:
        raise ValueError(f"{name} must be >= 1, got {p}")
    if odd and p % 2 == 0:
        raise ValueError(
            f"{name} must be odd, got {p}: for even degree the interpolation conditions q(iT) = q*_i "
            "have a circulant matrix A_p that is singular whenever n is even (its symbol vanishes at "
            "the Nyquist frequency) and the interpolation filter has a pole on the unit circle"
        )
    return p


def check_positive_int(value: object, name: str, minimum: int = 1) -> int:
    """Return ``value`` as an int >= ``minimum``, else raise ``ValueError`` naming it."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {int(value)}")
    return int(value)


def as_finite_vector(values: npt.ArrayLike, name: str, min_length: int = 1) -> npt.NDArray[np.float64]:
    """Return ``values`` as a finite 1-D float64 array of at least ``min_length`` entries."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a 1-D sequence of real numbers: {exc}") from exc
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if arr.size < min_length:
        raise ValueError(f"{name} must have at least {min_length} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise ValueError(f"{name} must be finite, entry {bad} is {arr[bad]}")
    return arr


# --------------------------------------------------------------------------------------------------------
# The cardinal B-spline and Table 1
# --------------------------------------------------------------------------------------------------------


def cardinal_bspline_exact(degree: int, x: Fraction | int) -> Fraction:
    """Exact value of the cardinal B-spline :math:`B^p(x)` (support ``[0, p+1]``) at a rational point.

    .. math:: B^p(x) = \\frac{1}{p!} \\sum_{k=0}^{p+1} (-1)^k \\binom{p+1}{k} (x - k)_+^p
    """
    p = check_degree(degree)
    x = Fraction(x)
    total = Fraction(0)
    for k in range(p + 2):
        if x > k:
            total += (-1) ** k * math.comb(p + 1, k) * (x - k) ** p
    return total / math.factorial(p)


def fir_coefficients_exact(degree: int) -> tuple[Fraction, ...]:
    """Coefficients of :math:`F_p(z^{-1})` (Table 1) as exact rationals, index = power of :math:`z^{-1}`.

    .. math:: F_p(z^{-1}) = \\sum_{k=1}^{p} B^p(k)\\, z^{-k}

    Returns a tuple of length ``p + 1``; entry 0 is zero.  The numerators over :math:`p!` are the
    Eulerian numbers.
    """
    p = check_degree(degree)
    return tuple(cardinal_bspline_exact(p, k) for k in range(p + 1))


def fir_coefficients(degree: int) -> npt.NDArray[np.float64]:
    """Coefficients of :math:`F_p(z^{-1})` (Table 1) as floats, shape ``(p + 1,)``, entry 0 is zero."""
    return np.array([float(c) for c in fir_coefficients_exact(degree)], dtype=np.float64)


@lru_cache(maxsize=64)
def _piece_coefficients_exact(p: int) -> tuple[tuple[Fraction, ...], ...]:
    """``M[l][d]``: the :math:`\\tau^d` coefficient of :math:`B^p(l + \\tau)`, ``l, d = 0..p``."""
    rows = []
    for lag in range(p + 1):
        row = [Fraction(0)] * (p + 1)
        # On [lag, lag+1] only the truncated powers k <= lag are active: (lag - k + tau)^p, expanded.
        for k in range(lag + 1):
            sign_binom = (-1) ** k * math.comb(p + 1, k)
            shift = lag - k
            for d in range(p + 1):
                row[d] += sign_binom * math.comb(p, d) * Fraction(shift) ** (p - d)
        rows.append(tuple(c / math.factorial(p) for c in row))
    return tuple(rows)


@lru_cache(maxsize=64)
def _piece_coefficients(p: int) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(c) for c in row) for row in _piece_coefficients_exact(p))


@lru_cache(maxsize=64)
def _phase_table(samples_per_knot: int) -> npt.NDArray[np.float64]:
    """``tau_s = s / N`` for ``s = 1..N`` (the block of a knot ends on the next knot)."""
    tau = np.arange(1, samples_per_knot + 1, dtype=np.float64) / samples_per_knot
    tau.setflags(write=False)
    return tau


def _knot_coefficients(control_points: npt.NDArray[np.float64], p: int) -> npt.NDArray[np.float64]:
    """Polynomial coefficients ``c[i, d]`` of every knot block, shape ``(n, p + 1)``.

    Summed over the window in the fixed order l = 0..p, exactly as :meth:`BSplineFilter.push` does.
    """
    n = control_points.size
    m_rows = _piece_coefficients(p)
    padded = np.concatenate([np.zeros(p), control_points])
    window = [padded[p - lag : p - lag + n] for lag in range(p + 1)]  # window[lag][i] = p_{i-lag}
    coeffs = np.empty((n, p + 1))
    for d in range(p + 1):
        acc = m_rows[0][d] * window[0]
        for lag in range(1, p + 1):
            acc = acc + m_rows[lag][d] * window[lag]
        coeffs[:, d] = acc
    return coeffs


# --------------------------------------------------------------------------------------------------------
# Vectorised and streaming generation
# --------------------------------------------------------------------------------------------------------


def generate(control_points: npt.ArrayLike, degree: int, samples_per_knot: int) -> npt.NDArray[np.float64]:
    """Samples of the B-spline filter of Fig. 1 driven by ``control_points``, zero initial state.

    .. math:: q_k = \\sum_{j=0}^{n-1} p_j\\, B^p\\!\\left(\\frac{k}{N} - j\\right), \\qquad k = 0 \\dots nN-1

    which is the staircase of eq. (1) filtered by :math:`F_p(z^{-1})` (Table 1) and :math:`p` moving
    averages of length :math:`N`.  Via-point ``i`` of a periodic sequence is reached at sample
    ``(i + m) * N`` with ``m = (p + 1) // 2`` (Fig. 2).

    Parameters
    ----------
    control_points : array_like, shape (n,)
        Control points :math:`p_j`, one per knot span, finite, ``n >= 1``.
    degree : int
        Spline degree :math:`p \\ge 1`.
    samples_per_knot : int
        :math:`N = T / T_s \\ge 1`.

    Returns
    -------
    numpy.ndarray, shape (n * N,)
        Bit-for-bit the samples :class:`BSplineFilter` produces for the same control points.
    """
    p = check_degree(degree)
    n_per = check_positive_int(samples_per_knot, "samples_per_knot")
    cp = as_finite_vector(control_points, "control_points")
    n = cp.size
    coeffs = _knot_coefficients(cp, p)
    tau = _phase_table(n_per)
    # One extra slot: the block of the last knot ends on sample n*N, one past the output.
    buf = np.empty(n * n_per + 1)
    buf[0] = 0.0  # sample 0 depends only on the (zero) initial state
    blocks = buf[1:].reshape(n, n_per)
    chunk = max(1, _CHUNK_SAMPLES // n_per)
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        out = blocks[start:stop]
        c = coeffs[start:stop]
        np.multiply(c[:, p : p + 1], tau, out=out)
        np.add(out, c[:, p - 1 : p], out=out)
        for d in range(p - 2, -1, -1):
            np.multiply(out, tau, out=out)
            np.add(out, c[:, d : d + 1], out=out)
    return buf[: n * n_per]


def generate_by_filters(
    control_points: npt.ArrayLike, degree: int, samples_per_knot: int
) -> npt.NDArray[np.float64]:
    """The literal filter chain of Fig. 1: eq. (1) replication, :math:`F_p`, then p moving averages.

    Slow and accumulating round-off over long signals (each moving average is a running sum); kept as a
    readable statement of the paper's scheme and as a cross-check for :func:`generate`.
    """
    p = check_degree(degree)
    n_per = check_positive_int(samples_per_knot, "samples_per_knot")
    cp = as_finite_vector(control_points, "control_points")
    signal = np.repeat(cp, n_per)  # eq. (1)
    signal = np.convolve(signal, fir_coefficients(p))[: signal.size]  # F_p(z^-1), Table 1
    for _ in range(p):  # (1 - z^-N) / (N (1 - z^-1))
        running = np.cumsum(signal)
        delayed = np.concatenate([np.zeros(n_per), running[:-n_per]]) if n_per < running.size else 0.0
        signal = (running - delayed) / n_per
    return signal


#: Samples per knot from which :class:`BSplineFilter` evaluates a knot's block at once when it starts
#: (numpy over the block, then one list read per sample): below it Horner per sample costs less.
BLOCK_EVALUATION_MIN_SAMPLES = 16


class BSplineFilter:
    """Streaming B-spline generator: one control point per knot in, one sample per :meth:`step` out.

    Produces bit-for-bit the samples of :func:`generate` (same per-knot coefficients, same Horner
    operations), with :math:`O(p)` work per sample and :math:`O(p^2)` per knot.

    Protocol: sample 0 comes from the zero initial state (no control point needed).  Before each of the
    samples ``i*N + 1`` (``i = 0, 1, ...``) :attr:`needs_control_point` is true and the control point
    :math:`p_i` of knot ``i`` must be given with :meth:`push`; :meth:`knot` pushes and returns that
    knot's ``N`` samples at once.

    Parameters
    ----------
    degree : int
        Spline degree :math:`p \\ge 1`.
    samples_per_knot : int
        :math:`N = T / T_s \\ge 1`.
    initial_value : float
        Value of the control points before knot 0 (default 0, the zero state of :func:`generate`).
        With ``c`` the samples are bit-for-bit ``generate([c] * (p + 1) + control_points)[(p + 1) * N:]``,
        so the output starts at ``c`` and joins the curve smoothly.
    """

    def __init__(self, degree: int, samples_per_knot: int, initial_value: float = 0.0) -> None:
        self._p = check_degree(degree)
        self._n = check_positive_int(samples_per_knot, "samples_per_knot")
        self._m_rows = _piece_coefficients(self._p)
        self._tau_array = _phase_table(self._n)
        self._tau = tuple(self._tau_array.tolist())
        self.reset(initial_value)

    @property
    def degree(self) -> int:
        """Spline degree p."""
        return self._p

    @property
    def samples_per_knot(self) -> int:
        """N, samples per knot span."""
        return self._n

    @property
    def knot_delay(self) -> int:
        """m: via-point i (the peak of :math:`B^p` on knot i) is reached m knots later, (p + 1) // 2.

        For odd p this is the Fig. 2 delay (m = 2 for the cubic); for even p the peak lies half a knot
        after ``m - 1/2`` and interpolation at knots is not used (see :func:`periodic_control_points`).
        """
        return (self._p + 1) // 2

    @property
    def samples_emitted(self) -> int:
        """Number of samples produced since construction or :meth:`reset` (the next sample's index)."""
        return self._k

    @property
    def knots_pushed(self) -> int:
        """Number of control points pushed since construction or :meth:`reset`."""
        return self._knots

    @property
    def needs_control_point(self) -> bool:
        """True when the next sample starts a knot block and no control point is pending."""
        return self._phase == self._n and self._pending is None

    def reset(self, initial_value: float = 0.0) -> None:
        """Return to the initial state: all past control points ``initial_value``, next sample is sample 0."""
        value = float(initial_value)
        if not math.isfinite(value):
            raise ValueError(f"initial_value must be finite, got {initial_value!r}")
        self._initial_value = value
        self._window = [value] * (self._p + 1)  # window[lag] = p_{i-lag}
        self._coeffs: tuple[float, ...] = self._coefficients(self._window)
        self._block: list[float] | None = None  # the current block's samples, when evaluated at its start
        self._block_slopes: list[float] | None = None  # ... and their derivative_per_knot values
        self._pending: float | None = None
        self._phase = self._n - 1  # sample 0 is the last phase of the block of knot -1
        self._k = 0
        self._knots = 0
        self._last_tau = 1.0

    def state_dict(self) -> dict[str, Any]:
        """The filter's state as plain Python values (for save/restore of a running service)."""
        return {
            "degree": self._p,
            "samples_per_knot": self._n,
            "window": list(self._window),
            "pending": self._pending,
            "phase": self._phase,
            "samples_emitted": self._k,
            "knots_pushed": self._knots,
            "last_tau": self._last_tau,
            "initial_value": self._initial_value,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output of a filter with the same degree and samples_per_knot."""
        if state.get("degree") != self._p or state.get("samples_per_knot") != self._n:
            raise ValueError(
                f"state is for degree {state.get('degree')!r}, samples_per_knot "
                f"{state.get('samples_per_knot')!r}, not {self._p}, {self._n}"
            )
        window = as_finite_vector(state["window"], "window").tolist()
        if len(window) != self._p + 1:
            raise ValueError(f"window must have {self._p + 1} entries, got {len(window)}")
        phase = check_positive_int(state["phase"], "phase", minimum=0)
        if phase > self._n:
            raise ValueError(f"phase must be <= samples_per_knot, got {phase}")
        pending = state["pending"]
        self._window = window
        self._coeffs = self._coefficients(window)
        self._block = self._block_slopes = None  # the rest of this block by Horner
        self._pending = None if pending is None else float(pending)
        self._phase = phase
        self._k = check_positive_int(state["samples_emitted"], "samples_emitted", minimum=0)
        self._knots = check_positive_int(state["knots_pushed"], "knots_pushed", minimum=0)
        self._last_tau = float(state["last_tau"])
        self._initial_value = float(state["initial_value"])

    def _coefficients(self, window: list[float]) -> tuple[float, ...]:
        """Polynomial coefficients of the block of ``window`` (same order as :func:`_knot_coefficients`)."""
        m_rows, p = self._m_rows, self._p
        coeffs = []
        for d in range(p + 1):
            acc = m_rows[0][d] * window[0]
            for lag in range(1, p + 1):
                acc = acc + m_rows[lag][d] * window[lag]
            coeffs.append(acc)
        return tuple(coeffs)

    def push(self, control_point: float) -> None:
        """Give the control point of the next knot (allowed only when :attr:`needs_control_point`)."""
        if self._pending is not None or self._phase != self._n:
            raise RuntimeError(
                f"control_point pushed too early: sample {self._k} is not the first sample of a knot block"
            )
        value = float(control_point)
        if not math.isfinite(value):
            raise ValueError(f"control_point must be finite, got {value}")
        self._pending = value

    def _start_block(self, evaluate: bool = True) -> None:
        assert self._pending is not None
        self._window = [self._pending, *self._window[:-1]]
        self._pending = None
        self._coeffs = self._coefficients(self._window)
        self._phase = 0
        self._knots += 1
        if evaluate and self._n >= BLOCK_EVALUATION_MIN_SAMPLES:
            values, slopes = self._evaluate_block()
            self._block, self._block_slopes = values.tolist(), slopes.tolist()
        else:
            self._block = self._block_slopes = None

    def _evaluate_block(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """The current block's samples and derivatives over its phases: the operations of :meth:`step` and
        :meth:`derivative_per_knot`, in the same order, on arrays (so bit-for-bit the same values)."""
        c, p, tau = self._coeffs, self._p, self._tau_array
        values = self._block_values()
        slopes = np.full(self._n, p * c[p])
        for d in range(p - 1, 0, -1):
            np.multiply(slopes, tau, out=slopes)
            np.add(slopes, d * c[d], out=slopes)
        return values, slopes

    def _block_values(self) -> npt.NDArray[np.float64]:
        """The current block's samples over its phases: :meth:`step`'s Horner operations on an array."""
        c, p, tau = self._coeffs, self._p, self._tau_array
        values = np.multiply(c[p], tau)
        np.add(values, c[p - 1], out=values)
        for d in range(p - 2, -1, -1):
            np.multiply(values, tau, out=values)
            np.add(values, c[d], out=values)
        return values

    def step(self) -> float:
        """Return the next sample (Horner on the current knot's polynomial)."""
        if self._phase == self._n:
            if self._pending is None:
                raise RuntimeError(
                    f"sample {self._k} starts knot {self._knots}: push its control point first"
                )
            self._start_block()
        phase = self._phase
        tau = self._tau[phase]
        block = self._block
        if block is not None:
            y = block[phase]
        else:
            c = self._coeffs
            p = self._p
            y = c[p] * tau + c[p - 1]
            for d in range(p - 2, -1, -1):
                y = y * tau + c[d]
        self._phase = phase + 1
        self._k += 1
        self._last_tau = tau
        return y

    @property
    def block_remaining(self) -> int:
        """Samples :meth:`step` gives before the next knot's control point is needed (0: push first)."""
        return self._n - self._phase

    def take(self, count: int) -> list[float]:
        """The next ``count`` samples of the current knot block: :meth:`step` ``count`` times.

        ``count`` may not exceed :attr:`block_remaining` (a take never starts a knot).
        """
        return self._take(count, with_slopes=False)[0]

    def take_with_slopes(self, count: int) -> tuple[list[float], list[float]]:
        """:meth:`take`, with :meth:`derivative_per_knot` after each of those samples."""
        return self._take(count, with_slopes=True)

    def _take(self, count: int, with_slopes: bool) -> tuple[list[float], list[float]]:
        phase = self._phase
        if not 0 <= count <= self._n - phase:
            raise ValueError(f"count must be 0..{self._n - phase} (the rest of this knot block), got {count}")
        block, block_slopes = self._block, self._block_slopes
        if block is None or block_slopes is None or count == 0:  # Horner per sample: same values
            values, slopes = [], []
            for _ in range(count):
                values.append(self.step())
                if with_slopes:
                    slopes.append(self.derivative_per_knot())
            return values, slopes
        end = phase + count
        self._phase = end
        self._k += count
        self._last_tau = self._tau[end - 1]
        return block[phase:end], block_slopes[phase:end] if with_slopes else []

    def knot(self, control_point: float) -> npt.NDArray[np.float64]:
        """Push the next knot's control point and return its ``N`` samples (``i*N + 1 .. i*N + N``).

        Call :meth:`step` once first for sample 0.  Same arithmetic as :meth:`step`, vectorised.
        """
        self.push(control_point)
        self._start_block(evaluate=False)
        out = self._block_values()
        self._phase = self._n
        self._k += self._n
        self._last_tau = 1.0
        return out

    def derivative_per_knot(self) -> float:
        """Derivative :math:`dq/d(t/T)` at the last emitted sample (divide by T for units per second)."""
        slopes = self._block_slopes
        if slopes is not None and self._phase > 0:
            return slopes[self._phase - 1]
        c, p, tau = self._coeffs, self._p, self._last_tau
        y = p * c[p]
        for d in range(p - 1, 0, -1):
            y = y * tau + d * c[d]
        return y


# --------------------------------------------------------------------------------------------------------
# Periodic control points, eqs. (2)-(3), Appendix A
# --------------------------------------------------------------------------------------------------------


def _centred_symbol_exact(p: int) -> tuple[Fraction, ...]:
    """``a[d + m - 1] = B^p(m + d)`` for ``d = -(m-1)..(m-1)``: row i of A_p around its diagonal."""
    m = (p + 1) // 2
    return tuple(cardinal_bspline_exact(p, m + d) for d in range(-(m - 1), m))


def periodic_system_matrix_exact(degree: int, n: int) -> list[list[Fraction]]:
    """The circulant :math:`\\mathbf{A}_p` of eq. (3) (Appendix A) with exact rational entries.

    Row i holds :math:`q((i+m)T) = \\sum_j A_{ij} p_j` for the periodic control points of eq. (2); bands
    that wrap more than once (``n < p``) add up.
    """
    p = check_degree(degree, odd=True)
    n = check_positive_int(n, "n")
    m = (p + 1) // 2
    symbol = _centred_symbol_exact(p)
    rows = [[Fraction(0)] * n for _ in range(n)]
    for i in range(n):
        for d in range(-(m - 1), m):
            rows[i][(i + d) % n] += symbol[d + m - 1]
    return rows


def periodic_system_matrix(degree: int, n: int) -> npt.NDArray[np.float64]:
    """:math:`\\mathbf{A}_p` of eq. (3) as floats, shape ``(n, n)`` (for checks; the solver is FFT-based)."""
    return np.array([[float(v) for v in row] for row in periodic_system_matrix_exact(degree, n)])


def periodic_control_points(via_points: npt.ArrayLike, degree: int) -> npt.NDArray[np.float64]:
    """Solve :math:`\\mathbf{A}_p \\mathbf{p}^* = \\mathbf{q}^*` (eq. (3)) for periodic control points.

    :math:`\\mathbf{A}_p` is a symmetric circulant, so it is diagonalised by the DFT: its eigenvalues are the
    real, positive (odd p) values of the Euler-Frobenius symbol at the n-th roots of unity and the solve is
    two real FFTs, :math:`O(n \\log n)`, exact up to rounding.

    Parameters
    ----------
    via_points : array_like, shape (n,)
        Via-points :math:`q^*_i`, finite, ``n >= 1``.
    degree : int
        Odd spline degree p (even p is rejected: the system is singular for even n).

    Returns
    -------
    numpy.ndarray, shape (n,)
        Control points :math:`p^*_i`; with them, sample ``(i + m) * N`` of :func:`generate` on the periodic
        repetition equals :math:`q^*_i`.
    """
    p = check_degree(degree, odd=True)
    q = as_finite_vector(via_points, "via_points")
    n = q.size
    m = (p + 1) // 2
    first_column = np.zeros(n)
    for d, value in zip(range(-(m - 1), m), _centred_symbol_exact(p), strict=True):
        first_column[d % n] += float(value)
    eigenvalues = np.fft.rfft(first_column).real  # symmetric circulant: real spectrum
    return np.fft.irfft(np.fft.rfft(q) / eigenvalues, n=n)


# --------------------------------------------------------------------------------------------------------
# The online interpolator H(z), eqs. (4)-(7), Appendix B
# --------------------------------------------------------------------------------------------------------


@lru_cache(maxsize=32)
def stable_roots(degree: int) -> tuple[float, ...]:
    """Roots inside the unit circle of the Euler-Frobenius polynomial :math:`\\sum_d B^p(m+d) z^d`.

    For odd p there are ``m - 1`` of them, real, simple and negative (the others are their reciprocals).
    These are the "α" of Appendix B; the paper calls the quintic's α₁, α₂ "unstable poles" of (5), but its
    formula needs (and gives) the ones inside the unit circle.  Roots from ``numpy.roots`` are polished
    with Newton steps on the exact-coefficient polynomial.
    """
    p = check_degree(degree, odd=True)
    if p == 1:
        return ()
    coefficients = [float(c) for c in _centred_symbol_exact(p)]  # z^0 .. z^(p-1) after shifting by z^(m-1)
    poly = np.polynomial.Polynomial(coefficients)
    dpoly = poly.deriv()
    roots = []
    for root in np.roots(coefficients[::-1]):
        x = float(root.real)
        if abs(x) < 1.0:
            for _ in range(3):
                x -= float(poly(x)) / float(dpoly(x))
            roots.append(x)
    return tuple(sorted(roots, key=abs, reverse=True))


def _h_from_roots(p: int, k: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    """Exact (bi-infinite) impulse response of :math:`1/\\sum_d B^p(m+d) z^d` at integer lags ``k``.

    Residues at the stable roots: :math:`h(k) = \\sum_i \\alpha_i^{|k| + m - 2} / P'(\\alpha_i)` with
    :math:`P(z) = z^{m-1} \\sum_d B^p(m+d) z^d`.
    """
    if p == 1:
        return (k == 0).astype(np.float64)
    m = (p + 1) // 2
    dpoly = np.polynomial.Polynomial([float(c) for c in _centred_symbol_exact(p)]).deriv()
    abs_k = np.abs(k)
    h = np.zeros(k.shape)
    for alpha in stable_roots(p):
        h += alpha ** (abs_k + m - 2) / float(dpoly(alpha))
    return h


def _h_closed_form(p: int, k: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    """Appendix B closed forms for p = 1, 3, 5."""
    abs_k = np.abs(k)
    if p == 1:
        return (k == 0).astype(np.float64)
    if p == 3:
        alpha = -2.0 + math.sqrt(3.0)
        return (1.0 - alpha) / (1.0 + alpha) * alpha**abs_k
    if p == 5:
        u1, u2 = -15.0 + math.sqrt(105.0), -15.0 - math.sqrt(105.0)
        a1, a2 = (0.5 * (2.0 + u + math.sqrt(4.0 * u + u * u)) for u in (u1, u2))
        c1 = a1 * (-1 + a1) * (-1 + a2) ** 2 / ((a1 - a2) * (-1 + a1 * a2) * (1 + a1))
        c2 = a2 * (-1 + a2) * (-1 + a1) ** 2 / ((a2 - a1) * (-1 + a1 * a2) * (1 + a2))
        return c1 * a1**abs_k + c2 * a2**abs_k
    raise ValueError(f"degree must be 1, 3 or 5 for the closed form of Appendix B, got {p}")


def interpolation_fir(
    degree: int, r: int, method: Literal["auto", "closed_form", "roots"] = "auto"
) -> npt.NDArray[np.float64]:
    """FIR approximation :math:`H(z) = \\sum_{k=-r}^{r} h(k) z^{-k}` of the interpolator (eqs. (4)-(6)).

    Parameters
    ----------
    degree : int
        Odd spline degree p.
    r : int
        Half-length, ``r >= 0``; the causal filter of eq. (7) is :math:`z^{-r} H(z)`.
    method : {"auto", "closed_form", "roots"}
        ``closed_form`` uses Appendix B (p = 1, 3, 5 only), ``roots`` the stable Euler-Frobenius roots
        (any odd p); ``auto`` picks the closed form when there is one.

    Returns
    -------
    numpy.ndarray, shape (2r + 1,)
        ``h(-r), ..., h(0), ..., h(r)`` (symmetric).
    """
    p = check_degree(degree, odd=True)
    r = check_positive_int(r, "r", minimum=0)
    k = np.arange(-r, r + 1)
    if method == "roots":
        return _h_from_roots(p, k)
    if method == "closed_form" or (method == "auto" and p in (1, 3, 5)):
        return _h_closed_form(p, k)
    if method == "auto":
        return _h_from_roots(p, k)
    raise ValueError(f"method must be 'auto', 'closed_form' or 'roots', got {method!r}")


@dataclass(frozen=True)
class FirApproximation:
    """How far the truncated :math:`H_r` is from the exact inverse of :math:`\\mathbf{A}_p`.

    Attributes
    ----------
    degree, r : int
        The filter.
    via_point_error : float
        :math:`\\|\\mathbf{A}_p H_r - I\\|_\\infty`: worst-case via-point miss of the spline whose control
        points come from :math:`H_r`, per unit of via-point amplitude.
    control_point_error : float
        :math:`\\sum_{|k|>r} |h(k)| / \\sum_k |h(k)|`: worst-case control-point error relative to the
        worst-case control-point magnitude.
    largest_omitted_ratio : float
        :math:`\\max_{|k|>r} |h(k)| / h(0)`.
    """

    degree: int
    r: int
    via_point_error: float
    control_point_error: float
    largest_omitted_ratio: float


def fir_approximation_error(degree: int, r: int) -> FirApproximation:
    """Error of :func:`interpolation_fir` with half-length ``r`` against the exact interpolation.

    Computed on bi-infinite sequences (the limit of large n).  The periodic circulants of eq. (3) gave the
    same via-point error wherever checked (n = 9 ... 96, the tests compare n = 96 with dense matrices).
    """
    p = check_degree(degree, odd=True)
    r = check_positive_int(r, "r", minimum=0)
    roots = stable_roots(p)
    largest = max((abs(a) for a in roots), default=0.0)
    # Lags until the tail is below 1e-18 of h(0).
    k_max = r + 2 if largest == 0.0 else r + 2 + math.ceil(math.log(1e-18) / math.log(largest))
    k = np.arange(-k_max, k_max + 1)
    h_full = _h_from_roots(p, k)
    inside = np.abs(k) <= r
    h_r = np.where(inside, h_full, 0.0)
    symbol = np.array([float(c) for c in _centred_symbol_exact(p)])
    residual = np.convolve(symbol, h_r)
    residual[residual.size // 2] -= 1.0
    h0 = float(h_full[k_max])
    return FirApproximation(
        degree=p,
        r=r,
        via_point_error=float(np.sum(np.abs(residual))),
        control_point_error=float(np.sum(np.abs(h_full[~inside])) / np.sum(np.abs(h_full))),
        largest_omitted_ratio=float(np.max(np.abs(h_full[~inside])) / h0),
    )


def smallest_r(
    degree: int,
    tolerance: float,
    metric: Literal["via_point", "control_point"] = "via_point",
    r_max: int = 200,
) -> int:
    """Smallest half-length r whose :func:`fir_approximation_error` (``metric``) is <= ``tolerance``."""
    p = check_degree(degree, odd=True)
    if not (isinstance(tolerance, int | float) and math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a finite number > 0, got {tolerance!r}")
    if metric not in ("via_point", "control_point"):
        raise ValueError(f"metric must be 'via_point' or 'control_point', got {metric!r}")
    for r in range(r_max + 1):
        err = fir_approximation_error(p, r)
        value = err.via_point_error if metric == "via_point" else err.control_point_error
        if value <= tolerance:
            return r
    raise ValueError(f"tolerance {tolerance} not reached with r <= r_max = {r_max}")
