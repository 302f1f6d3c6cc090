"""Embedded Zenoh router: a Zenoh session in router mode, run from Python, so no zenohd is needed locally.

The local launcher starts it on ``tcp/127.0.0.1:7447``; in docker compose the ``eclipse/zenoh`` container
takes this role at ``tcp/router:7447``.

Across machines every host runs one router and the routers are linked (issue 21): one of them lists the
other under ``connect`` (``rc-hil router --connect tcp/<other-host>:7447``, ``rc-hil up --router-connect``).
A router keeps retrying a connect endpoint that does not answer (the other host may start later, or its
link may drop and come back), so the order in which the hosts start does not matter.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from protocols.endpoints import validate_endpoint
from protocols.node import StopFlag, signals_set_stop
from protocols.realtime import CAPABILITY_HINT, RealtimeRefusedError, RtPriority, make_realtime
from protocols.session import apply_tx_queue_settings, limit_malloc_arenas

__all__ = [
    "DEFAULT_ROUTER_LISTEN",
    "RouterSettings",
    "apply_router_priority",
    "listen_endpoints",
    "main",
    "open_router",
    "router_config",
    "run_router",
]

DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True, slots=True)
class RouterSettings:
    """Endpoints the router listens on, and the other routers it links to."""

    listen: tuple[str, ...] = (DEFAULT_ROUTER_LISTEN,)
    config_file: Path | None = None
    """A Zenoh router config (e.g. the ``router.json5`` of ``rc-hil security init``); ``listen`` overrides
    its listen endpoints only when given explicitly (``from_cli``)."""
    connect: tuple[str, ...] = ()
    """Other routers to link to (router to router, one per host); with ``config_file`` these replace the
    file's connect endpoints only when given."""
    rt_priority: RtPriority = field(default_factory=RtPriority)
    """SCHED_FIFO of the router process (base + its :data:`~protocols.realtime.REALTIME_OFFSETS` entry);
    off by default."""

    def __post_init__(self) -> None:
        for name in ("listen", "connect"):
            if isinstance(getattr(self, name), str):
                raise ValueError(
                    f"{name} must be a sequence of endpoints, got the string {getattr(self, name)!r}"
                )
        object.__setattr__(self, "connect", tuple(validate_endpoint(e, "connect") for e in self.connect))
        if not self.listen and self.config_file is None:
            raise ValueError("listen must name at least one endpoint when no config file is given")
        object.__setattr__(self, "listen", tuple(validate_endpoint(e, "listen") for e in self.listen))
        if self.config_file is not None:
            path = Path(self.config_file)
            if not path.is_file():
                raise ValueError(f"config_file {str(path)!r} is not a file")
            object.__setattr__(self, "config_file", path)

    @classmethod
    def from_cli(
        cls,
        listen: Sequence[str] | None,
        config_file: str | Path | None = None,
        connect: Sequence[str] | None = None,
    ) -> RouterSettings:
        """Settings from ``--listen``, ``--config`` and ``--connect`` (the default endpoint when neither
        ``--listen`` nor ``--config`` is given)."""
        links = tuple(connect or ())
        if config_file is not None:
            return cls(tuple(listen or ()), Path(config_file), links)
        return cls(tuple(listen), connect=links) if listen else cls(connect=links)

    def to_dict(self) -> dict[str, object]:
        """JSON-ready view (for ``--check-config``)."""
        view: dict[str, object] = {"mode": "router", "listen": list(self.listen)}
        if self.rt_priority.enabled:
            view["rt_priority"] = self.rt_priority.cli_value()
        if self.connect:
            view["connect"] = list(self.connect)
        if self.config_file is not None:
            view["config_file"] = str(self.config_file)
        return view


def router_config(settings: RouterSettings) -> zenoh.Config:
    """Router-mode config: listen on ``settings.listen``, link to ``settings.connect``, multicast off,
    gossip on.

    With ``settings.config_file`` the file is the base (its auth, ACL, TLS and link sections kept) and
    only the mode, scouting and (if given) listen and connect endpoints are set on top.
    """
    if settings.config_file is not None:
        try:
            config = zenoh.Config.from_file(str(settings.config_file))
        except zenoh.ZError as exc:
            raise ValueError(f"config_file {str(settings.config_file)!r}: {exc}") from None
    else:
        config = zenoh.Config()
        config.insert_json5("connect/endpoints", "[]")
    config.insert_json5("mode", '"router"')
    if settings.listen:
        config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    if settings.connect:
        config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "true")
    apply_tx_queue_settings(config)  # the router forwards the record copies of client sessions
    return config


def listen_endpoints(config: zenoh.Config) -> list[str]:
    """The endpoints a router config listens on (per-mode defaults resolved for the router)."""
    endpoints = json.loads(config.get_json("listen/endpoints"))
    if isinstance(endpoints, dict):
        endpoints = endpoints.get("router", [])
    return [str(e) for e in endpoints]


def open_router(settings: RouterSettings) -> zenoh.Session:
    """Open the router session (the caller closes it); fails if an endpoint cannot be bound."""
    return _open(router_config(settings))


def _open(config: zenoh.Config) -> zenoh.Session:
    limit_malloc_arenas()  # before Zenoh starts its threads
    return zenoh.open(config)


def run_router(
    settings: RouterSettings, stop: StopFlag | threading.Event, ready: threading.Event | None = None
) -> int:
    """Run a router until ``stop`` is set; always closes the session. Returns the exit status 0.

    ``ready`` (if given) is set once the router listens.
    """
    session = open_router(settings)
    try:
        if ready is not None:
            ready.set()
        stop.wait()
    finally:
        session.close()
    return 0


def apply_router_priority(setting: RtPriority) -> int:
    """Put this router process under SCHED_FIFO as ``setting`` asks; the priority it got (0: normal).

    ``auto`` falls back to normal priority with a warning; an explicit priority not permitted raises
    :class:`~protocols.realtime.RealtimeRefusedError`.
    """
    if not setting.enabled:
        return 0
    priority = setting.for_service("router")
    if make_realtime(0, priority):
        return priority
    if setting.auto:
        print(f"rc-hil router: --rt-priority auto: normal priority. {CAPABILITY_HINT}", flush=True)
        return 0
    raise RealtimeRefusedError(f"router: --rt-priority {setting.base}: {CAPABILITY_HINT}")


def main(settings: RouterSettings) -> int:
    """``rc-hil router``: run until SIGINT/SIGTERM, then close and return 0.

    Prints one line ``rc-hil router ready: <endpoints>`` (flushed) once listening, so a launcher can wait
    for the router instead of sleeping.
    """
    stop = StopFlag()
    config = router_config(settings)
    apply_router_priority(settings.rt_priority)  # before Zenoh starts its threads, which inherit it
    with signals_set_stop(stop):
        session = _open(config)
        try:
            print(f"rc-hil router ready: {' '.join(listen_endpoints(config))}", flush=True)
            while not stop.wait(0.5):  # a timed wait: the signal handler runs between waits at the latest
                pass
        finally:
            session.close()
    return 0
