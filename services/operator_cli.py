"""``rc-hil ctl`` and ``rc-hil status``: operate a running rig over Zenoh queries (:mod:`protocols.control`).

``rc-hil ctl SERVICE COMMAND [NAME=VALUE ...]`` sends one live command and prints the reply; the exit
status is 0 only when the service took it (1: refused, 3: no reply, the service is not running).
``rc-hil status`` shows every live service of the rig (health, counters, drive states, the last cycle's
via-point error), refreshing in place; ``--once --json`` prints one snapshot for scripts.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from protocols.bus import Bus
from protocols.cli_options import ConnectOption, RigOption, bad_parameters
from protocols.control import DEFAULT_REPLY_TIMEOUT_S, send_command
from protocols.frames import ControlReply, DriveFeedback, DriveState, ProtocolError, decode_record
from protocols.keys import Axis, RigKeys
from protocols.node import NodeOptions
from protocols.zenoh_bus import ZenohBus

__all__ = ["ctl", "parse_args", "rig_status", "status"]

#: Exit status of ``rc-hil ctl`` when no service answered.
NO_REPLY_EXIT = 3
_DRIVE_LISTEN_S = 0.3


def parse_args(words: list[str]) -> dict[str, Any]:
    """``NAME=VALUE`` words as command arguments; a value is JSON where it parses (numbers, lists,
    true/false), else text. A single bare word is the value of the command's one required argument."""
    args: dict[str, Any] = {}
    for word in words:
        name, sep, text = word.partition("=")
        if not sep:
            if len(words) != 1:
                raise typer.BadParameter(f"{word!r}: give arguments as NAME=VALUE")
            name, text = "", word
        try:
            value: Any = json.loads(text)
        except ValueError:
            value = text
        args[name] = value
    return args


def _open_client(rig: str, connect: list[str] | None) -> Bus:
    """A client session through the rig's router (the operator is not part of the loop)."""
    with bad_parameters():
        options = NodeOptions.from_cli(rig, connect, None, "client")
    settings = options.session_settings()
    try:
        return ZenohBus.open(settings, options.rig)
    except Exception as exc:  # zenoh.ZError: no router there
        where = ", ".join(settings.connect) or "the default endpoint"
        typer.echo(f"rc-hil: cannot reach a Zenoh router at {where}: is the rig running? ({exc})", err=True)
        raise typer.Exit(NO_REPLY_EXIT) from None


def _only_argument(bus: Bus, keys: RigKeys, service: str, command: str, timeout_s: float) -> str | None:
    """The name of ``command``'s single required argument (from the service's ``help``), for a bare value."""
    reply = send_command(bus, keys, service, "help", timeout_s=timeout_s)
    spec = json.loads(reply.data_json).get(command)
    if spec is None:
        return None
    required = [name for name, arg in spec.get("args", {}).items() if arg.get("required")]
    return required[0] if len(required) == 1 else None


def ctl(
    service: Annotated[
        str, typer.Argument(help="Service to command: trajectory, controller, disturbance, ...")
    ],
    command: Annotated[str, typer.Argument(help="Command (`help` lists a service's commands).")],
    arguments: Annotated[
        list[str] | None,
        typer.Argument(help="NAME=VALUE arguments (a lone value for a one-argument command)."),
    ] = None,
    via_points: Annotated[
        Path | None, typer.Option("--via-points", help="CSV or TOML via-point file (the via-points command).")
    ] = None,
    timeout: Annotated[float, typer.Option("--timeout", help="Seconds to wait for the reply.")] = (
        DEFAULT_REPLY_TIMEOUT_S
    ),
    as_json: Annotated[bool, typer.Option("--json", help="Print the reply as JSON.")] = False,
    rig: RigOption = "bench",
    connect: ConnectOption = None,
) -> None:
    """Send one live command to a running service and print its reply (exit 0 only when it was taken)."""
    args = parse_args(list(arguments or []))
    if via_points is not None:
        from services.rc_trajectory.viapoints import load_via_points  # only this option needs it

        try:
            args["via_points_m"] = list(load_via_points(via_points))
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--via-points") from None
    bus = _open_client(rig, connect)
    keys = RigKeys(rig)
    try:
        if "" in args:
            name = _only_argument(bus, keys, service, command, timeout)
            if name is None:
                raise typer.BadParameter(f"{command} does not take a single argument: use NAME=VALUE")
            args[name] = args.pop("")
        reply = send_command(bus, keys, service, command, args, timeout_s=timeout)
    except TimeoutError as exc:
        typer.echo(f"rc-hil ctl: {exc}", err=True)
        raise typer.Exit(NO_REPLY_EXIT) from None
    finally:
        bus.close()
    _print_reply(reply, as_json)
    raise typer.Exit(0 if reply.taken else 1)


def _print_reply(reply: ControlReply, as_json: bool) -> None:
    data = json.loads(reply.data_json)
    if as_json:
        payload = {
            "service": reply.service,
            "command": reply.command,
            "taken": reply.taken,
            "message": reply.message,
            "effective_cycle": None if reply.effective_cycle < 0 else reply.effective_cycle,
            "effective_sample": None if reply.effective_sample < 0 else reply.effective_sample,
            "data": data,
        }
        typer.echo(json.dumps(payload, indent=2, sort_keys=True))
        return
    verdict = "taken" if reply.taken else "REFUSED"
    typer.echo(f"{reply.service} {reply.command}: {verdict}: {reply.message}")
    if data:
        typer.echo(json.dumps(data, indent=2, sort_keys=True))


