"""The one ``rc-hil`` console command; every service registers its subcommand here."""

from __future__ import annotations

from typing import Annotated

import typer

from protocols import router as zenoh_router
from protocols.node import CheckConfigOption, print_config
from services import __version__
from services.bridge.cli import app as bridge_app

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
    check_config: CheckConfigOption = False,
) -> None:
    """Run the embedded Zenoh router (router mode, in Python) until SIGINT/SIGTERM."""
    try:
        settings = zenoh_router.RouterSettings.from_cli(listen)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    if check_config:
        print_config(settings.to_dict())
        return
    raise typer.Exit(zenoh_router.main(settings))


app.add_typer(bridge_app, name="bridge")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
