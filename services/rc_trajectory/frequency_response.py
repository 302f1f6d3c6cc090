"""Reading a measured frequency response of the controlled plant (for the eq. (9) prediction at start).

File format (either):

* CSV with the header line ``omega_rad_s,re,im`` and one row per frequency: angular frequency in rad/s,
  real and imaginary part of :math:`G(e^{j\\omega T_s})` (what ``services.controller`` writes);
* ``.npz`` with the arrays ``omega_rad_s``, ``re`` and ``im`` of equal length.

Frequencies must be >= 0 and strictly increasing and reach :math:`\\omega_0 = 2\\pi/T`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

COLUMNS = ("omega_rad_s", "re", "im")


def load_frequency_response(path: str | Path) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.complex128]]:
    """Return ``(omega_rad_s, response)`` from a ``.csv`` or ``.npz`` file in the format above."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"frequency_response file {path} does not exist")
    if path.suffix == ".npz":
        with np.load(path) as data:
            missing = [name for name in COLUMNS if name not in data]
            if missing:
                raise ValueError(f"frequency_response file {path}: missing arrays {missing}")
            omega, re, im = (np.asarray(data[name], dtype=np.float64).ravel() for name in COLUMNS)
    else:
        with path.open() as handle:
            header = handle.readline().strip().lstrip("#").strip()
        if tuple(part.strip() for part in header.split(",")) != COLUMNS:
            raise ValueError(
                f"frequency_response file {path}: header must be 'omega_rad_s,re,im', got {header!r}"
            )
        try:
            table = np.atleast_2d(np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64))
        except ValueError as exc:
            raise ValueError(f"frequency_response file {path}: {exc}") from exc
        if table.shape[1] != 3:
            raise ValueError(f"frequency_response file {path}: expected 3 columns, got {table.shape[1]}")
        omega, re, im = table[:, 0], table[:, 1], table[:, 2]
    if not (omega.shape == re.shape == im.shape) or omega.size == 0:
        raise ValueError(f"frequency_response file {path}: omega_rad_s, re, im must be equal, non-empty")
    if not (np.all(np.isfinite(omega)) and np.all(np.isfinite(re)) and np.all(np.isfinite(im))):
        raise ValueError(f"frequency_response file {path}: values must be finite")
    return omega, re + 1j * im


def save_frequency_response(path: str | Path, omega_rad_s: npt.ArrayLike, response: npt.ArrayLike) -> None:
    """Write ``(omega_rad_s, response)`` as ``.npz`` or CSV (by suffix) in the format above."""
    path = Path(path)
    omega = np.asarray(omega_rad_s, dtype=np.float64)
    g = np.asarray(response, dtype=np.complex128)
    if path.suffix == ".npz":
        np.savez(path, omega_rad_s=omega, re=g.real, im=g.imag)
    else:
        np.savetxt(
            path,
            np.column_stack([omega, g.real, g.imag]),
            delimiter=",",
            header=",".join(COLUMNS),
            comments="",
        )
