"""``rc-hil trajectory``: the RC-trajectory streamer as its own process."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import typer

from protocols.cli_options import NodeCli, bad_parameters, node_command
from services.rc_trajectory.node import TrajectoryNodeConfig, default_lookahead_samples, main
from services.rc_trajectory.streamer import StreamerConfig
from services.rc_trajectory.viapoints import default_via_points, load_via_points, stroke_check


@node_command
def trajectory(
    cli: NodeCli,
    via_points: Annotated[
        Path | None,
        typer.Option("--via-points", help="CSV/TOML file of via-points [m] (default: built-in n = 20)."),
    ] = None,
    via_count: Annotated[int, typer.Option("--via-count", help="n of the built-in via-points.")] = 20,
    stroke_min: Annotated[float, typer.Option("--stroke-min", help="Stroke lower end [m].")] = 0.0,
    stroke_max: Annotated[float, typer.Option("--stroke-max", help="Stroke upper end [m].")] = 0.1,
    degree: Annotated[int, typer.Option("--degree", help="Odd B-spline degree p.")] = 3,
    knot_span: Annotated[float, typer.Option("--knot-span", help="Knot span T [s].")] = 0.25,
    ts: Annotated[float, typer.Option("--ts", help="Sample period Ts [s].")] = 5e-4,
    gain: Annotated[float, typer.Option("--gain", help="RC gain Kp (eq. 8).")] = 1.0,
    r: Annotated[
        int, typer.Option("--r", "--fir-half-length", help="FIR interpolator half-length r (eq. 6).")
    ] = 4,
    rc_start_cycle: Annotated[
        int, typer.Option("--rc-start-cycle", "--rc-start", help="Cycle at which RC switches on (paper: 15).")
    ] = 15,
    no_rc: Annotated[bool, typer.Option("--no-rc", help="Never switch RC on (plain B-spline).")] = False,
    divergence_bound: Annotated[
        float, typer.Option("--divergence-bound", help="Via-point error [m] that, growing, is divergence.")
    ] = 0.005,
    divergence_cycles: Annotated[
        int, typer.Option("--divergence-cycles", help="Consecutive cycles of growth for divergence.")
    ] = 3,
    initial_position: Annotated[
        float | None,
        typer.Option("--initial-position", help="Start value [m]; default: the first measured position."),
    ] = None,
    on_divergence: Annotated[
        str, typer.Option("--on-divergence", help="revert (to p*, safe) or freeze the control points.")
    ] = "revert",
    frequency_response: Annotated[
        Path | None,
        typer.Option("--frequency-response", help="omega_rad_s,re,im CSV or .npz of G for the eq. 9 check."),
    ] = None,
    state_file: Annotated[
        Path | None, typer.Option("--state-file", help="JSON file to save/restore the control points.")
    ] = None,
    metres_per_count: Annotated[
        float, typer.Option("--metres-per-count", help="Drive A encoder scale [m/count].")
    ] = 1e-6,
    lookahead_samples: Annotated[
        int | None,
        typer.Option(
            "--lookahead-samples",
            help="Set-points run this many samples ahead of the measurements, sent in batches; from 60 "
            "samples and three feedback record batches (300 at 2 kHz) the feedback is read batched from "
            "its record key. Default: 0.15 s, capped at (n - r - m) N. 0: one set-point per feedback.",
        ),
    ] = None,
) -> None:
    """RC-trajectory streamer: B-spline set-points for motor A, control points learned every period."""
    with bad_parameters():
        stroke = (stroke_min, stroke_max)
        via = load_via_points(via_points) if via_points is not None else default_via_points(via_count, stroke)
        stroke_check(via, stroke)
        streamer = StreamerConfig(
            via_points_m=via,
            degree=degree,
            knot_span_s=knot_span,
            ts_s=ts,
            gain=gain,
            r=r,
            rc_start_cycle=None if no_rc else rc_start_cycle,
            divergence_bound_m=divergence_bound,
            divergence_cycles=divergence_cycles,
            initial_position_m=initial_position,
            on_divergence=on_divergence,  # type: ignore[arg-type]
        )
        lookahead = default_lookahead_samples(streamer) if lookahead_samples is None else lookahead_samples
        config = TrajectoryNodeConfig(
            node=cli.options(),
            streamer=dataclasses.replace(streamer, lookahead_samples=lookahead),
            metres_per_count=metres_per_count,
            frequency_response_file=frequency_response,
            state_file=state_file,
            stroke_m=stroke,
        )
    cli.run(config, main)
