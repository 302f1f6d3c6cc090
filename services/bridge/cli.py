"""``rc-hil bridge``: drive bridges, one subcommand per field bus (``linudp`` so far)."""

from __future__ import annotations

import os
from typing import Annotated

import typer

from protocols import Axis
from protocols.cli_options import NodeCli, bad_parameters, node_command
from protocols.exposure import (
    ENV_ALLOW_INSECURE,
    InsecureDriveError,
    allow_insecure_from_env,
    drive_exposure_warning,
)
from protocols.linudp import CURRENT_COMMAND_ID, DRIVE_PORT, MASTER_PORT
from services.bridge.core import BridgeConfig
from services.bridge.endpoint import DriveControl, LinUdpEndpointConfig, LinUdpLinkConfig
from services.bridge.node import BridgeNodeConfig, main

app = typer.Typer(
    name="bridge",
    help="Serve the drive keys of one axis from a real drive (swap for the emulator).",
    no_args_is_help=True,
    add_completion=False,
)


def _command_id(text: str) -> tuple[int, int]:
    """``"0x38:0"`` -> (0x38, 0x0)."""
    try:
        master, sub = (int(part, 0) for part in text.split(":"))
    except ValueError:
        raise typer.BadParameter(f"--current-command-id must look like 0x38:0, got {text!r}") from None
    return master, sub


@app.command()
@node_command
def linudp(
    cli: NodeCli,
    drive_address: Annotated[str, typer.Option("--drive-address", help="Drive IP address or host name.")],
    drive_port: Annotated[int, typer.Option("--drive-port", help="Drive's LinUDP port.")] = DRIVE_PORT,
    master_port: Annotated[
        int, typer.Option("--master-port", help="Local LinUDP master port (0: any free port).")
    ] = MASTER_PORT,
    master_host: Annotated[str, typer.Option("--master-host", help="Local address to bind.")] = "0.0.0.0",
    axis: Annotated[str, typer.Option("--axis", help="Drive keys to serve: A or B.")] = "A",
    ts_us: Annotated[float, typer.Option("--ts-us", help="Requested cycle Ts in microseconds.")] = 500.0,
    timeout_us: Annotated[
        float | None, typer.Option("--timeout-us", help="Per-cycle reply timeout (default: Ts).")
    ] = None,
    command_mode: Annotated[
        str, typer.Option("--command-mode", help="current or position-stream (how the loop closes).")
    ] = "current",
    metres_per_count: Annotated[
        float, typer.Option("--metres-per-count", help="Encoder count of position_counts, in m.")
    ] = 1e-6,
    current_command_id: Annotated[
        str,
        typer.Option("--current-command-id", help="master:sub ID of the drive's current command (assumed)."),
    ] = f"0x{CURRENT_COMMAND_ID[0]:02x}:{CURRENT_COMMAND_ID[1]}",
    demand_current_channel: Annotated[
        int | None,
        typer.Option("--demand-current-channel", help="Monitoring channel 1-4 carrying demand mA."),
    ] = None,
    command_timeout_samples: Annotated[
        int, typer.Option("--command-timeout-samples", help="Cycles without a command before going safe.")
    ] = 20,
    lost_after_samples: Annotated[
        int, typer.Option("--lost-after-samples", help="Unanswered cycles before the drive counts as lost.")
    ] = 10,
    allow_insecure: Annotated[
        bool,
        typer.Option(
            "--allow-insecure",
            help="Serve the drive over unauthenticated Zenoh on a non-loopback endpoint anyway (logged "
            f"as a warning). Env {ENV_ALLOW_INSECURE}=1.",
        ),
    ] = False,
) -> None:
    """Bridge one axis to a LinMot drive over LinUDP V2.

    Over a non-loopback Zenoh endpoint the session must authenticate (the secure overlay) unless
    ``--allow-insecure`` says otherwise: whoever reaches the router could command the drive.
    """
    with bad_parameters():
        mode = DriveControl(command_mode)
        link = LinUdpLinkConfig(
            drive_host=drive_address,
            drive_port=drive_port,
            master_host=master_host,
            master_port=master_port,
            timeout_s=(ts_us if timeout_us is None else timeout_us) * 1e-6,
        )
        config = BridgeNodeConfig(
            endpoint=LinUdpEndpointConfig(
                link=link,
                mode=mode,
                metres_per_count=metres_per_count,
                current_command_id=_command_id(current_command_id),
                demand_current_channel=demand_current_channel,
            ),
            node=cli.options(),
            bridge=BridgeConfig(mode, command_timeout_samples, lost_after_samples),
            axis=Axis(axis.upper()),
            period_s=ts_us * 1e-6,
        )
    try:
        warning = drive_exposure_warning(
            "rc-hil bridge linudp",
            config.node.session_settings(),
            allow_insecure or allow_insecure_from_env(os.environ),
        )
    except InsecureDriveError as exc:
        typer.secho(str(exc), fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    if warning is not None:
        typer.secho(warning, fg=typer.colors.YELLOW, err=True)
    cli.run(config, main)
