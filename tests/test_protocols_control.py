"""The live-command desk on the in-memory bus: argument checks, loop-thread commands, refusals, events."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from typing import Any

import pytest

from protocols.bus import InprocBus, InprocNetwork
from protocols.control import (
    Arg,
    ArgKind,
    CommandRefusedError,
    CommandSpec,
    ControlDesk,
    Outcome,
    check_args,
    send_command,
)
from protocols.frames import CommandEvent, ControlReply, ControlRequest
from protocols.keys import RigKeys

KEYS = RigKeys("bench")


class Loop:
    """A service loop on its own thread that applies the desk's queued commands between its 'steps'."""

    def __init__(self, desk: ControlDesk) -> None:
        self.desk = desk
        self.gain = 1.0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        while not self.stop.wait(0.005):
            if self.desk.pending:
                self.desk.apply_pending()


@pytest.fixture
def rig() -> Iterator[tuple[InprocBus, ControlDesk, Loop]]:
    network = InprocNetwork()
    service_bus, client_bus = InprocBus("bench", network), InprocBus("bench", network)
    desk = ControlDesk("svc", service_bus, KEYS, describe=lambda: {"gain": loop.gain})
    loop = Loop(desk)

    def gain(args: dict[str, Any]) -> Outcome:
        assert threading.current_thread() is loop.thread  # on the loop thread, between two steps
        if args["kp"] > 10:
            raise CommandRefusedError("kp: above the eq. 9 bound")
        loop.gain = args["kp"]
        return Outcome(True, f"Kp = {args['kp']}", effective_cycle=3, effective_sample=300)

    def broken(args: dict[str, Any]) -> Outcome:
        raise ZeroDivisionError("a bug")

    desk.register(CommandSpec("gain", "set Kp", gain, (Arg("kp", ArgKind.POSITIVE),)))
    desk.register(CommandSpec("broken", "always fails", broken))
    events = client_bus.inbox([KEYS.event("svc")])
    desk.start()
    loop.thread.start()
    try:
        yield client_bus, desk, loop
    finally:
        loop.stop.set()
        loop.thread.join(2.0)
        desk.close()
        events.close()
        service_bus.close()
        client_bus.close()


def test_a_loop_command_is_applied_on_the_loop_thread_replied_and_recorded(rig: tuple[Any, ...]) -> None:
    bus, desk, loop = rig
    events = bus.inbox([KEYS.event("svc")])
    reply = send_command(bus, KEYS, "svc", "gain", {"kp": 0.5}, operator="alice@bench:1")
    assert (
        reply.taken
        and reply.message == "Kp = 0.5"
        and (reply.effective_cycle, reply.effective_sample) == (3, 300)
    )
    assert loop.gain == 0.5
    message = events.recv(2.0)
    assert message is not None
    event = CommandEvent.decode(message.payload)
    assert (event.service, event.command, json.loads(event.args_json), event.operator) == (
        "svc",
        "gain",
        {"kp": 0.5},
        "alice@bench:1",
    )
    assert [e.command for e in desk.taken] == ["gain"]  # config and help below are not recorded
    assert json.loads(send_command(bus, KEYS, "svc", "config").data_json) == {"gain": 0.5}
    assert set(json.loads(send_command(bus, KEYS, "svc", "help").data_json)) == {
        "config",
        "counters",
        "help",
        "gain",
        "broken",
    }


@pytest.mark.parametrize(
    ("command", "args", "reason"),
    [
        ("gain", {"kp": float("nan")}, "must be finite"),
        ("gain", {"kp": 0}, "must be > 0"),
        ("gain", {"kp": "fast"}, "expected a number"),
        ("gain", {"kp": True}, "expected a number"),
        ("gain", {}, "missing argument 'kp'"),
        ("gain", {"kp": 1, "ki": 2}, "unknown argument 'ki'"),
        ("gain", {"kp": 11}, "above the eq. 9 bound"),
        ("warp", {}, "unknown command 'warp'"),
        ("broken", {}, "broken failed: ZeroDivisionError: a bug"),
    ],
)
def test_a_bad_request_is_refused_with_its_reason_and_changes_nothing(
    rig: tuple[Any, ...], command: str, args: dict[str, Any], reason: str
) -> None:
    bus, desk, loop = rig
    refused = desk.refused
    reply = send_command(bus, KEYS, "svc", command, args)
    assert not reply.taken and reason in reply.message
    assert loop.gain == 1.0 and desk.refused == refused + 1
    assert send_command(bus, KEYS, "svc", "gain", {"kp": 2}).taken  # the desk and the loop live on
    assert not desk.taken or all(e.command == "gain" for e in desk.taken)


def test_malformed_requests_are_refused_not_fatal(rig: tuple[Any, ...]) -> None:
    bus, desk, loop = rig
    refused = desk.refused
    for payload in (b"", b"\x93\x01", ControlRequest("gain", "[1, 2]", "x").encode(), b"\xff" * 40):
        replies = bus.query(KEYS.control("svc"), payload, 2.0)
        assert len(replies) == 1
        reply = ControlReply.decode(replies[0])
        assert not reply.taken, payload
    assert desk.refused == refused + 4
    assert send_command(bus, KEYS, "svc", "gain", {"kp": 3}).taken and loop.gain == 3


def test_a_dead_service_times_out_with_a_clear_message() -> None:
    with (
        InprocBus("bench") as bus,
        pytest.raises(TimeoutError, match="no reply from 'nobody' on rig 'bench'"),
    ):
        send_command(bus, KEYS, "nobody", "config", timeout_s=0.2)


def test_closing_refuses_what_the_loop_did_not_apply() -> None:
    network = InprocNetwork()
    service_bus, client_bus = InprocBus("bench", network), InprocBus("bench", network)
    desk = ControlDesk("svc", service_bus, KEYS)
    desk.register(
        CommandSpec("gain", "set Kp", lambda a: Outcome(True, "taken"), (Arg("kp", ArgKind.FLOAT),))
    )
    desk.start()
    result: list[ControlReply] = []
    asker = threading.Thread(
        target=lambda: result.append(send_command(client_bus, KEYS, "svc", "gain", {"kp": 1}))
    )
    asker.start()
    deadline = threading.Event()
    while not desk.pending and not deadline.wait(0.01):
        pass
    desk.close()  # no loop ever applied it
    asker.join(2.0)
    assert result and not result[0].taken and "stopping" in result[0].message
    service_bus.close()
    client_bus.close()


@pytest.mark.parametrize(
    ("kind", "value", "ok"),
    [
        (ArgKind.BOOL, "off", False),
        (ArgKind.BOOL, "on", True),
        (ArgKind.BOOL, 1, None),
        (ArgKind.FLOATS, [1, 2.5], [1.0, 2.5]),
        (ArgKind.FLOATS, [], None),
        (ArgKind.FLOATS, [1, float("inf")], None),
        (ArgKind.NON_NEGATIVE_INT, 3, 3),
        (ArgKind.NON_NEGATIVE_INT, -1, None),
        (ArgKind.NON_NEGATIVE_INT, 2.0, None),
        (ArgKind.TEXT, "", None),
    ],
)
def test_argument_kinds(kind: ArgKind, value: object, ok: object) -> None:
    spec = CommandSpec("c", "", lambda a: Outcome(True, ""), (Arg("x", kind),))
    if ok is None:
        with pytest.raises(CommandRefusedError, match="argument 'x'"):
            check_args(spec, {"x": value})
    else:
        assert check_args(spec, {"x": value}) == {"x": ok}
