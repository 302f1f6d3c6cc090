"""Before ``rc-hil up`` starts anything: one rig name, one running loop; a router port that is really free.

A second run that joined a running rig's keys would command its drive, and one that joined another
rig's router would lose its router when that run ends. So, before the first process starts:

* ``--router-listen auto`` becomes a free loopback port;
* a router endpoint that already accepts TCP connections is probed with a bounded Zenoh client session:
  something that does not complete Zenoh's handshake is an error naming the port, a Zenoh router with
  live services of this rig is a refusal naming them (service and pid, from their liveliness tokens and
  health frames), any other Zenoh router is an error saying so (``--router-listen auto`` or ``--connect``);
* with ``--connect`` the given router is checked for live services of this rig the same way;
* ``--no-emulator`` (a real drive) over a non-loopback router needs credentials or ``--allow-insecure``
  (:mod:`protocols.exposure`).

Every wait here is bounded (:data:`PROBE_TIMEOUT_S`, :data:`HEALTH_WAIT_S`) and its error says what it
waited for.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import time
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from protocols.credentials import ENV_CREDENTIALS, ENV_PASSWORD, ENV_USER
from protocols.exposure import InsecureDriveError, allow_insecure_from_env, drive_exposure_warning
from protocols.frames import HealthFrame, ProtocolError
from protocols.session import limit_malloc_arenas, resolve_settings, zenoh_config
from protocols.zenoh_bus import DEFAULT_RUNTIME, RUNTIME_ENV, ZenohBus
from services.launcher.errors import LaunchError

__all__ = [
    "AUTO",
    "HEALTH_WAIT_S",
    "PROBE_TIMEOUT_S",
    "LiveService",
    "check_connect",
    "check_drive_exposure",
    "free_loopback_endpoint",
    "live_services",
    "open_launcher_bus",
    "prepare_router_endpoint",
    "refusal",
]

AUTO = "auto"
"""``--router-listen auto``: the embedded router listens on a free loopback port."""
PROBE_TIMEOUT_S = 3.0
"""Longest a probe session may take to open (TCP connect plus Zenoh's handshake)."""
HEALTH_WAIT_S = 1.5
"""Longest wait for the health frame (pid) of each live service: three health periods."""


@dataclass(frozen=True, slots=True)
class LiveService:
    """A service of the rig holding its liveliness token, and its pid once a health frame said it."""

    service: str
    pid: int | None


def free_loopback_endpoint() -> str:
    """``tcp/127.0.0.1:<port>`` with a port that was free a moment ago (the router binds it next)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def _tcp_address(endpoint: str) -> tuple[str, int] | None:
    if not endpoint.startswith("tcp/"):
        return None
    host, _, port = endpoint.removeprefix("tcp/").split("#", 1)[0].rpartition(":")
    return host.strip("[]"), int(port)


def _accepts_tcp(address: tuple[str, int], timeout_s: float) -> bool:
    try:
        with socket.create_connection(address, timeout=timeout_s):
            return True
    except OSError:
        return False


def _on_this_machine(endpoint: str) -> bool:
    address = _tcp_address(endpoint)
    if address is None:
        return endpoint.startswith("unixsock-stream/")
    try:
        return ipaddress.ip_address(address[0]).is_loopback
    except ValueError:
        return address[0] == "localhost"


def open_probe(
    endpoints: Sequence[str],
    rig: str,
    timeout_s: float = PROBE_TIMEOUT_S,
    env: Mapping[str, str] | None = None,
) -> ZenohBus:
    """A client bus on ``endpoints`` that opens within ``timeout_s`` or raises ``zenoh.ZError``
    (``env``: the environment its credentials come from, default this process's).

    Zenoh's own defaults wait 10 s for a handshake that a non-Zenoh listener never completes.
    """
    config = zenoh_config(resolve_settings(list(endpoints), None, "client", env))
    timeout_ms = str(round(timeout_s * 1000))
    config.insert_json5("connect/timeout_ms", timeout_ms)
    config.insert_json5("transport/unicast/open_timeout", timeout_ms)
    os.environ.setdefault(RUNTIME_ENV, DEFAULT_RUNTIME)
    limit_malloc_arenas()
    return ZenohBus(zenoh.open(config), rig)


def open_launcher_bus(endpoints: Sequence[str], rig: str) -> ZenohBus:
    """The launcher's own client bus, opened within :data:`PROBE_TIMEOUT_S` or a :class:`LaunchError`."""
    try:
        return open_probe(endpoints, rig)
    except zenoh.ZError as exc:
        raise LaunchError(
            f"no Zenoh router answered on {' '.join(endpoints)} within {PROBE_TIMEOUT_S} s ({exc})"
        ) from None


#: The operator's credentials file for ``rc-hil up --script`` in the secure deployment: only the
#: ``operator`` identity may send live commands (the launcher's own identity may not).
ENV_OPERATOR_CREDENTIALS = "RC_HIL_OPERATOR_CREDENTIALS"


def open_operator_bus(endpoints: Sequence[str], rig: str) -> ZenohBus | None:
    """A client bus with the operator's credentials when :data:`ENV_OPERATOR_CREDENTIALS` names them,
    else ``None`` (the launcher's own bus sends the commands: an open rig)."""
    path = os.environ.get(ENV_OPERATOR_CREDENTIALS, "").strip()
    if not path:
        return None
    env = {**os.environ, ENV_CREDENTIALS: path}
    env.pop(ENV_USER, None)
    env.pop(ENV_PASSWORD, None)
    try:
        return open_probe(endpoints, rig, env=env)
    except zenoh.ZError as exc:
        raise LaunchError(
            f"{ENV_OPERATOR_CREDENTIALS}: the operator's session did not open ({exc})"
        ) from None


def live_services(bus: ZenohBus, wait_s: float = HEALTH_WAIT_S) -> list[LiveService]:
    """Services of the bus's rig that hold a liveliness token, with the pid of their health frames.

    Waits at most ``wait_s`` for a health frame of each (a service publishes one every 0.5 s).
    """
    names = bus.alive_services(timeout_s=min(wait_s, 1.0))
    if not names:
        return []
    pids: dict[str, int] = {}
    inbox = bus.inbox([bus.keys.all_health()])
    try:
        deadline = time.monotonic() + wait_s
        while set(pids) < names and (remaining := deadline - time.monotonic()) > 0:
            message = inbox.recv(min(remaining, 0.2))
            if message is None:
                continue
            try:
                frame = HealthFrame.decode(message.payload)
            except ProtocolError:
                continue
            pids[frame.service] = frame.pid
    finally:
        inbox.close()
    return [LiveService(name, pids.get(name)) for name in sorted(names)]


def _launcher_of(pids: Sequence[int]) -> int | None:
    """The one ``rc-hil up`` process that is the parent of every pid in ``pids``, if it runs here."""
    parents: set[int] = set()
    for pid in pids:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return None
        parents.add(int(stat.rsplit(")", 1)[1].split()[1]))
    if len(parents) != 1 or (parent := parents.pop()) <= 1:
        return None
    try:
        argv = Path(f"/proc/{parent}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    return parent if b"up" in argv else None


def refusal(rig: str, endpoint: str, services: Sequence[LiveService]) -> str:
    """The message refusing a second run of ``rig``: who runs, where, and the two ways out."""
    local = _on_this_machine(endpoint)
    where = "this machine" if local else "the machines linked to that router"
    listed = ", ".join(
        f"{s.service} (pid {s.pid})" if s.pid is not None else f"{s.service} (pid not reported)"
        for s in services
    )
    pids = [s.pid for s in services if s.pid is not None]
    launcher = _launcher_of(pids) if local and pids else None
    if launcher is not None:
        stop = f"kill -TERM {launcher}, its rc-hil up"
    elif pids:
        stop = f"kill -TERM {' '.join(str(p) for p in pids)}"
    else:
        stop = "stop those services"
    return (
        f"rig {rig!r} is already running on the router at {endpoint}: {listed}, on {where}. "
        f"One rig name, one running loop: stop that run first (Ctrl-C in its terminal, or {stop}; "
        "SIGTERM quick-stops a drive), or choose another --rig (with --router-listen auto for a router "
        "of its own)."
    )


#: Drive endpoints a ``--no-emulator`` run expects to find running on its rig (they serve its drive keys).
DRIVE_ENDPOINTS = ("emulator", "bridge", "bridge-a", "bridge-b")


def check_connect(
    endpoints: Sequence[str],
    rig: str,
    drive_endpoints_expected: bool = False,
    started_here: Collection[str] | None = None,
) -> None:
    """``--connect``: refuse when the router already has live services of ``rig``.

    With ``drive_endpoints_expected`` (``--no-emulator``) the drive side (:data:`DRIVE_ENDPOINTS`) is the
    run's own drive, already running by design: only the services the run starts itself clash. A split
    rig (``--only``) names the services it starts in ``started_here``: the other host's part of the rig
    may already run, only these clash.
    """
    try:
        bus = open_probe(endpoints, rig)
    except zenoh.ZError as exc:
        raise LaunchError(
            f"--connect {' '.join(endpoints)}: no Zenoh router answered within {PROBE_TIMEOUT_S} s ({exc})"
        ) from None
    with bus:
        running = live_services(bus)
    if drive_endpoints_expected:
        running = [s for s in running if s.service not in DRIVE_ENDPOINTS]
    if started_here is not None:
        running = [s for s in running if s.service in started_here]
    if running:
        raise LaunchError(refusal(rig, endpoints[0], running))


def prepare_router_endpoint(listen: str, rig: str) -> str:
    """The endpoint the embedded router is to listen on, checked free; ``auto`` picks a loopback port.

    Raises
    ------
    LaunchError
        If something already listens there: this rig's running loop (named), another Zenoh router, or
        something that is not a Zenoh router at all.
    """
    if listen == AUTO:
        return free_loopback_endpoint()
    address = _tcp_address(listen)
    if address is None:
        return listen  # another protocol: the router's bind is the check
    host, port = address
    if not _accepts_tcp((host if host not in ("0.0.0.0", "::") else "127.0.0.1", port), PROBE_TIMEOUT_S):
        return listen
    try:
        bus = open_probe([listen], rig)
    except zenoh.ZError as exc:
        raise LaunchError(
            f"--router-listen {listen}: port {port} is taken by something that is not a Zenoh router "
            f"(it accepts TCP connections but did not complete Zenoh's handshake within "
            f"{PROBE_TIMEOUT_S} s: {exc}). Stop what listens there (ss -ltnp 'sport = :{port}' names it) "
            "or pass --router-listen auto for a free port."
        ) from None
    with bus:
        running = live_services(bus)
    if running:
        raise LaunchError(refusal(rig, listen, running))
    raise LaunchError(
        f"--router-listen {listen}: port {port} is already served by another Zenoh router, with no live "
        f"service of rig {rig!r} (another rig's run, or a router started on its own). rc-hil up starts a "
        "router of its own: pass --router-listen auto for a free port, or --connect "
        f"{listen} to run rig {rig!r} through that router."
    )


def check_drive_exposure(endpoints: Sequence[str], allow_insecure: bool) -> str | None:
    """``--no-emulator``: refuse a real drive over a non-loopback router without credentials.

    Returns the warning to print when the user opted out (``--allow-insecure`` or the environment).
    """
    settings = resolve_settings(list(endpoints), None, "client")
    try:
        return drive_exposure_warning(
            "rc-hil up --no-emulator", settings, allow_insecure or allow_insecure_from_env(os.environ)
        )
    except InsecureDriveError as exc:
        raise LaunchError(str(exc)) from None
