"""Zenoh session configuration from command line and environment: one function, one set of defaults.

Precedence: explicit argument (CLI flag) > environment variable > embedded default.

================  ==========================  =====================================================
setting           environment                 embedded default
================  ==========================  =====================================================
``--connect``     ``RC_HIL_CONNECT``          ``tcp/127.0.0.1:7447`` (the embedded router); repeatable
                  (comma-separated)
``--listen``      ``RC_HIL_LISTEN``           peer ``tcp/127.0.0.1:0`` (loopback, free port); client none
``--zenoh-mode``  ``RC_HIL_ZENOH_MODE``       ``peer``
================  ==========================  =====================================================

With credentials in the environment (``RC_HIL_ZENOH_CREDENTIALS`` or ``RC_HIL_ZENOH_USER`` +
``RC_HIL_ZENOH_PASSWORD``, see :mod:`protocols.credentials` and docs/security.md) the session authenticates
to the router and defaults to client mode; asking for peer mode then is an error, because in the secure
deployment all traffic must pass the router's access control.

Multicast scouting is always off (discovery goes through the router, never the LAN); gossip scouting is on,
so peers behind one router learn of each other and connect directly (with gossip off they do not see each
other). In docker compose, where peers must reach each other across containers, pass
``--listen tcp/0.0.0.0:0`` (or run nodes with ``--zenoh-mode client``, routed through the router).
"""

from __future__ import annotations

import ctypes
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum

import zenoh

from protocols.credentials import Credentials, client_config_entries, credentials_from_env
from protocols.endpoints import validate_endpoint as validate_endpoint

__all__ = [
    "DEFAULT_CONNECT",
    "DEFAULT_PEER_LISTEN",
    "ENV_CONNECT",
    "ENV_LISTEN",
    "ENV_MODE",
    "MALLOC_ARENAS",
    "SessionSettings",
    "ZenohMode",
    "limit_malloc_arenas",
    "resolve_settings",
    "validate_endpoint",
    "zenoh_config",
]

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
DEFAULT_PEER_LISTEN = "tcp/127.0.0.1:0"
ENV_CONNECT = "RC_HIL_CONNECT"
ENV_LISTEN = "RC_HIL_LISTEN"
ENV_MODE = "RC_HIL_ZENOH_MODE"

MALLOC_ARENAS = 2
"""glibc malloc arenas a process with a Zenoh session may use (``limit_malloc_arenas``)."""
_M_ARENA_MAX = -8  # mallopt parameter number in glibc's malloc.h
_MALLOC_ARENA_ENV = "MALLOC_ARENA_MAX"
_arenas_limited = False


class ZenohMode(StrEnum):
    """Zenoh session mode of a node (routers are started by :mod:`protocols.router`)."""

    PEER = "peer"
    CLIENT = "client"


@dataclass(frozen=True, slots=True)
class SessionSettings:
    """Effective Zenoh session settings of one node."""

    mode: ZenohMode
    connect: tuple[str, ...]
    listen: tuple[str, ...]
    credentials: Credentials | None = None

    def to_dict(self) -> dict[str, object]:
        """JSON-ready view (for ``--check-config``); shows the user name, never the password."""
        view: dict[str, object] = {
            "mode": self.mode.value,
            "connect": list(self.connect),
            "listen": list(self.listen),
        }
        if self.credentials is not None:
            view["user"] = self.credentials.user
            view["tls"] = self.credentials.tls is not None
        return view


def _split_env(value: str | None) -> list[str] | None:
    if value is None or not value.strip():
        return None
    return [part.strip() for part in value.split(",") if part.strip()]


