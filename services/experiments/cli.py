"""``rc-hil experiment`` and ``rc-hil bandwidth``: command-line parsing; the work is in the modules."""

from __future__ import annotations

import datetime as dt
import json
import time
from pathlib import Path
from typing import Annotated

import typer

from protocols.cli_options import bad_parameters
from services.experiments.bandwidth import (
    DEFAULT_COUNT,
    DEFAULT_HIGH_RAD_S,
    DEFAULT_LOW_RAD_S,
    measure_bandwidth,
    setup_for,
)
from services.experiments.frequency_response import FrequencyResponse, default_omegas
from services.experiments.report import markdown_table, write_figures, write_table
from services.experiments.scripted import run_operator_experiment
from services.experiments.sweep import (
    DEFAULT_DEGREES,
    DEFAULT_GAINS,
    DEFAULT_KNOT_SPANS,
    RunOutcome,
    SweepConfig,
    run_sweep,
    sweep_specs,
)

FREQUENCY_RESPONSE_FILE = "frequency_response.csv"


def _default_out(prefix: str) -> Path:
    return Path("runs") / f"{prefix}-{dt.datetime.now(dt.UTC).strftime('%Y%m%d-%H%M%S')}"


def experiment(
    out: Annotated[
        Path | None, typer.Option("--out", help="Directory (default runs/experiment-<ts>).")
    ] = None,
    degree: Annotated[
        list[int] | None, typer.Option("--degree", help="B-spline degrees p of the sweep (repeatable).")
    ] = None,
    knot_span: Annotated[
        list[float] | None, typer.Option("--knot-span", help="Knot spans T [s] of the sweep (repeatable).")
    ] = None,
    gain: Annotated[
        list[float] | None, typer.Option("--gain", help="Kp values of the gain study (repeatable).")
    ] = None,
    gain_degree: Annotated[int, typer.Option("--gain-degree", help="p of the gain study.")] = 3,
    gain_knot_span: Annotated[
        float, typer.Option("--gain-knot-span", help="T [s] of the gain study.")
    ] = 0.25,
    cycles: Annotated[int, typer.Option("--cycles", help="Complete periods per run.")] = 40,
    rc_start: Annotated[int, typer.Option("--rc-start", help="First cycle with RC.")] = 15,
    ts: Annotated[float, typer.Option("--ts", help="Sample period Ts [s].")] = 0.0005,
    config: Annotated[
        Path | None, typer.Option("--config", help="TOML file for the bench, controller and load.")
    ] = None,
    via_points: Annotated[Path | None, typer.Option("--via-points", help="CSV/TOML via-points [m].")] = None,
    frequency_response: Annotated[
        Path | None,
        typer.Option("--frequency-response", help="Use this G file for eq. 9 instead of measuring it."),
    ] = None,
    workers: Annotated[int, typer.Option("--workers", help="Worker processes.")] = 2,
) -> None:
    """The paper's experiments in process: p × T sweep and Kp study; table, Fig. 6 / Fig. 8 figures."""
    out_dir = out if out is not None else _default_out("experiment")
    with bad_parameters():
        sweep = SweepConfig(
            degrees=tuple(degree or DEFAULT_DEGREES),
            knot_spans_s=tuple(knot_span or DEFAULT_KNOT_SPANS),
            gain_study=tuple(gain or DEFAULT_GAINS),
            gain_degree=gain_degree,
            gain_knot_span_s=gain_knot_span,
            cycles=cycles,
            rc_start_cycle=rc_start,
            ts_s=ts,
            config_file=config,
            via_points_file=via_points,
            workers=workers,
        )
        specs = sweep_specs(sweep, out_dir)
        response = (
            FrequencyResponse.load(frequency_response)
            if frequency_response is not None
            else measure_bandwidth(specs[0].setup)
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    response.save(out_dir / FREQUENCY_RESPONSE_FILE)
    omega_c = response.omega_c_rad_s
    typer.echo(f"controlled plant: omega_c = {omega_c if omega_c is None else round(omega_c, 1)} rad/s")
    total = sum(s.samples for s in specs)
    typer.echo(f"{len(specs)} runs, {total:,} samples, {workers} worker(s) ...")
    started = time.perf_counter()

    def done(o: RunOutcome) -> None:
        state = "stable" if o.stable_by_run else "UNSTABLE"
        via = f"{o.via_error_before_rc_m * 1e6:.0f} -> {o.final_via_error_max_m * 1e6:.1f} um"
        rate = f"{o.samples_per_s:,.0f} samples/s"
        typer.echo(f"  p={o.degree} T={o.knot_span_s:g} Kp={o.gain:g}: via error {via}, {state} ({rate})")

    outcomes = run_sweep(specs, response, workers=sweep.workers, on_done=done)
    wall_s = time.perf_counter() - started
    meta = {
        "command": "rc-hil experiment",
        "sweep": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(sweep).items()},
        "inproc": specs[0].setup.as_dict(),
        "wall_s": wall_s,
        "samples": total,
    }
    write_table(outcomes, out_dir, meta, omega_c)
    figures = write_figures(outcomes, out_dir, sweep.rc_start_cycle)
    typer.echo(markdown_table(outcomes, omega_c))
    # The operator's experiment: RC on, off, on again with a lower Kp, at the gain study's p and T.
    operator = run_operator_experiment(sweep.run_config(gain_degree, gain_knot_span, 1.0, out_dir), out_dir)
    steps = ", ".join(f"{c['command']} {c['args']} at {c['effective_cycle']}" for c in operator.commands)
    errors = " ".join(f"{e * 1e6:.0f}" for e in operator.via_error_max_m)
    typer.echo(f"operator's script ({steps}): via error per cycle [um] {errors}")
    figures = [*figures, operator.files[-1]]
    typer.echo(f"{total:,} samples in {wall_s:.1f} s; results and {len(figures)} figures in {out_dir}")


def bandwidth(
    out: Annotated[
        Path, typer.Option("--out", help="Frequency-response file to write (.csv or .npz).")
    ] = Path(FREQUENCY_RESPONSE_FILE),
    config: Annotated[
        Path | None, typer.Option("--config", help="TOML file for the bench, controller and load.")
    ] = None,
    ts: Annotated[float, typer.Option("--ts", help="Sample period Ts [s].")] = 0.0005,
    low: Annotated[float, typer.Option("--low", help="Lowest frequency [rad/s].")] = DEFAULT_LOW_RAD_S,
    high: Annotated[float, typer.Option("--high", help="Highest frequency [rad/s].")] = DEFAULT_HIGH_RAD_S,
    count: Annotated[int, typer.Option("--count", help="Frequencies (log-spaced).")] = DEFAULT_COUNT,
    amplitude: Annotated[float, typer.Option("--amplitude", help="Sine amplitude [m].")] = 0.005,
) -> None:
    """Measure the controlled plant's frequency response (stepped sines), write it, report omega_c."""
    with bad_parameters():
        setup = setup_for(config, ts)
        response = measure_bandwidth(setup, default_omegas(low, high, count), amplitude_m=amplitude)
    out.parent.mkdir(parents=True, exist_ok=True)
    response.save(out)
    omega_c = response.omega_c_rad_s
    typer.echo(
        json.dumps(
            {
                "omega_c_rad_s": omega_c,
                "static_gain": float(abs(response.response[0])),
                "peak_gain_ratio": float(max(abs(response.response)) / abs(response.response[0])),
                "file": str(out),
            }
        )
    )
