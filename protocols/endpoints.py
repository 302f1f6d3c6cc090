"""The check of a Zenoh endpoint string, apart from the session so that a process without Zenoh can use it.

The in-process runner (``services.launcher.inproc``) validates a run configuration's ``router_connect``
with it and must not load ``zenoh`` to do so; :mod:`protocols.session` re-exports it.
"""

from __future__ import annotations

import re

__all__ = ["validate_endpoint"]

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/(.+)$")
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")


def validate_endpoint(endpoint: str, parameter: str) -> str:
    """Check a Zenoh endpoint such as ``tcp/127.0.0.1:7447``; ``ValueError`` naming ``parameter``."""
    if not isinstance(endpoint, str):
        raise ValueError(f"{parameter} must be a string endpoint, got {endpoint!r}")
    match = _ENDPOINT.match(endpoint.strip())
    if match is None:
        raise ValueError(
            f"{parameter} {endpoint!r} is not a Zenoh endpoint like 'tcp/127.0.0.1:7447' "
            "(protocol tcp, udp, tls, quic, ws or unixsock-stream)"
        )
    protocol, address = match.groups()
    address = address.split("#", 1)[0]  # endpoint metadata/config after '#' is Zenoh's business
    if protocol != "unixsock-stream":
        host_port = _HOST_PORT.match(address)
        if host_port is None or not 0 <= int(host_port.group(2)) <= 65535:
            raise ValueError(f"{parameter} {endpoint!r}: address must be host:port with port 0..65535")
    return endpoint.strip()
