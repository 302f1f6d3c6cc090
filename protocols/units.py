"""Unit conversions that cross the wire: encoder counts <-> metres with an explicit scale."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocols.frames import I32_MAX, I32_MIN

__all__ = ["EncoderScale"]


@dataclass(frozen=True, slots=True)
class EncoderScale:
    """Linear encoder scale of one axis; the scale comes from configuration, never a guess.

    Parameters
    ----------
    metres_per_count
        Length of one encoder count in metres (a LinMot linear motor's position resolution is typically
        1 µm per count, i.e. ``1e-6``). Must be finite and > 0.

    Notes
    -----
    .. math:: x_m = c \\, s, \\qquad c = \\operatorname{round}(x_m / s)

    with :math:`s` = ``metres_per_count``; counts are the drive frames' i32 ``position_counts``.
    """

    metres_per_count: float

    def __post_init__(self) -> None:
        value = self.metres_per_count
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"metres_per_count must be a number, got {value!r}")
        if not math.isfinite(value) or value <= 0.0:
            raise ValueError(f"metres_per_count must be finite and > 0, got {value!r}")
        object.__setattr__(self, "metres_per_count", float(value))

    def to_metres(self, counts: int) -> float:
        """Position in metres of ``counts`` encoder counts."""
        return counts * self.metres_per_count

    def to_metres_list(self, counts: npt.NDArray[np.integer]) -> list[float]:
        """:meth:`to_metres` of each count of a column (a record batch's), as Python floats: the same
        values, since an i32 converts to a float64 exactly before the one multiplication."""
        return (counts * self.metres_per_count).tolist()  # type: ignore[no-any-return]

    def to_counts(self, position_m: float) -> int:
        """Nearest encoder count of ``position_m`` (round half to even).

        Raises
        ------
        ValueError
            If ``position_m`` is not finite or falls outside the i32 range of the wire field.
        """
        if not math.isfinite(position_m):
            raise ValueError(f"position_m must be finite, got {position_m!r}")
        counts = round(position_m / self.metres_per_count)
        if counts < I32_MIN or counts > I32_MAX:
            raise ValueError(
                f"position_m={position_m!r} is {counts} counts, outside the i32 range of position_counts"
            )
        return counts

    @property
    def max_position_m(self) -> float:
        """Largest position representable in an i32 count."""
        return I32_MAX * self.metres_per_count
