"""The paper's experiments (§4, Fig. 6, Fig. 8) as in-process runs: a p × T sweep and a Kp study.

Every run plays the whole loop with :func:`services.launcher.inproc.simulate` (the step objects of the
Zenoh services, the default bench unless a ``--config`` file says otherwise) for ``cycles`` complete
trajectory periods, RC switched on at ``rc_start_cycle``, and reduces it to one table row:

- the eq. (9) prediction :math:`|K_p G_{wc} - 1| < 1` over :math:`\\omega \\le \\omega_0 = 2\\pi/T` from the
  measured frequency response of the controlled plant
  (:func:`services.rc_trajectory.repetitive.stability_from_response`), and the per-harmonic RC factor
  :math:`\\max_k \\lambda_k` (:func:`services.experiments.frequency_response.harmonic_convergence`);
- the max via-point error :math:`\\max_i |\\tilde q_i|` of the last cycle before RC, of the cycle after
  15 RC updates (cycle ``rc_start_cycle + 15``), their ratio, and how many RC cycles it took to fall 100×;
- the max inter-sample error :math:`\\max_t |q^*(t) - q(t)|` over the last ``tail_cycles`` cycles;
- whether the run stayed stable (the streamer's divergence detection, or a drive fault it was told of).
"""

from __future__ import annotations

import math
import multiprocessing
import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocols.lifetime import bind_to_parent
from services.experiments.frequency_response import FrequencyResponse, harmonic_convergence
from services.launcher.inproc import InprocSetup, load_setup, simulate
from services.launcher.run_config import RunConfig, Transport
from services.rc_trajectory.repetitive import stability_from_response

__all__ = [
    "DEFAULT_DEGREES",
    "DEFAULT_GAINS",
    "DEFAULT_KNOT_SPANS",
    "RunOutcome",
    "RunSpec",
    "SweepConfig",
    "make_spec",
    "run_spec",
    "run_sweep",
    "sweep_specs",
]

DEFAULT_DEGREES = (1, 3, 5)
DEFAULT_KNOT_SPANS = (0.25, 0.1, 0.05)
DEFAULT_GAINS = (1.0, 0.5, 0.25)
RC_CYCLES_REPORTED = 15
"""The paper's figure of merit: the via-point error after this many RC cycles."""