def resolve_settings(
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    mode: str | None = None,
    env: Mapping[str, str] | None = None,
) -> SessionSettings:
    """Resolve CLI values, environment and defaults into :class:`SessionSettings`.

    Parameters
    ----------
    connect, listen
        Endpoints from ``--connect`` (repeatable) / ``--listen``; ``None`` or empty means "not given".
    mode
        ``"peer"`` or ``"client"`` from ``--zenoh-mode``; ``None`` means "not given".
    env
        Environment to read (``os.environ`` when ``None``).

    Raises
    ------
    ValueError
        Naming ``connect``, ``listen`` or ``mode`` for a malformed value, ``listen`` in client mode, or
        ``mode`` peer together with credentials.
    """
    environ = os.environ if env is None else env
    credentials = credentials_from_env(environ)
    default_mode = ZenohMode.PEER if credentials is None else ZenohMode.CLIENT
    mode_text = mode if mode is not None else environ.get(ENV_MODE) or default_mode.value
    try:
        resolved_mode = ZenohMode(str(mode_text).strip().lower())
    except ValueError:
        raise ValueError(f"mode must be 'peer' or 'client', got {mode_text!r}") from None
    if credentials is not None and resolved_mode is not ZenohMode.CLIENT:
        raise ValueError(
            f"mode {resolved_mode.value!r} with Zenoh credentials: an authenticated session must be a client"
        )
    connect_list = list(connect) if connect else _split_env(environ.get(ENV_CONNECT)) or [DEFAULT_CONNECT]
    listen_given = list(listen) if listen else _split_env(environ.get(ENV_LISTEN))
    if resolved_mode is ZenohMode.CLIENT and listen_given:
        raise ValueError(f"listen {listen_given!r} given, but a client session cannot listen; use peer mode")
    if listen_given is None:
        listen_given = [DEFAULT_PEER_LISTEN] if resolved_mode is ZenohMode.PEER else []
    return SessionSettings(
        mode=resolved_mode,
        connect=tuple(validate_endpoint(e, "connect") for e in connect_list),
        listen=tuple(validate_endpoint(e, "listen") for e in listen_given),
        credentials=credentials,
    )


#: Transmission-queue settings of every rc-hil session and router. The record copies of the control
#: streams are the only DROP traffic (``protocols.zenoh_bus``, stream class RECORD, priority DATA_LOW):
#: Zenoh's default DATA_LOW queue holds 2 batches and a DROP put waits 1 ms for room, so a loaded box
#: lost record batches in normal runs (the monitor counted gaps) and a full queue held the loop thread
#: 1 ms per put. 16 batches absorb a burst; 100 us bounds what a put can cost the loop when the consumer
#: is really gone.
TX_QUEUE_SETTINGS = (
    ("transport/link/tx/queue/size/data_low", "16"),
    ("transport/link/tx/queue/congestion_control/drop/wait_before_drop", "100"),
)


def apply_tx_queue_settings(config: zenoh.Config) -> None:
    """Set :data:`TX_QUEUE_SETTINGS` on ``config``."""
    for path, value in TX_QUEUE_SETTINGS:
        config.insert_json5(path, value)


def zenoh_config(settings: SessionSettings) -> zenoh.Config:
    """Build the ``zenoh.Config`` of a node session: mode, endpoints, multicast off, gossip on.

    A peer keeps retrying its connect endpoints in the background (the router may start after it);
    a client fails to open if no router answers, which is the clear error a client wants.
    """
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.mode.value))
    config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "true")
    apply_tx_queue_settings(config)
    if settings.credentials is not None:
        for path, value in client_config_entries(settings.credentials):
            config.insert_json5(path, value)
    return config


def limit_malloc_arenas(arenas: int = MALLOC_ARENAS) -> bool:
    """Cap glibc's malloc arenas before a session starts Zenoh's threads; True if the cap is in force.

    glibc gives each thread that meets a locked arena a new one (up to 8 per core), and memory freed
    into an arena is rarely returned. With Zenoh's runtime threads allocating beside Python's, a node's
    resident memory kept growing in steps over a real-time soak (``benchmarks/soak.py --duration 600``:
    the emulator +25.6 MiB after warm-up, still at its peak at the end); with this cap every loop process
    grew +0.0 MiB over the last half of the same soak (emulator peak 108 -> 85 MiB, controller 144 -> 93
    MiB). An explicit ``MALLOC_ARENA_MAX``
    in the environment wins (glibc read it at start); other C libraries are left alone.
    """
    global _arenas_limited
    if _arenas_limited or os.environ.get(_MALLOC_ARENA_ENV):
        return True
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False  # not glibc
    _arenas_limited = mallopt(_M_ARENA_MAX, arenas) == 1
    return _arenas_limited
