"""The one ``rc-hil`` console command; every service registers its subcommand here."""

from __future__ import annotations

import typer

from services import __version__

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


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