def _drive_states(bus: Bus, keys: RigKeys, listen_s: float) -> dict[str, dict[str, Any]]:
    """The newest feedback of each drive seen within ``listen_s`` on its record key (state, position)."""
    inbox = bus.inbox([keys.record(keys.feedback(axis)) for axis in Axis])
    newest: dict[str, DriveFeedback] = {}
    try:
        deadline = time.monotonic() + listen_s
        while (remaining := deadline - time.monotonic()) > 0:
            message = inbox.recv(remaining)
            if message is None:
                break
            try:
                frames = decode_record(DriveFeedback, message.payload)
            except ProtocolError:
                continue
            if frames:
                axis = "A" if message.key == keys.record(keys.feedback(Axis.A)) else "B"
                newest[axis] = frames[-1]
    finally:
        inbox.close()
    out: dict[str, dict[str, Any]] = {}
    for axis, frame in sorted(newest.items()):
        try:
            state = DriveState(frame.state).name
        except ValueError:
            state = str(frame.state)
        out[axis] = {"seq": frame.seq, "state": state, "error_code": frame.error_code}
    return out


def rig_status(
    bus: Bus, keys: RigKeys, timeout_s: float = 1.0, listen_s: float = _DRIVE_LISTEN_S
) -> dict[str, Any]:
    """One snapshot of the rig: each live service's status, counters and figures, the drives' states."""
    alive = getattr(bus, "alive_services", None)
    names = sorted(alive()) if callable(alive) else []
    services: dict[str, Any] = {}
    for name in names:
        try:
            reply = send_command(bus, keys, name, "counters", timeout_s=timeout_s)
        except TimeoutError:
            services[name] = {"alive": True, "status": "no reply"}
            continue
        services[name] = {"alive": True, **json.loads(reply.data_json)}
    snapshot: dict[str, Any] = {
        "rig": keys.rig,
        "services": services,
        "drives": _drive_states(bus, keys, listen_s),
    }
    trajectory = services.get("trajectory", {})
    figures = trajectory.get("figures", {}) if isinstance(trajectory, dict) else {}
    counters = trajectory.get("counters", {}) if isinstance(trajectory, dict) else {}
    if "via_error_max_m" in figures:
        snapshot["last_cycle"] = {
            "cycles": counters.get("cycles"),
            "via_error_max_m": figures["via_error_max_m"],
            "via_error_rms_m": figures.get("via_error_rms_m"),
        }
    return snapshot


_KEY_COUNTERS = (
    "frames_in",
    "frames_out",
    "rejected_frames",
    "late_inputs",
    "missing_inputs",
    "cycles",
    "knots",
)


def _table(snapshot: dict[str, Any]) -> Any:
    from rich.console import Group
    from rich.table import Table

    services = Table(title=f"rig {snapshot['rig']}: {len(snapshot['services'])} live services")
    for column in ("service", "status", *_KEY_COUNTERS):
        services.add_column(column, justify="left" if column in ("service", "status") else "right")
    for name, info in snapshot["services"].items():
        counters = info.get("counters", {})
        services.add_row(
            name, str(info.get("status", "?")), *(str(counters.get(c, "")) for c in _KEY_COUNTERS)
        )
    drives = Table(title="drives")
    for column in ("axis", "state", "error code", "sample"):
        drives.add_column(column)
    for axis, info in snapshot["drives"].items():
        drives.add_row(axis, info["state"], f"0x{info['error_code']:04x}", str(info["seq"]))
    parts: list[Any] = [services, drives]
    cycle = snapshot.get("last_cycle")
    if cycle:
        parts.append(
            f"last cycle ({cycle['cycles']} done): via-point error max "
            f"{cycle['via_error_max_m'] * 1e6:.1f} um, rms {(cycle['via_error_rms_m'] or 0.0) * 1e6:.1f} um"
        )
    return Group(*parts)


def status(
    once: Annotated[bool, typer.Option("--once", help="Print one snapshot and exit.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="With --once: the snapshot as JSON.")] = False,
    interval: Annotated[float, typer.Option("--interval", help="Seconds between refreshes.")] = 1.0,
    rig: RigOption = "bench",
    connect: ConnectOption = None,
) -> None:
    """Every live service of the rig: health, counters, drive states, the last cycle's via error."""
    if as_json and not once:
        raise typer.BadParameter("--json needs --once", param_hint="--json")
    if not interval > 0:
        raise typer.BadParameter("must be > 0", param_hint="--interval")
    bus = _open_client(rig, connect)
    keys = RigKeys(rig)
    try:
        if once:
            snapshot = rig_status(bus, keys)
            if as_json:
                typer.echo(json.dumps(snapshot, indent=2, sort_keys=True))
            else:
                from rich.console import Console

                Console().print(_table(snapshot))
            return
        from rich.live import Live

        with Live(_table(rig_status(bus, keys)), refresh_per_second=4) as live:
            while True:
                time.sleep(interval)
                live.update(_table(rig_status(bus, keys)))
    except KeyboardInterrupt:
        pass
    finally:
        bus.close()
