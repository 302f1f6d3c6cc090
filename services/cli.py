"""The one ``rc-hil`` console command; every service registers its subcommand here.

Subcommands are imported lazily: a service process imports only its own command's module, so the
controller never pays for Rerun or matplotlib at start-up (about a second per process on two cores).
``rc-hil --help`` imports them all.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

import typer

from protocols.lifetime import ServiceRunningError, bind_to_parent
from protocols.realtime import RealtimeRefusedError
from services import __version__

#: name -> (module, attribute, is a typer group of further subcommands)
SUBCOMMANDS: dict[str, tuple[str, str, bool]] = {
    "up": ("services.launcher.cli", "up", False),
    "router": ("services.router_cli", "router", False),
    "emulator": ("plant_emulator.cli", "emulator", False),
    "controller": ("services.controller.cli", "controller", False),
    "disturbance": ("services.disturbance.cli", "disturbance", False),
    "trajectory": ("services.rc_trajectory.cli", "trajectory", False),
    "monitor": ("services.monitor.cli", "monitor", False),
    "experiment": ("services.experiments.cli", "experiment", False),
    "bandwidth": ("services.experiments.cli", "bandwidth", False),
    "ctl": ("services.operator_cli", "ctl", False),
    "status": ("services.operator_cli", "status", False),
    "bridge": ("services.bridge.cli", "app", True),
    "security": ("services.security_cli", "app", True),
}


def _root() -> None:
    """Zenoh-distributed hardware-in-the-loop repetitive control on B-spline trajectories."""


def version() -> None:
    """Print the rc-hil version."""
    typer.echo(__version__)


def build_app(only: str | None = None) -> typer.Typer:
    """The ``rc-hil`` typer app with every subcommand, or with just ``only`` (faster start-up)."""
    cli = typer.Typer(
        name="rc-hil",
        help="Zenoh-distributed hardware-in-the-loop repetitive control on B-spline trajectories.",
        no_args_is_help=True,
        add_completion=False,
    )
    cli.callback()(_root)
    cli.command("version")(version)
    for name, (module, attribute, group) in SUBCOMMANDS.items():
        if only is not None and name != only:
            continue
        target = getattr(importlib.import_module(module), attribute)
        if group:
            cli.add_typer(target, name=name)
        else:
            cli.command(name)(target)
    return cli


def main(argv: Sequence[str] | None = None) -> None:
    """Console-script entry point."""
    bind_to_parent()  # a service started by rc-hil up stops when the launcher goes, however it goes
    args = list(sys.argv[1:] if argv is None else argv)
    only = args[0] if args and args[0] in SUBCOMMANDS else None
    try:
        build_app(only)(args=args, prog_name="rc-hil")
    except (RealtimeRefusedError, ServiceRunningError) as exc:  # refused before its loop started
        typer.echo(f"rc-hil: {exc}", err=True)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
