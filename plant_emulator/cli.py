"""``rc-hil emulator``: command-line parsing only; the node is :func:`plant_emulator.node.main`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from protocols.cli_options import NodeCli, bad_parameters, node_command
from protocols.keys import Axis
from protocols.node import NodeOptions

from .config import ConfigError, EmulatorConfig, load_config
from .node import EmulatorNodeConfig, TimingMode, config_with_period, main


def build_config(
    *,
    mode: str = TimingMode.REALTIME.value,
    ts_s: float | None = None,
    config_file: Path | None = None,
    samples: int | None = None,
    duration_s: float | None = None,
    startup_timeout_s: float = 30.0,
    node: NodeOptions | None = None,
    command_mode: str = "current",
    linudp_port_a: int | None = None,
    linudp_port_b: int | None = None,
    linudp_host: str = "127.0.0.1",
) -> EmulatorNodeConfig:
    """Validate command-line values into an :class:`EmulatorNodeConfig` (raises ``ConfigError``).

    ``--ts`` overrides the file's ``period_ns``; ``--duration`` is rounded up to whole samples.
    ``linudp_port_a``/``_b`` serve that drive over LinUDP V2 instead of Zenoh (real time only).
    """
    try:
        run_mode = TimingMode(mode)
    except ValueError:
        raise ConfigError(f"mode: must be 'realtime' or 'lockstep', got {mode!r}") from None
    emulator = load_config(config_file) if config_file is not None else EmulatorConfig()
    emulator = config_with_period(emulator, ts_s)
    if samples is not None and duration_s is not None:
        raise ConfigError("samples/duration: give at most one of --samples and --duration")
    if duration_s is not None:
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ConfigError(f"duration: must be a positive number of seconds, got {duration_s!r}")
        samples = math.ceil(duration_s / emulator.period_s - 1e-9)
    return EmulatorNodeConfig(
        emulator=emulator,
        node=node or NodeOptions(),
        mode=run_mode,
        samples=samples,
        startup_timeout_s=startup_timeout_s,
        command_mode=command_mode,
        linudp_ports={
            axis: port
            for axis, port in ((Axis.A, linudp_port_a), (Axis.B, linudp_port_b))
            if port is not None
        },
        linudp_host=linudp_host,
    )


@node_command
def emulator(
    cli: NodeCli,
    mode: Annotated[str, typer.Option("--mode", help="Timing: realtime or lockstep.")] = "realtime",
    ts: Annotated[
        float | None, typer.Option("--ts", help="Sample period Ts in seconds (default 0.0005 or the file's).")
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="TOML file overriding the bench defaults.")
    ] = None,
    samples: Annotated[
        int | None, typer.Option("--samples", help="Publish this many samples, then exit (default: forever).")
    ] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Run this many seconds of samples, then exit.")
    ] = None,
    startup_timeout: Annotated[
        float, typer.Option("--startup-timeout", help="Lockstep: longest wait (s) for the first commands.")
    ] = 30.0,
    command_mode: Annotated[
        str,
        typer.Option(
            "--command-mode", help="current, or position-stream (drive A runs its own position loop)."
        ),
    ] = "current",
    linudp_port_a: Annotated[
        int | None, typer.Option("--linudp-port-a", help="Serve drive A over LinUDP V2 on this UDP port.")
    ] = None,
    linudp_port_b: Annotated[
        int | None, typer.Option("--linudp-port-b", help="Serve drive B over LinUDP V2 on this UDP port.")
    ] = None,
    linudp_host: Annotated[
        str, typer.Option("--linudp-host", help="Address the LinUDP face binds.")
    ] = "127.0.0.1",
) -> None:
    """Emulate the bench: two LinMot-style drives on one rigid axis, feedback every Ts."""
    with bad_parameters():
        node_config = build_config(
            mode=mode,
            ts_s=ts,
            config_file=config,
            samples=samples,
            duration_s=duration,
            startup_timeout_s=startup_timeout,
            node=cli.options(),
            command_mode=command_mode,
            linudp_port_a=linudp_port_a,
            linudp_port_b=linudp_port_b,
            linudp_host=linudp_host,
        )
    cli.run(node_config, main)
