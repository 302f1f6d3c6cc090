"""Embedded Zenoh router: a Zenoh session in router mode, run from Python, so no zenohd is needed locally.

The local launcher starts it on ``tcp/127.0.0.1:7447``; in docker compose the ``eclipse/zenoh`` container
takes this role at ``tcp/router:7447``.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh

from protocols.node import StopFlag, signals_set_stop
from protocols.session import validate_endpoint

__all__ = ["DEFAULT_ROUTER_LISTEN", "RouterSettings", "main", "open_router", "router_config", "run_router"]

DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True, slots=True)
class RouterSettings:
    """Endpoints the router listens on."""

    listen: tuple[str, ...] = (DEFAULT_ROUTER_LISTEN,)

    def __post_init__(self) -> None:
        if isinstance(self.listen, str) or not self.listen:
            raise ValueError(f"listen must be a non-empty sequence of endpoints, got {self.listen!r}")
        object.__setattr__(self, "listen", tuple(validate_endpoint(e, "listen") for e in self.listen))

    @classmethod
    def from_cli(cls, listen: Sequence[str] | None) -> RouterSettings:
        """Settings from ``--listen`` values (default when none given)."""
        return cls(tuple(listen)) if listen else cls()

    def to_dict(self) -> dict[str, object]:
        """JSON-ready view (for ``--check-config``)."""
        return {"mode": "router", "listen": list(self.listen)}


def router_config(settings: RouterSettings) -> zenoh.Config:
    """Router-mode config: listen on ``settings.listen``, no outgoing connects, multicast off, gossip on."""
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    config.insert_json5("connect/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "true")
    return config


def open_router(settings: RouterSettings) -> zenoh.Session:
    """Open the router session (the caller closes it); fails if an endpoint cannot be bound."""
    return zenoh.open(router_config(settings))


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


def main(settings: RouterSettings) -> int:
    """``rc-hil router``: run until SIGINT/SIGTERM, then close and return 0.

    Prints one line ``rc-hil router ready: <endpoints>`` (flushed) once listening, so a launcher can wait
    for the router instead of sleeping.
    """
    stop = StopFlag()
    with signals_set_stop(stop):
        session = open_router(settings)
        try:
            print(f"rc-hil router ready: {' '.join(settings.listen)}", flush=True)
            while not stop.wait(0.5):  # a timed wait: the signal handler runs between waits at the latest
                pass
        finally:
            session.close()
    return 0
