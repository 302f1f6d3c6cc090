"""Via-points from a file (CSV/text or TOML), for ``rc-hil trajectory`` and ``rc-hil up``."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from services.rc_trajectory.streamer import default_via_points as default_via_points
from services.rc_trajectory.streamer import via_points_tuple

__all__ = ["default_via_points", "load_via_points", "stroke_check"]


def load_via_points(path: str | Path) -> tuple[float, ...]:
    """Via-points in metres from a file.

    * ``.toml``: ``via_points_m = [...]`` at the top level or in a ``[trajectory]`` table;
    * otherwise CSV/text: numbers separated by commas or new lines; a first line that is not a number
      (a header such as ``position_m``) is skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"via_points file {path} does not exist")
    if path.suffix == ".toml":
        with path.open("rb") as handle:
            document = tomllib.load(handle)
        table = document.get("trajectory", document)
        if "via_points_m" not in table:
            raise ValueError(f"via_points file {path}: no via_points_m array (top level or [trajectory])")
        return via_points_tuple(table["via_points_m"])
    lines = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    values: list[float] = []
    for number, line in enumerate(lines):
        for cell in (c.strip() for c in line.split(",") if c.strip()):
            try:
                values.append(float(cell))
            except ValueError:
                if number == 0:
                    break  # header line
                raise ValueError(
                    f"via_points file {path}, line {number + 1}: {cell!r} is not a number"
                ) from None
    return via_points_tuple(values)


def stroke_check(via_points_m: tuple[float, ...], stroke_m: tuple[float, float]) -> None:
    """Raise ``ValueError`` if a via-point lies outside the stroke."""
    low, high = stroke_m
    via = np.asarray(via_points_m)
    if not (math.isfinite(low) and math.isfinite(high)) or np.any(via < low) or np.any(via > high):
        raise ValueError(f"via_points_m must lie inside the stroke [{low}, {high}] m")
