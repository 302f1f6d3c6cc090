"""``rc-hil controller``: the position controller of motor A as its own process."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from protocols.cli_options import NodeCli, bad_parameters, node_command
from protocols.errors import ConfigError
from services.controller.node import ControllerNodeConfig, main
from services.controller.settings import controller_config
from services.drive.settings import bench_from_document, period_ns_of, read_document


@node_command
def controller(
    cli: NodeCli,
    mode: Annotated[
        str, typer.Option("--mode", help="realtime (newest set-point) or lockstep (wait for set-point k).")
    ] = "realtime",
    config_file: Annotated[
        Path | None, typer.Option("--config", help="TOML file: bench tables and a [controller] table.")
    ] = None,
    position_gain: Annotated[
        float | None, typer.Option("--position-gain", help="Position-loop gain Kq [1/s] (default 88).")
    ] = None,
    velocity_gain: Annotated[
        float | None, typer.Option("--velocity-gain", help="Velocity-loop gain Kv [A·s/m] (default 5).")
    ] = None,
    integral: Annotated[
        bool | None,
        typer.Option("--integral/--no-integral", help="Velocity-loop integral term (off: paper fn. 1)."),
    ] = None,
    integral_time: Annotated[
        float | None, typer.Option("--integral-time", help="Integral time Ti [s] when --integral.")
    ] = None,
    velocity_feedforward: Annotated[
        float | None, typer.Option("--velocity-feedforward", help="Set-point velocity feed-forward 0..1.")
    ] = None,
    current_limit_ma: Annotated[
        int | None, typer.Option("--current-limit-ma", help="Demand-current limit (default: drive peak).")
    ] = None,
    setpoint_timeout_samples: Annotated[
        int | None,
        typer.Option("--setpoint-timeout-samples", help="Samples without set-points before a quick stop."),
    ] = None,
    velocity_filter_cutoff: Annotated[
        float | None,
        typer.Option("--velocity-filter-cutoff", help="Velocity estimate filter corner [rad/s] (100)."),
    ] = None,
    ts: Annotated[
        float | None, typer.Option("--ts", help="Sample period Ts [s] (default: the bench's, 0.0005).")
    ] = None,
    lockstep: Annotated[bool, typer.Option("--lockstep", help="Same as --mode lockstep.")] = False,
    lockstep_timeout: Annotated[
        float, typer.Option("--lockstep-timeout", help="Lockstep: longest wait for one set-point [s].")
    ] = 0.5,
    acknowledge_fault: Annotated[
        bool, typer.Option("--acknowledge-fault", help="Acknowledge a latched drive fault found at start.")
    ] = False,
    law: Annotated[
        str,
        typer.Option(
            "--law", help="cascade (demand current) or position-stream (set-point to the drive's own loop)."
        ),
    ] = "cascade",
) -> None:
    """Position controller of motor A (P position / PI velocity cascade, integral off by default)."""
    with bad_parameters():
        if mode not in ("realtime", "lockstep"):
            raise ConfigError(f"mode: expected realtime or lockstep, got {mode!r}")
        if lockstep:
            mode = "lockstep"
        document = read_document(config_file)
        config = ControllerNodeConfig(
            node=cli.options(),
            controller=controller_config(
                bench_from_document(document),
                document,
                position_gain_1_s=position_gain,
                velocity_gain_a_s_per_m=velocity_gain,
                integral_enabled=integral,
                integral_time_s=integral_time,
                velocity_feedforward=velocity_feedforward,
                current_limit_ma=current_limit_ma,
                setpoint_timeout_samples=setpoint_timeout_samples,
                velocity_filter_cutoff_rad_s=velocity_filter_cutoff,
                period_ns=period_ns_of(ts),
            ),
            lockstep=mode == "lockstep",
            lockstep_timeout_s=lockstep_timeout,
            acknowledge_fault=acknowledge_fault,
            law=law,
        )
    cli.run(config, main)
