"""``rc-hil bandwidth``: the controlled plant's frequency response G(e^{jωTs}) measured through the loop.

Stepped sines (:func:`services.experiments.frequency_response.measure_frequency_response`) through the
in-process loop of the run's bench, controller and load (:class:`EmulatedBenchLoop`: the same step objects
and sample timing as ``rc-hil up``), set-point of sample k in, measured position of sample k out. The
result is written in the file format the trajectory service loads for its eq. (9) prediction
(``--frequency-response``: CSV ``omega_rad_s,re,im`` or ``.npz``), and ω_c is where |G| has fallen 3 dB.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.experiments.frequency_response import FrequencyResponse, default_omegas, measure_emulated_bench
from services.launcher.inproc import InprocSetup, load_setup
from services.launcher.run_config import RunConfig, Transport

__all__ = ["DEFAULT_COUNT", "DEFAULT_HIGH_RAD_S", "DEFAULT_LOW_RAD_S", "measure_bandwidth", "setup_for"]

DEFAULT_LOW_RAD_S = 2.0
DEFAULT_HIGH_RAD_S = 400.0  # above ω0 = 2π/T of the smallest knot span of the sweep (125.7 rad/s)
DEFAULT_COUNT = 32


def setup_for(config_file: Path | None, ts_s: float) -> InprocSetup:
    """Bench, controller and load configurations as ``rc-hil up --config FILE --ts TS`` would use them."""
    return load_setup(
        RunConfig(out_dir=Path("."), transport=Transport.INPROC, ts_s=ts_s, config_file=config_file)
    )


def measure_bandwidth(
    setup: InprocSetup,
    omegas_rad_s: np.ndarray | None = None,
    amplitude_m: float = 0.005,
    offset_m: float = 0.05,
) -> FrequencyResponse:
    """Measure :math:`G(e^{j\\omega T_s})` of the controlled plant of ``setup`` (module docstring).

    Parameters
    ----------
    setup
        The run's step-object configurations (the trajectory part is not used).
    omegas_rad_s
        Excitation frequencies, shape ``(m,)``; default 32 log-spaced from 2 to 400 rad/s.
    amplitude_m, offset_m
        Sine amplitude and centre (inside the stroke; small enough to stay below the current limit).
    """
    omegas = (
        default_omegas(DEFAULT_LOW_RAD_S, DEFAULT_HIGH_RAD_S, DEFAULT_COUNT)
        if omegas_rad_s is None
        else omegas_rad_s
    )
    return measure_emulated_bench(
        setup.emulator,
        setup.controller,
        setup.disturbance,
        omegas,
        amplitude_m=amplitude_m,
        offset_m=offset_m,
    )