@dataclass(frozen=True)
class SweepConfig:
    """What ``rc-hil experiment`` runs.

    Parameters
    ----------
    degrees, knot_spans_s
        The p × T sweep (Kp = 1).
    gain_study
        Kp values of the gain study, run at ``gain_degree`` and ``gain_knot_span_s``.
    cycles
        Complete trajectory periods per run (the paper's Fig. 8 shows 40).
    rc_start_cycle
        First cycle with RC (paper: 15).
    tail_cycles
        Cycles at the end over which the inter-sample error is taken ("after convergence").
    ts_s, fir_half_length, config_file, via_points_file, n_via_points
        As for ``rc-hil up``.
    workers
        Worker processes (the runs are independent).
    """

    degrees: tuple[int, ...] = DEFAULT_DEGREES
    knot_spans_s: tuple[float, ...] = DEFAULT_KNOT_SPANS
    gain_study: tuple[float, ...] = DEFAULT_GAINS
    gain_degree: int = 3
    gain_knot_span_s: float = 0.25
    cycles: int = 40
    rc_start_cycle: int = 15
    tail_cycles: int = 5
    ts_s: float = 0.0005
    fir_half_length: int = 4
    config_file: Path | None = None
    via_points_file: Path | None = None
    n_via_points: int = 20
    workers: int = 2

    def __post_init__(self) -> None:
        if self.cycles < 2:
            raise ValueError(f"cycles must be >= 2, got {self.cycles}")
        if not 1 <= self.rc_start_cycle < self.cycles:
            raise ValueError(
                f"rc_start_cycle must be in 1..cycles-1 (a cycle without RC first), got {self.rc_start_cycle}"
            )
        if not 1 <= self.tail_cycles <= self.cycles:
            raise ValueError(f"tail_cycles must be in 1..cycles, got {self.tail_cycles}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if not self.degrees or not self.knot_spans_s:
            raise ValueError("degrees and knot_spans_s must not be empty")

    def run_config(self, degree: int, knot_span_s: float, gain: float, out_dir: Path) -> RunConfig:
        """The :class:`RunConfig` of one run (for :func:`services.launcher.inproc.load_setup`)."""
        return RunConfig(
            out_dir=out_dir,
            transport=Transport.INPROC,
            cycles=self.cycles,
            degree=degree,
            knot_span_s=knot_span_s,
            ts_s=self.ts_s,
            gain=gain,
            rc_start_cycle=self.rc_start_cycle,
            fir_half_length=self.fir_half_length,
            via_points_file=self.via_points_file,
            config_file=self.config_file,
            n_via_points=self.n_via_points,
        )


@dataclass(frozen=True)
class RunSpec:
    """One run of the sweep: its trajectory parameters and the step objects' configurations."""

    degree: int
    knot_span_s: float
    gain: float
    setup: InprocSetup
    cycles: int
    rc_start_cycle: int
    tail_cycles: int
    study: str  # "sweep" or "gain"

    @property
    def samples(self) -> int:
        """Samples for ``cycles`` complete periods: period c ends ``m`` knots after its last via-point."""
        s = self.setup.streamer
        return (self.cycles * s.n + s.knot_delay) * s.samples_per_knot


@dataclass
class RunOutcome:
    """One row of the experiment table plus the signals its figures need (SI units)."""

    degree: int
    knot_span_s: float
    gain: float
    study: str
    omega0_rad_s: float
    eq9_margin: float | None
    eq9_stable: bool | None
    harmonic_factor_max: float | None
    via_error_before_rc_m: float
    via_error_after_rc_m: float | None
    reduction_factor: float | None
    rc_cycles_to_100x: int | None
    intersample_error_max_m: float
    final_via_error_max_m: float
    stable_by_run: bool
    stability_reason: str
    samples: int
    samples_per_s: float
    via_error_max_m: list[float] = field(default_factory=list)
    intersample_by_cycle_m: list[float] = field(default_factory=list)
    knot_cycle: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    knot_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    knot_error_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # Cycle rc_start - 1 (without RC) and the last cycle (with RC): reference and position, (n N,).
    cycle_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reference_without_rc_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    position_without_rc_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reference_with_rc_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    position_with_rc_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    via_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    via_points_m: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def row(self) -> dict[str, Any]:
        """The table row (JSON-ready scalars; per-cycle series included, arrays left out)."""
        out = {}
        for key, value in asdict(self).items():
            if isinstance(value, np.ndarray):
                continue
            out[key] = value
        return out


def sweep_specs(config: SweepConfig, out_dir: Path) -> list[RunSpec]:
    """The runs of a sweep: p × T at Kp = 1, then the gain study (its Kp = 1 run is the sweep's if there)."""
    pairs: list[tuple[int, float, float, str]] = [
        (p, t, 1.0, "sweep") for t in config.knot_spans_s for p in config.degrees
    ]
    for gain in config.gain_study:
        key = (config.gain_degree, config.gain_knot_span_s, gain)
        if not any((p, t, g) == key for p, t, g, _ in pairs):
            pairs.append((*key, "gain"))
    return [make_spec(config, p, t, g, study, out_dir) for p, t, g, study in pairs]


def make_spec(
    config: SweepConfig, degree: int, knot_span_s: float, gain: float, study: str, out_dir: Path
) -> RunSpec:
    """One run of ``config``'s kind (bench, cycles, RC start) at (p, T, Kp)."""
    return RunSpec(
        degree=degree,
        knot_span_s=knot_span_s,
        gain=gain,
        setup=load_setup(config.run_config(degree, knot_span_s, gain, out_dir)),
        cycles=config.cycles,
        rc_start_cycle=config.rc_start_cycle,
        tail_cycles=config.tail_cycles,
        study=study,
    )


def run_spec(spec: RunSpec, response: FrequencyResponse | None = None) -> RunOutcome:
    """Play one run and reduce it (see the module docstring)."""
    result = simulate(spec.setup, spec.samples)
    s = spec.setup.streamer
    by_cycle = {frame.cycle: frame for frame in result.cycles}
    via = [by_cycle[c].via_error_max_m for c in sorted(by_cycle)]
    intersample = [by_cycle[c].intersample_error_max_m for c in sorted(by_cycle)]
    start = spec.rc_start_cycle
    before = by_cycle[start - 1].via_error_max_m
    after_cycle = start + RC_CYCLES_REPORTED
    after = by_cycle[after_cycle].via_error_max_m if after_cycle in by_cycle else None
    to_100x = next(
        (c - start for c in sorted(by_cycle) if c >= start and by_cycle[c].via_error_max_m <= before / 100.0),
        None,
    )
    tail = [by_cycle[c].intersample_error_max_m for c in sorted(by_cycle)[-spec.tail_cycles :]]
    unstable = [frame for frame in result.cycles if not frame.stable]
    reason = unstable[0].reason if unstable else result.unstable_reason

    omega0 = 2.0 * math.pi / spec.knot_span_s
    margin = verdict = factor = None
    if response is not None:
        report = stability_from_response(response.omega_rad_s, response.response, spec.knot_span_s, spec.gain)
        margin, verdict = float(report.margin), bool(report.stable)
        factor = float(
            np.max(
                harmonic_convergence(
                    response.omega_rad_s, response.response, spec.knot_span_s, spec.degree, s.n, spec.gain
                )
            )
        )

    n_per, m, n = s.samples_per_knot, s.knot_delay, s.n
    period = n * n_per

    def window(cycle: int) -> slice:
        first = (cycle * n + m) * n_per
        return slice(first, first + period)

    trace = result.trace
    without, with_rc = window(start - 1), window(spec.cycles - 1)
    return RunOutcome(
        degree=spec.degree,
        knot_span_s=spec.knot_span_s,
        gain=spec.gain,
        study=spec.study,
        omega0_rad_s=omega0,
        eq9_margin=margin,
        eq9_stable=verdict,
        harmonic_factor_max=factor,
        via_error_before_rc_m=before,
        via_error_after_rc_m=after,
        reduction_factor=None if after is None or after == 0.0 else before / after,
        rc_cycles_to_100x=to_100x,
        intersample_error_max_m=max(tail),
        final_via_error_max_m=via[-1],
        stable_by_run=not unstable and not result.unstable_reason,
        stability_reason=reason,
        samples=result.samples,
        samples_per_s=result.samples_per_s,
        via_error_max_m=via,
        intersample_by_cycle_m=intersample,
        knot_cycle=trace.knot_cycle,
        knot_index=trace.knot_index,
        knot_error_m=trace.knot_error_m,
        cycle_time_s=np.arange(period) * spec.setup.emulator.period_s,
        reference_without_rc_m=trace.setpoint_m[without].copy(),
        position_without_rc_m=trace.position_m[without].copy(),
        reference_with_rc_m=trace.setpoint_m[with_rc].copy(),
        position_with_rc_m=trace.position_m[with_rc].copy(),
        via_time_s=np.arange(n) * s.knot_span_s,
        via_points_m=np.asarray(s.via_points_m),
    )


def _run(args: tuple[RunSpec, FrequencyResponse | None]) -> RunOutcome:
    return run_spec(*args)


def run_sweep(
    specs: Sequence[RunSpec],
    response: FrequencyResponse | None,
    workers: int = 2,
    on_done: Callable[[RunOutcome], None] | None = None,
) -> list[RunOutcome]:
    """Run every spec (longest first over ``workers`` processes); outcomes in the order of ``specs``."""
    order = sorted(range(len(specs)), key=lambda i: -specs[i].samples)
    outcomes: dict[int, RunOutcome] = {}
    jobs: Iterable[RunOutcome]
    if workers == 1 or len(specs) == 1:
        jobs = (run_spec(specs[i], response) for i in order)
        for i, outcome in zip(order, jobs, strict=True):
            outcomes[i] = outcome
            if on_done is not None:
                on_done(outcome)
    else:
        # spawn: a clean interpreter per worker (no inherited threads or locks from the parent). Each
        # worker is bound to this process: it stops when the sweep's process dies, however it dies.
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=workers,
            mp_context=context,
            initializer=bind_to_parent,
            initargs=(os.getpid(),),
        ) as pool:
            futures = {pool.submit(_run, (specs[i], response)): i for i in order}
            for future in as_completed(futures):
                outcome = future.result()
                outcomes[futures[future]] = outcome
                if on_done is not None:
                    on_done(outcome)
    return [outcomes[i] for i in range(len(specs))]
