"""``rc-hil disturbance``: the load played by motor B as its own process."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from protocols.cli_options import NodeCli, bad_parameters, node_command
from services.disturbance.node import DisturbanceNodeConfig, main
from services.disturbance.settings import disturbance_config
from services.drive.settings import bench_from_document, period_ns_of, read_document


@node_command
def disturbance(
    cli: NodeCli,
    config_file: Annotated[
        Path | None,
        typer.Option("--config", help="TOML file: bench tables, [disturbance] and [disturbance.load]."),
    ] = None,
    load: Annotated[
        str | None, typer.Option("--load", help="Load model: spring_damper (default), constant, periodic.")
    ] = None,
    stiffness: Annotated[
        float | None, typer.Option("--stiffness", help="spring_damper: k [N/m] (default 500).")
    ] = None,
    damping: Annotated[
        float | None, typer.Option("--damping", help="spring_damper: c [N·s/m] (default 100).")
    ] = None,
    rest_position: Annotated[
        float | None, typer.Option("--rest-position", help="spring_damper: relaxed position [m] (0).")
    ] = None,
    force: Annotated[float | None, typer.Option("--force", help="constant: force [N], + toward +q.")] = None,
    amplitude: Annotated[float | None, typer.Option("--amplitude", help="periodic: amplitude [N].")] = None,
    offset: Annotated[float | None, typer.Option("--offset", help="periodic: mean force [N].")] = None,
    phase: Annotated[float | None, typer.Option("--phase", help="periodic: phase at sample 0 [rad].")] = None,
    via_points: Annotated[
        int | None, typer.Option("--via-points", help="periodic: trajectory via-points n (period n·T).")
    ] = None,
    knot_span: Annotated[
        float | None, typer.Option("--knot-span", help="periodic: trajectory knot span T [s].")
    ] = None,
    velocity_filter_cutoff: Annotated[
        float | None,
        typer.Option("--velocity-filter-cutoff", help="Velocity estimate filter corner [rad/s] (2000)."),
    ] = None,
    ts: Annotated[
        float | None, typer.Option("--ts", help="Sample period Ts [s] (default: the bench's, 0.0005).")
    ] = None,
    acknowledge_fault: Annotated[
        bool, typer.Option("--acknowledge-fault", help="Acknowledge a latched drive fault found at start.")
    ] = False,
) -> None:
    """Load motor B: spring-damper F = -k q - c q' (paper §4) or a constant / periodic force."""
    with bad_parameters():
        document = read_document(config_file)
        load_values = {
            "model": load,
            "stiffness_n_per_m": stiffness,
            "damping_n_s_per_m": damping,
            "rest_position_m": rest_position,
            "value_n": force,
            "amplitude_n": amplitude,
            "offset_n": offset,
            "phase_rad": phase,
            "via_points": via_points,
            "knot_span_s": knot_span,
        }
        config = DisturbanceNodeConfig(
            node=cli.options(),
            disturbance=disturbance_config(
                bench_from_document(document),
                document,
                load_values,
                velocity_filter_cutoff_rad_s=velocity_filter_cutoff,
                period_ns=period_ns_of(ts),
            ),
            acknowledge_fault=acknowledge_fault,
        )
    cli.run(config, main)
