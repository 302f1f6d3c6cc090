"""``rc-hil router``: the embedded Zenoh router (router mode, in Python; no zenohd binary needed)."""

from __future__ import annotations

import dataclasses
from typing import Annotated

import typer

from protocols import router as zenoh_router
from protocols.cli_options import CheckConfigOption, bad_parameters, print_config
from protocols.realtime import RealtimeRefusedError, RtPriority


def router(
    listen: Annotated[
        list[str] | None,
        typer.Option("--listen", help="Endpoint to listen on (repeatable); default tcp/127.0.0.1:7447."),
    ] = None,
    connect: Annotated[
        list[str] | None,
        typer.Option(
            "--connect",
            help="Another host's router to link to (router to router; repeatable; retried until it answers).",
        ),
    ] = None,
    config: Annotated[
        str | None,
        typer.Option("--config", help="Zenoh router config file (router.json5 of rc-hil security init)."),
    ] = None,
    rt_priority: Annotated[
        str,
        typer.Option(
            "--rt-priority",
            help="off (default), auto (SCHED_FIFO where permitted) or a base 1..99: the router runs at "
            "base + 2, as high as the services answering a feedback (for a router on the control path).",
        ),
    ] = "off",
    check_config: CheckConfigOption = False,
) -> None:
    """Run the embedded Zenoh router (router mode, in Python) until SIGINT/SIGTERM."""
    with bad_parameters():
        settings = dataclasses.replace(
            zenoh_router.RouterSettings.from_cli(listen, config, connect),
            rt_priority=RtPriority.parse(rt_priority),
        )
    if check_config:
        print_config(settings.to_dict())
        return
    try:
        code = zenoh_router.main(settings)
    except RealtimeRefusedError as exc:
        typer.secho(f"rc-hil router: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    raise typer.Exit(code)
