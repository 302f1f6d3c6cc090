"""``rc-hil router``: the embedded Zenoh router (router mode, in Python; no zenohd binary needed)."""

from __future__ import annotations

from typing import Annotated

import typer

from protocols import router as zenoh_router
from protocols.node import CheckConfigOption, print_config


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
