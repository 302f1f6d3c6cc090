"""The one ``rc-hil`` console command; every service registers its subcommand here."""

from __future__ import annotations

from typing import Annotated

import typer

from plant_emulator.cli import emulator as emulator_command
from protocols import router as zenoh_router
from protocols import security
from protocols.keys import RigKeys
from protocols.node import CheckConfigOption, print_config
from services import __version__
from services.bridge.cli import app as bridge_app
from services.controller.cli import controller as controller_command
from services.disturbance.cli import disturbance as disturbance_command
from services.launcher.cli import up as up_command
from services.monitor.cli import monitor as monitor_command
from services.rc_trajectory.cli import trajectory as trajectory_command

app = typer.Typer(
    name="rc-hil",
    help="Zenoh-distributed hardware-in-the-loop repetitive control on B-spline trajectories.",
    no_args_is_help=True,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """Zenoh-distributed hardware-in-the-loop repetitive control on B-spline trajectories."""


@app.command()
def version() -> None:
    """Print the rc-hil version."""
    typer.echo(__version__)


@app.command()
def router(
    listen: Annotated[
        list[str] | None,
        typer.Option("--listen", help="Endpoint to listen on (repeatable); default tcp/127.0.0.1:7447."),
    ] = None,
    config: Annotated[
        str | None,
        typer.Option("--config", help="Zenoh router config file (router.json5 of rc-hil security init)."),
    ] = None,
    check_config: CheckConfigOption = False,
) -> None:
    """Run the embedded Zenoh router (router mode, in Python) until SIGINT/SIGTERM."""
    try:
        settings = zenoh_router.RouterSettings.from_cli(listen, config)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    if check_config:
        print_config(settings.to_dict())
        return
    raise typer.Exit(zenoh_router.main(settings))


app.add_typer(bridge_app, name="bridge")
app.command("monitor")(monitor_command)
app.command("controller")(controller_command)
app.command("disturbance")(disturbance_command)
app.command("emulator")(emulator_command)
app.command("trajectory")(trajectory_command)
app.command("up")(up_command)

security_app = typer.Typer(
    help="Secure deployment: router authentication and access control (docs/security.md).",
    no_args_is_help=True,
)
app.add_typer(security_app, name="security")


@security_app.command("init")
def security_init(
    out: Annotated[str, typer.Option("--out", help="Directory for router.json5 and the credential files.")],
    rig: Annotated[str, typer.Option("--rig", help="Rig name of the keys the ACL covers.")] = "bench",
    listen: Annotated[
        list[str] | None,
        typer.Option("--listen", help="Router endpoint written into router.json5 (repeatable)."),
    ] = None,
    service: Annotated[
        list[str] | None, typer.Option("--service", help="Identity to create (repeatable); default all.")
    ] = None,
    mount_dir: Annotated[
        str | None,
        typer.Option("--mount-dir", help="Where router and services see --out (container mount)."),
    ] = None,
    tls: Annotated[bool, typer.Option("--tls", help="Also generate certs; require mutual TLS.")] = False,
    tls_host: Annotated[
        list[str] | None,
        typer.Option("--tls-host", help="Router host name/IP clients connect to (repeatable, with --tls)."),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing files (new secrets).")] = False,
) -> None:
    """Write fresh random credentials, the router's dictionary and its auth + ACL config."""
    try:
        files = security.write_security_files(
            out,
            RigKeys(rig),
            services=service or tuple(security.Service),
            listen=listen,
            mount_dir=mount_dir,
            tls=tls,
            tls_hosts=tls_host or security.DEFAULT_TLS_HOSTS,
            overwrite=force,
        )
    except (ValueError, FileExistsError) as exc:
        raise typer.BadParameter(str(exc)) from None
    typer.echo(f"router config: {files.router_config}")
    typer.echo(f"router dictionary: {files.dictionary}")
    for user, path in files.credentials.items():
        typer.echo(f"{user}: {security.ENV_CREDENTIALS}={path}")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
