"""The command-line options every node shares, declared once, and ``--check-config``'s printer.

The node runtime (:mod:`protocols.node`) imports no ``typer``; only the ``cli.py`` modules import this
module. A node command takes the common options with :func:`node_command`::

    @node_command
    def controller(mode: ..., cli: NodeCli) -> None:
        node = cli.options()  # NodeOptions, or ValueError naming the bad option
        if cli.check_config: ...

and the command line gets ``--rig --connect --listen --zenoh-mode --rt-priority --check-config`` after its
own options. A command with only some of them uses the ``...Option`` aliases. Its body ends alike::

    with bad_parameters():  # a ValueError while building the configuration is a usage error
        config = ...
    cli.run(config, main)  # --check-config prints it, else main(config) is the exit code
"""

from __future__ import annotations

import functools
import inspect
import json
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Annotated, Any, Protocol, TypeVar

import typer

from protocols.keys import DEFAULT_RIG
from protocols.node import NodeOptions

__all__ = [
    "CheckConfigOption",
    "ConnectOption",
    "ListenOption",
    "NodeCli",
    "RigOption",
    "RtPriorityOption",
    "ZenohModeOption",
    "bad_parameters",
    "node_command",
    "print_config",
]

RigOption = Annotated[str, typer.Option("--rig", help="Rig name: every key lives under hil/{rig}/.")]
ConnectOption = Annotated[
    list[str] | None,
    typer.Option(
        "--connect",
        help="Zenoh endpoint to connect to (repeatable). Env RC_HIL_CONNECT; default tcp/127.0.0.1:7447.",
    ),
]
ListenOption = Annotated[
    list[str] | None,
    typer.Option(
        "--listen",
        help="Zenoh endpoint to listen on (peer mode). Env RC_HIL_LISTEN; default tcp/127.0.0.1:0.",
    ),
]
ZenohModeOption = Annotated[
    str | None,
    typer.Option(
        "--zenoh-mode", help="Zenoh session mode: peer or client. Env RC_HIL_ZENOH_MODE; default peer."
    ),
]
RtPriorityOption = Annotated[
    str,
    typer.Option(
        "--rt-priority",
        help="auto (SCHED_FIFO where permitted, else a warning naming CAP_SYS_NICE), off, or a base "
        "priority 1..99 (refused where not permitted). This service runs at base + its offset.",
    ),
]
CheckConfigOption = Annotated[
    bool,
    typer.Option(
        "--check-config",
        help="Validate the configuration, print it as JSON and exit 0 without opening a session.",
    ),
]


class _Described(Protocol):
    def to_dict(self) -> Mapping[str, Any]: ...


_Config = TypeVar("_Config", bound=_Described)


@dataclass(frozen=True, slots=True)
class NodeCli:
    """The common node options as given on the command line (``None``: not given)."""

    rig: str = DEFAULT_RIG
    connect: list[str] | None = None
    listen: list[str] | None = None
    zenoh_mode: str | None = None
    rt_priority: str = "off"
    check_config: bool = False

    def options(self) -> NodeOptions:
        """The validated :class:`NodeOptions` (``ValueError`` naming the bad option)."""
        return NodeOptions.from_cli(self.rig, self.connect, self.listen, self.zenoh_mode, self.rt_priority)

    def run(self, config: _Config, main: Callable[[_Config], int]) -> None:
        """With ``--check-config`` print ``config``; otherwise exit with ``main(config)``."""
        if self.check_config:
            print_config(config.to_dict())
            return
        raise typer.Exit(main(config))


_COMMON = tuple(
    inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation, default=default)
    for name, annotation, default in (
        ("rig", RigOption, DEFAULT_RIG),
        ("connect", ConnectOption, None),
        ("listen", ListenOption, None),
        ("zenoh_mode", ZenohModeOption, None),
        ("rt_priority", RtPriorityOption, "off"),
        ("check_config", CheckConfigOption, False),
    )
)

_Result = TypeVar("_Result")


def node_command(command: Callable[..., _Result]) -> Callable[..., _Result]:
    """Give a typer command the common node options, handed to it as its ``cli: NodeCli`` parameter.

    typer reads a command's parameters from its signature: the one returned here is the command's own
    (without ``cli``) followed by the common options.
    """
    own = inspect.signature(command, eval_str=True)
    if "cli" not in own.parameters:
        raise TypeError(f"{command.__name__} needs a `cli: NodeCli` parameter for the common options")
    parameters = [p for p in own.parameters.values() if p.name != "cli"]
    parameters += [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in _COMMON]
    names = tuple(p.name for p in _COMMON)

    @functools.wraps(command)
    def with_node_options(*args: Any, **kwargs: Any) -> _Result:
        common = {name: kwargs.pop(name) for name in names if name in kwargs}
        return command(*args, **kwargs, cli=NodeCli(**common))

    signature = own.replace(parameters=parameters)
    with_node_options.__signature__ = signature  # type: ignore[attr-defined]
    with_node_options.__annotations__ = {p.name: p.annotation for p in parameters}
    return with_node_options


@contextmanager
def bad_parameters() -> Iterator[None]:
    """A ``ValueError`` inside (:class:`~protocols.errors.ConfigError` is one) becomes typer's usage error."""
    try:
        yield
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None


def print_config(config: Mapping[str, Any]) -> None:
    """Print an effective configuration as indented JSON (what ``--check-config`` shows)."""
    typer.echo(json.dumps(config, indent=2, sort_keys=True))
