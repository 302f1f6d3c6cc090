"""``rc-hil up --script FILE``: live commands applied at given cycles, for reproducible experiments.

The file is TOML, one ``[[command]]`` table per command::

    [[command]]
    cycle = 15
    service = "trajectory"
    command = "rc"
    args = { on = true }

    [[command]]
    cycle = 40
    service = "trajectory"
    command = "gain"
    args = { kp = 0.5 }

Trajectory commands carry their cycle (``cycle=C`` of :mod:`protocols.control`) and are sent before the
loop starts, so each takes effect exactly at the start of its cycle (set-points and via-point
measurements alike). Commands to other services (``controller acknowledge``, ``quick-stop``, ...) are sent
when the trajectory reports the end of the cycle before (its :class:`~protocols.frames.CycleFrame`).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocols.keys import validate_name

__all__ = ["CYCLE_ARGUMENT_SERVICES", "ScriptCommand", "load_script"]

#: Services whose commands take the cycle themselves (scheduled ahead, exact to the period boundary).
CYCLE_ARGUMENT_SERVICES = frozenset({"trajectory"})


@dataclass(frozen=True)
class ScriptCommand:
    """One scripted command: at ``cycle``, ``service`` gets ``command`` with ``args``."""

    cycle: int
    service: str
    command: str
    args: dict[str, Any] = field(default_factory=dict)

    def request_args(self) -> dict[str, Any]:
        """The arguments as sent: with ``cycle`` for the services that schedule by cycle themselves."""
        if self.service in CYCLE_ARGUMENT_SERVICES:
            return {**self.args, "cycle": self.cycle}
        return dict(self.args)

    def describe(self) -> str:
        args = " ".join(f"{k}={v}" for k, v in self.args.items())
        return f"cycle {self.cycle}: {self.service} {self.command}{' ' + args if args else ''}"


def load_script(path: Path) -> list[ScriptCommand]:
    """The commands of script ``path``, sorted by cycle (file order within a cycle).

    Raises
    ------
    ValueError
        A missing or malformed file, naming the table and field.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"script {path} does not exist")
    try:
        document = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"script {path}: not TOML ({exc})") from None
    unknown = sorted(set(document) - {"command"})
    if unknown:
        raise ValueError(f"script {path}: unknown top-level key {unknown[0]!r} (expected [[command]] tables)")
    tables = document.get("command", [])
    if not isinstance(tables, list) or not tables:
        raise ValueError(f"script {path}: no [[command]] tables")
    commands: list[ScriptCommand] = []
    for i, table in enumerate(tables):
        where = f"script {path}: command {i + 1}"
        extra = sorted(set(table) - {"cycle", "service", "command", "args"})
        if extra:
            raise ValueError(f"{where}: unknown field {extra[0]!r} (cycle, service, command, args)")
        cycle = table.get("cycle")
        if isinstance(cycle, bool) or not isinstance(cycle, int) or cycle < 0:
            raise ValueError(f"{where}: cycle must be an integer >= 0, got {cycle!r}")
        service = table.get("service")
        try:
            validate_name(service, "service")
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        command = table.get("command")
        if not isinstance(command, str) or not command:
            raise ValueError(f"{where}: command must be a non-empty string, got {command!r}")
        args = table.get("args", {})
        if not isinstance(args, dict):
            raise ValueError(f"{where}: args must be a table, got {args!r}")
        if "cycle" in args:
            raise ValueError(f"{where}: give the cycle as the command's cycle field, not in args")
        commands.append(ScriptCommand(cycle, service, command, dict(args)))
    return sorted(commands, key=lambda c: c.cycle)
