"""Embedded Zenoh router: a Zenoh session in router mode, run from Python, so no zenohd is needed locally.

The local launcher starts it on ``tcp/127.0.0.1:7447``; in docker compose the ``eclipse/zenoh`` container
takes this role at ``tcp/router:7447``.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from protocols.node import StopFlag, signals_set_stop
from protocols.session import apply_tx_queue_settings, limit_malloc_arenas, validate_endpoint

__all__ = [
    "DEFAULT_ROUTER_LISTEN",
    "RouterSettings",
    "listen_endpoints",
    "main",
    "open_router",
    "router_config",
    "run_router",
]

DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True, slots=True)
class RouterSettings:
    """Endpoints the router listens on."""

    listen: tuple[str, ...] = (DEFAULT_ROUTER_LISTEN,)
    config_file: Path | None = None
    """A Zenoh router config (e.g. the ``router.json5`` of ``rc-hil security init``); ``listen`` overrides
    its listen endpoints only when given explicitly (``from_cli``)."""

    def __post_init__(self) -> None:
        if isinstance(self.listen, str):
            raise ValueError(f"listen must be a sequence of endpoints, got the string {self.listen!r}")
        if not self.listen and self.config_file is None:
            raise ValueError("listen must name at least one endpoint when no config file is given")
        object.__setattr__(self, "listen", tuple(validate_endpoint(e, "listen") for e in self.listen))
        if self.config_file is not None:
            path = Path(self.config_file)
            if not path.is_file():
                raise ValueError(f"config_file {str(path)!r} is not a file")
            object.__setattr__(self, "config_file", path)

    @classmethod
    def from_cli(cls, listen: Sequence[str] | None, config_file: str | Path | None = None) -> RouterSettings:
        """Settings from ``--listen`` and ``--config`` (the default endpoint when neither is given)."""
        if config_file is not None:
            return cls(tuple(listen or ()), Path(config_file))
        return cls(tuple(listen)) if listen else cls()

    def to_dict(self) -> dict[str, object]:
        """JSON-ready view (for ``--check-config``)."""
        view: dict[str, object] = {"mode": "router", "listen": list(self.listen)}
        if self.config_file is not None:
            view["config_file"] = str(self.config_file)
        return view


def router_config(settings: RouterSettings) -> zenoh.Config:
    """Router-mode config: listen on ``settings.listen``, no outgoing connects, multicast off, gossip on.

    With ``settings.config_file`` the file is the base (its auth, ACL and TLS sections kept) and only the
    mode, scouting and (if given) listen endpoints are set on top.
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


def main(settings: RouterSettings) -> int:
    """``rc-hil router``: run until SIGINT/SIGTERM, then close and return 0.

    Prints one line ``rc-hil router ready: <endpoints>`` (flushed) once listening, so a launcher can wait
    for the router instead of sleeping.
    """
    stop = StopFlag()
    config = router_config(settings)
    with signals_set_stop(stop):
        session = _open(config)
        try:
            print(f"rc-hil router ready: {' '.join(listen_endpoints(config))}", flush=True)
            while not stop.wait(0.5):  # a timed wait: the signal handler runs between waits at the latest
                pass
        finally:
            session.close()
    return 0
