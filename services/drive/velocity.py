"""Velocity estimate from encoder counts, as both drive-owning services compute it."""

from __future__ import annotations

import math

from services.drive.errors import require

__all__ = ["VelocityEstimator"]


class VelocityEstimator:
    """Velocity from encoder counts: backward difference followed by an exact first-order low-pass.

    .. math::

        \\hat v_k = \\hat v_{k-1} + (1 - e^{-\\omega_f T_s})
            \\Big(\\frac{s\\,(n_k - n_{k-1})}{T_s} - \\hat v_{k-1}\\Big)

    with :math:`n_k` the counts and :math:`s` metres per count. The filter is the zero-order-hold
    discretisation of :math:`\\omega_f/(s + \\omega_f)`.

    Parameters
    ----------
    period_s
        Sample period Ts.
    metres_per_count
        Encoder scale.
    cutoff_rad_s
        Filter corner :math:`\\omega_f`; ``math.inf`` gives the raw difference.
    """

    def __init__(self, period_s: float, metres_per_count: float, cutoff_rad_s: float) -> None:
        require(period_s > 0.0, "period_s", "must be > 0")
        require(metres_per_count > 0.0, "metres_per_count", "must be > 0")
        require(cutoff_rad_s > 0.0, "velocity_filter_cutoff_rad_s", "must be > 0")
        self._m_per_count_per_s = metres_per_count / period_s
        self._alpha = 1.0 if math.isinf(cutoff_rad_s) else -math.expm1(-cutoff_rad_s * period_s)
        self._last_counts: int | None = None
        self._last_seq: int | None = None
        self.velocity_m_s = 0.0

    def update(self, position_counts: int, seq: int | None = None) -> float:
        """Take the counts of sample k and return :math:`\\hat v_k` in m/s (0 at the first sample).

        With ``seq`` (the feedback's sample number) the difference is divided by the samples that really
        elapsed, so a lost or skipped feedback does not show as a velocity spike, and a repeated sample
        (same ``seq``) leaves the estimate unchanged.
        """
        elapsed = 1
        if seq is not None and self._last_seq is not None:
            elapsed = seq - self._last_seq
            if elapsed <= 0:
                return self.velocity_m_s
        if self._last_counts is not None:
            raw = (position_counts - self._last_counts) * self._m_per_count_per_s / elapsed
            self.velocity_m_s += self._alpha * (raw - self.velocity_m_s)
        self._last_counts = position_counts
        self._last_seq = seq
        return self.velocity_m_s
