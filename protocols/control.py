"""Live commands to a running service: Zenoh queries on ``hil/{rig}/service/{name}/control``.

A client (``rc-hil ctl``, ``rc-hil up --script``) sends a :class:`~protocols.frames.ControlRequest`
(command, JSON arguments, operator) as the payload of a query; the service answers with one
:class:`~protocols.frames.ControlReply`: taken or not, what it does or what is wrong, and the cycle or
sample at which it takes effect. Every accepted command is also published as a
:class:`~protocols.frames.CommandEvent` on ``hil/{rig}/service/{name}/event`` for the recording.

Each node has one :class:`ControlDesk` (``NodeContext.control``). Every desk answers ``config`` (the
service's effective configuration) and ``counters`` (counters, figures, status) itself, from its own
thread. A service registers its own commands with :meth:`ControlDesk.register`; their handlers run on
the service's loop thread, at the point where the loop calls :meth:`ControlDesk.apply_pending` (once per
message it handles), so a handler changes the step object between two steps and never concurrently.

Arguments are checked here, before a handler sees them: an unknown command or argument, a missing one,
a NaN, a value of the wrong type or sign is refused with a reply naming it, and nothing changes. A
handler refuses what only it can judge (a via-point file of the wrong length) by raising
:class:`CommandRefusedError`.

This module never imports zenoh: it talks to the :class:`~protocols.bus.Bus` seam.
"""

from __future__ import annotations

import collections
import getpass
import json
import logging
import math
import os
import socket
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from protocols.bus import Bus, Publisher, Query, QueryInbox, StreamClass
from protocols.frames import (
    MAX_DOCUMENT_LEN,
    MAX_TEXT_LEN,
    CommandEvent,
    ControlReply,
    ControlRequest,
    ProtocolError,
)
from protocols.keys import RigKeys

__all__ = [
    "DEFAULT_REPLY_TIMEOUT_S",
    "Arg",
    "ArgKind",
    "CommandRefusedError",
    "CommandSpec",
    "ControlDesk",
    "Outcome",
    "check_args",
    "command_event",
    "default_operator",
    "event_record",
    "send_command",
]

_log = logging.getLogger("rc_hil.control")

#: How long a client waits for a service's reply by default.
DEFAULT_REPLY_TIMEOUT_S = 3.0
_MAX_FLOATS = 1024
_KEEP_TAKEN = 1000  # commands a desk remembers (the recording keeps them all)


class ArgKind(StrEnum):
    """Types of command arguments (checked before a handler sees them)."""

    FLOAT = "float"  # any finite number
    POSITIVE = "positive"  # a finite number > 0
    NON_NEGATIVE_INT = "non-negative int"
    BOOL = "bool"
    TEXT = "text"
    FLOATS = "floats"  # a non-empty list of finite numbers


@dataclass(frozen=True)
class Arg:
    """One argument of a command: name, kind, and whether it must be given."""

    name: str
    kind: ArgKind
    required: bool = True
    help: str = ""


@dataclass(frozen=True)
class Outcome:
    """What a handler did: ``taken`` (or refused), what it does, and when it takes effect (-1: n/a)."""

    taken: bool
    message: str
    effective_cycle: int = -1
    effective_sample: int = -1
    data: Mapping[str, Any] = field(default_factory=dict)


class CommandRefusedError(ValueError):
    """Raised by a handler: the command is refused with this message and nothing changed."""


@dataclass(frozen=True)
class CommandSpec:
    """A command a service offers: its name, arguments, a one-line summary and its handler.

    ``handler(args)`` gets the checked arguments and returns an :class:`Outcome` (or raises
    :class:`CommandRefusedError`). ``on_loop``: run it on the service's loop thread (it touches the step
    object); otherwise it runs on the desk's thread and must be thread-safe.
    """

    name: str
    summary: str
    handler: Callable[[dict[str, Any]], Outcome]
    args: tuple[Arg, ...] = ()
    on_loop: bool = True


