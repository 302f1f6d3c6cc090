"""No open door by default: a real drive is commanded over the network only with authentication.

A drive bridge (``rc-hil bridge linudp``) and ``rc-hil up --no-emulator`` put commands for a real drive
on the bus. On loopback only processes of this machine can reach that bus; over any other endpoint
anyone who reaches the router's port could command the drive. So such a session must authenticate (the
secure overlay, docs/security.md: credentials in the environment) or the user must opt out explicitly
(``--allow-insecure`` or :data:`ENV_ALLOW_INSECURE`), which is logged as a warning at every start.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable, Mapping

from protocols.session import SessionSettings

__all__ = [
    "ENV_ALLOW_INSECURE",
    "InsecureDriveError",
    "allow_insecure_from_env",
    "drive_exposure_warning",
    "is_loopback_endpoint",
]

ENV_ALLOW_INSECURE = "RC_HIL_ALLOW_INSECURE"
"""``1`` / ``true`` / ``yes``: the same explicit opt-out as ``--allow-insecure`` (for docker compose)."""
_TRUE = frozenset({"1", "true", "yes", "on"})


class InsecureDriveError(ValueError):
    """A drive path over a non-loopback Zenoh endpoint without authentication and without the opt-out."""


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a Zenoh endpoint such as ``tcp/127.0.0.1:7447`` stays on this machine."""
    protocol, _, address = endpoint.partition("/")
    if protocol == "unixsock-stream":
        return True
    host = address.split("#", 1)[0].rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name (``router``) or a wildcard address: reachable from elsewhere


def allow_insecure_from_env(env: Mapping[str, str]) -> bool:
    """Whether :data:`ENV_ALLOW_INSECURE` asks for the opt-out."""
    return env.get(ENV_ALLOW_INSECURE, "").strip().lower() in _TRUE


def _exposed(endpoints: Iterable[str]) -> list[str]:
    return [e for e in endpoints if not is_loopback_endpoint(e)]


def drive_exposure_warning(what: str, settings: SessionSettings, allow_insecure: bool) -> str | None:
    """Check the Zenoh session of a drive path; the warning to log when opted out, else None.

    Parameters
    ----------
    what
        Who asks, for the message (``"rc-hil bridge linudp"``).
    settings
        The session the drive's commands travel on.
    allow_insecure
        The explicit opt-out.

    Raises
    ------
    InsecureDriveError
        If an endpoint is not loopback, the session has no credentials and there is no opt-out.
    """
    exposed = _exposed((*settings.connect, *settings.listen))
    if not exposed or settings.credentials is not None:
        return None
    if allow_insecure:
        return (
            f"WARNING: INSECURE: {what} commands a real drive over unauthenticated Zenoh on "
            f"{', '.join(exposed)} (--allow-insecure / {ENV_ALLOW_INSECURE}): whoever reaches that router "
            "can command the drive."
        )
    raise InsecureDriveError(
        f"{what}: a real drive would be commanded over unauthenticated Zenoh on {', '.join(exposed)} "
        "(not loopback), where anyone who reaches the router can command it. Use the secure overlay "
        "(docs/security.md: rc-hil security init, then docker compose -f docker-compose.yml -f "
        "deploy/security/docker-compose.security.yml up, or RC_HIL_ZENOH_CREDENTIALS), or opt out "
        f"explicitly with --allow-insecure or {ENV_ALLOW_INSECURE}=1 (logged at every start)."
    )