def default_operator() -> str:
    """``user@host:pid`` of this process: who a command came from, in replies and the recording."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = str(os.getuid())
    return f"{user}@{socket.gethostname()}:{os.getpid()}"


def _check_arg(arg: Arg, value: Any) -> Any:
    """``value`` as ``arg`` wants it, or CommandRefusedError naming the argument."""
    where = f"argument {arg.name!r}"
    if arg.kind is ArgKind.BOOL:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("on", "off", "true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("on", "true", "1", "yes")
        raise CommandRefusedError(f"{where}: expected on/off (a boolean), got {value!r}")
    if arg.kind is ArgKind.TEXT:
        if not isinstance(value, str) or not value:
            raise CommandRefusedError(f"{where}: expected a non-empty string, got {value!r}")
        return value
    if arg.kind is ArgKind.FLOATS:
        if not isinstance(value, list) or not value or len(value) > _MAX_FLOATS:
            raise CommandRefusedError(f"{where}: expected a list of 1..{_MAX_FLOATS} numbers, got {value!r}")
        return [_number(f"{where}[{i}]", item) for i, item in enumerate(value)]
    if arg.kind is ArgKind.NON_NEGATIVE_INT:
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise CommandRefusedError(f"{where}: expected an integer >= 0, got {value!r}")
        return value
    number = _number(where, value)
    if arg.kind is ArgKind.POSITIVE and not number > 0:
        raise CommandRefusedError(f"{where}: must be > 0, got {number!r}")
    return number


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CommandRefusedError(f"{where}: expected a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise CommandRefusedError(f"{where}: must be finite, got {value!r}")
    return number


def check_args(spec: CommandSpec, given: Mapping[str, Any]) -> dict[str, Any]:
    """The checked arguments of ``spec`` from ``given``; CommandRefusedError names the first problem."""
    known = {arg.name: arg for arg in spec.args}
    unknown = sorted(set(given) - set(known))
    if unknown:
        names = ", ".join(known) or "none"
        raise CommandRefusedError(f"{spec.name}: unknown argument {unknown[0]!r} (it takes: {names})")
    checked: dict[str, Any] = {}
    for name, arg in known.items():
        if name in given:
            checked[name] = _check_arg(arg, given[name])
        elif arg.required:
            raise CommandRefusedError(f"{spec.name}: missing argument {name!r} ({arg.kind.value})")
    return checked


@dataclass
class _Pending:
    request: ControlRequest
    args: dict[str, Any]
    spec: CommandSpec
    query: Query


class ControlDesk:
    """One service's live commands: serves its control key, queues loop commands, records what it took.

    Parameters
    ----------
    service
        The service's name (its control and event keys).
    bus
        The node's bus.
    keys
        The rig's keys.
    describe
        The service's effective configuration (the ``config`` command), JSON-ready.
    snapshot
        Counters, figures and status (the ``counters`` command), JSON-ready.
    """

    def __init__(
        self,
        service: str,
        bus: Bus,
        keys: RigKeys,
        describe: Callable[[], Mapping[str, Any]] | None = None,
        snapshot: Callable[[], Mapping[str, Any]] | None = None,
    ) -> None:
        self.service = service
        self._bus = bus
        self._keys = keys
        self.describe = describe
        self._snapshot = snapshot
        self._specs: dict[str, CommandSpec] = {}
        self._pending: collections.deque[_Pending] = collections.deque()
        self._events: Publisher | None = None
        self._queries: QueryInbox | None = None
        self._thread: threading.Thread | None = None
        self._done = threading.Event()
        self.taken: collections.deque[CommandEvent] = collections.deque(maxlen=_KEEP_TAKEN)  # the newest
        self.refused = 0
        self.register(
            CommandSpec("config", "the service's effective configuration", self._config, on_loop=False)
        )
        self.register(CommandSpec("counters", "counters, figures and status", self._counters, on_loop=False))
        self.register(CommandSpec("help", "the commands this service takes", self._help, on_loop=False))

    # -- registry -----------------------------------------------------------------------------------------
    def register(self, spec: CommandSpec) -> None:
        """Offer ``spec`` (a later registration of the same name replaces it)."""
        self._specs[spec.name] = spec

    @property
    def commands(self) -> Sequence[CommandSpec]:
        return tuple(self._specs.values())

    # -- serving ------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Declare the control queryable and the event publisher, and serve from a thread of its own."""
        self._queries = self._bus.queryable(self._keys.control(self.service))
        self._events = self._bus.publisher(self._keys.event(self.service), StreamClass.MONITOR)
        self._thread = threading.Thread(target=self._serve, name=f"{self.service}-control", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop serving; commands still queued are refused (the service is stopping)."""
        self._done.set()
        if self._queries is not None:
            self._queries.close()  # ends the thread's wait
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        while self._pending:
            item = self._pending.popleft()
            self._reply(item.query, item.request, Outcome(False, f"{self.service} is stopping: not applied"))

    def _serve(self) -> None:
        queries = self._queries
        assert queries is not None
        while not self._done.is_set():
            try:
                query = queries.recv(None)  # blocks without the GIL until a query comes or close() wakes it
            except Exception:  # the bus closed under us: the node is ending
                return
            if query is None:
                return
            self._take(query)

    def _take(self, query: Query) -> None:
        """Check one query; answer it now (refusal, desk command) or queue it for the loop."""
        try:
            request = ControlRequest.decode(query.payload)
        except ProtocolError as exc:
            self.refused += 1
            self._reply(query, ControlRequest("?", "{}", "?"), Outcome(False, f"malformed request: {exc}"))
            return
        spec = self._specs.get(request.command)
        try:
            if spec is None:
                names = ", ".join(sorted(self._specs))
                raise CommandRefusedError(
                    f"{self.service}: unknown command {request.command!r} (it takes: {names})"
                )
            try:
                given = json.loads(request.args_json) if request.args_json else {}
            except ValueError as exc:
                raise CommandRefusedError(f"{request.command}: arguments are not JSON ({exc})") from None
            if not isinstance(given, dict):
                raise CommandRefusedError(
                    f"{request.command}: arguments must be a JSON object, got {given!r}"
                )
            args = check_args(spec, given)
        except CommandRefusedError as exc:
            self.refused += 1
            self._reply(query, request, Outcome(False, str(exc)))
            return
        if spec.on_loop:
            self._pending.append(_Pending(request, args, spec, query))
        else:
            self._run(_Pending(request, args, spec, query))

    @property
    def pending(self) -> bool:
        """Whether loop commands wait for :meth:`apply_pending` (cheap: the loop checks it per message)."""
        return bool(self._pending)

    def apply_pending(self) -> None:
        """Run the queued loop commands (call from the service's loop thread, between two steps)."""
        while self._pending:
            self._run(self._pending.popleft())

    def _run(self, item: _Pending) -> None:
        try:
            outcome = item.spec.handler(item.args)
        except CommandRefusedError as exc:
            outcome = Outcome(False, str(exc))
        except Exception as exc:  # a handler bug must not kill the loop: refuse, say so, log it
            _log.exception("%s: command %s failed", self.service, item.request.command)
            outcome = Outcome(False, f"{item.request.command} failed: {type(exc).__name__}: {exc}")
        if outcome.taken and item.spec.on_loop:
            self._record(item, outcome)
        elif not outcome.taken:
            self.refused += 1
        self._reply(item.query, item.request, outcome)

    def _record(self, item: _Pending, outcome: Outcome) -> None:
        event = command_event(self.service, item.request.command, item.args, item.request.operator, outcome)
        self.taken.append(event)
        _log.info(
            "%s: took %s %s from %s: %s",
            self.service,
            event.command,
            event.args_json,
            event.operator,
            event.message,
        )
        if self._events is not None:
            try:
                self._events.put(event.encode())
            except Exception as exc:  # the reply still goes out: the command was taken
                _log.warning("%s: command event not published: %s", self.service, exc)

    def _reply(self, query: Query, request: ControlRequest, outcome: Outcome) -> None:
        data = json.dumps(dict(outcome.data), sort_keys=True, default=str)
        reply = ControlReply(
            self.service,
            request.command,
            outcome.taken,
            outcome.message[:MAX_TEXT_LEN],
            max(-1, outcome.effective_cycle),
            max(-1, outcome.effective_sample),
            data if len(data) <= MAX_DOCUMENT_LEN else json.dumps({"truncated": True}),
        )
        try:
            query.reply(reply.encode())
        except Exception as exc:  # the querier left: nothing to tell
            _log.debug("%s: reply to %s not sent: %s", self.service, request.command, exc)

    # -- the desk's own commands --------------------------------------------------------------------------
    def _config(self, args: dict[str, Any]) -> Outcome:
        data = dict(self.describe()) if self.describe is not None else {}
        return Outcome(True, f"{self.service} configuration", data=data)

    def _counters(self, args: dict[str, Any]) -> Outcome:
        data = dict(self._snapshot()) if self._snapshot is not None else {}
        return Outcome(True, f"{self.service} counters", data=data)

    def _help(self, args: dict[str, Any]) -> Outcome:
        data = {
            spec.name: {
                "summary": spec.summary,
                "args": {
                    a.name: {"kind": a.kind.value, "required": a.required, "help": a.help} for a in spec.args
                },
            }
            for spec in self._specs.values()
        }
        return Outcome(True, f"{len(data)} commands", data=data)


def command_event(
    service: str, command: str, args: Mapping[str, Any], operator: str, outcome: Outcome
) -> CommandEvent:
    """The :class:`~protocols.frames.CommandEvent` of a command ``service`` took (its checked ``args``)."""
    return CommandEvent(
        service,
        command,
        json.dumps(dict(args), sort_keys=True),
        operator,
        outcome.effective_cycle,
        outcome.effective_sample,
        outcome.message[:MAX_TEXT_LEN],
    )


def event_record(event: CommandEvent) -> dict[str, Any]:
    """A taken command as ``summary.json["commands"]`` lists it: what, from whom, when it takes effect."""
    return {
        "service": event.service,
        "command": event.command,
        "args": json.loads(event.args_json),
        "operator": event.operator,
        "effective_cycle": None if event.effective_cycle < 0 else event.effective_cycle,
        "effective_sample": None if event.effective_sample < 0 else event.effective_sample,
        "message": event.message,
    }


def send_command(
    bus: Bus,
    keys: RigKeys,
    service: str,
    command: str,
    args: Mapping[str, Any] | None = None,
    *,
    operator: str | None = None,
    timeout_s: float = DEFAULT_REPLY_TIMEOUT_S,
) -> ControlReply:
    """Send ``command`` to ``service`` and return its reply.

    Raises
    ------
    TimeoutError
        No reply within ``timeout_s``: the service is not running on this rig (or did not answer).
    """
    request = ControlRequest(command, json.dumps(dict(args or {})), operator or default_operator())
    replies = bus.query(keys.control(service), request.encode(), timeout_s)
    for payload in replies:
        try:
            return ControlReply.decode(payload)
        except ProtocolError:
            continue
    raise TimeoutError(
        f"no reply from {service!r} on rig {keys.rig!r} within {timeout_s:g} s: is it running? "
        "(rc-hil status lists the live services)"
    )
