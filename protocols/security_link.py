"""Secure split rig (issue 21): one authenticated router per host, the routers linked, an ACL on both.

The drive host (emulator or drive bridges) and the control host (controller, disturbance, trajectory,
monitor) each run a router with user/password authentication and a deny-by-default access list
(:mod:`protocols.access`). The control host's router connects to the drive host's and authenticates
there as the link identity :data:`CONTROL_LINK_USER`; on the drive router that identity is granted what
the control host's services need together, and nothing else. The drive router does not authenticate to the
control router (Zenoh's user/password goes from the connecting side to the listening one), so on the
control router the link is matched by the drive router's Zenoh id, fixed in its configuration
(:data:`DRIVE_LINK_USER`'s subject), and granted what the drive host's services need together.

Facts this relies on (zenoh-python 1.10.2, checked with two routers in one process and in
``tests/test_two_hosts.py``): a router config may hold a dictionary (for its clients) and a user/password
(for its outgoing link) at once; the ACL applies to router faces as to clients, so with default deny and
no policy for the link nothing crosses it; an ACL subject can match a peer by ``zids``.

Like :mod:`protocols.security_files` this module is pure: it writes files (certificates too, so it imports
``cryptography``), it does not import ``zenoh``.
"""

from __future__ import annotations

import secrets
import shutil
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from protocols.access import Grant, Service, service_grants
from protocols.credentials import (
    CREDENTIALS_FILE_SUFFIX,
    DICTIONARY_FILE_NAME,
    ClientTls,
    Credentials,
    credentials_toml,
    dictionary_text,
    generate_credentials,
)
from protocols.keys import RigKeys
from protocols.router_config import ROUTER_CONFIG_FILE_NAME, RouterTls, router_config, router_config_json5
from protocols.security_files import TLS_DIR_NAME, TlsMaterial, generate_tls_material, write_private

__all__ = [
    "CONTROL_LINK_USER",
    "CONTROL_SERVICES",
    "DRIVE_LINK_USER",
    "DRIVE_SERVICES",
    "SplitFiles",
    "describe",
    "link_grant",
    "write_split_security_files",
]

CONTROL_LINK_USER = "router-control"
"""The control host's router, as the drive host's router knows it (a user of its dictionary)."""
DRIVE_LINK_USER = "router-drive"
"""The drive host's router, as the control host's router knows it (by Zenoh id)."""
DRIVE_SERVICES: tuple[Service, ...] = (Service.EMULATOR, Service.BRIDGE_A, Service.BRIDGE_B, Service.LAUNCHER)
CONTROL_SERVICES: tuple[Service, ...] = (
    Service.CONTROLLER,
    Service.DISTURBANCE,
    Service.TRAJECTORY,
    Service.MONITOR,
    Service.LAUNCHER,
    Service.OPERATOR,
)
DRIVE_DIR = "drive"
CONTROL_DIR = "control"


def link_grant(keys: RigKeys, user: str, services: Iterable[str | Service], zid: str | None = None) -> Grant:
    """The grant of a router link: together, what the services behind it may do, and nothing more.

    Parameters
    ----------
    keys
        The rig's key builder.
    user
        The link's identity (the connecting router's user name, or a name for a zid subject).
    services
        The services on the far side of the link.
    zid
        Match the link by the far router's Zenoh id (the router this one connects to) instead of a user.
    """
    grants = service_grants(keys, services)

    def union(field: str) -> tuple[str, ...]:
        return tuple(dict.fromkeys(k for g in grants.values() for k in getattr(g, field)))

    # Live commands cross the link too: the far side's queryables (serves) and the operator's queries.
    return Grant(
        user,
        union("publishes"),
        union("subscribes"),
        union("serves"),
        union("queries"),
        speaks_for=tuple(grants),
        zid=zid,
    )


@dataclass(frozen=True, slots=True)
class SplitFiles:
    """Where :func:`write_split_security_files` wrote each host's files."""

    drive_router_config: Path
    control_router_config: Path
    credentials: dict[str, dict[str, Path]]
    """Host (``drive``, ``control``) -> service -> its credentials file."""


def _host_tls(
    material: TlsMaterial, directory: Path, users: Iterable[str]
) -> tuple[RouterTls, dict[str, ClientTls]]:
    """Copy the CA, the router's pair and ``users``' pairs into ``<directory>/tls``; their paths there."""
    tls_dir = directory / TLS_DIR_NAME
    tls_dir.mkdir(parents=True, exist_ok=True)

    def copy(path: Path) -> str:
        target = tls_dir / path.name
        shutil.copy2(path, target)  # keeps the private keys' mode 0600
        return str(target)

    ca = copy(material.root_ca_certificate)
    router = RouterTls(ca, copy(material.router_certificate), copy(material.router_private_key))
    clients = {}
    for user in users:
        certificate, key = material.certificates[user]
        clients[user] = ClientTls(ca, copy(certificate), copy(key))
    return router, clients


def _host_files(
    directory: Path,
    keys: RigKeys,
    services: Sequence[Service],
    link: Grant,
    listen: Sequence[str],
    extra: Mapping[str, object],
    overwrite: bool,
    tls: TlsMaterial | None = None,
    link_certificate: str | None = None,
) -> tuple[Path, dict[str, Path]]:
    """One host's router.json5, dictionary and service credentials; the config may hold a secret (0600).

    With ``tls`` the host's ``tls/`` gets the CA, the router's pair, each service's pair and (for the
    connecting router) the pair of ``link_certificate``, which the router presents on its link.
    """
    grants = {**service_grants(keys, services), link.user: link}
    router = directory / ROUTER_CONFIG_FILE_NAME
    dictionary = directory / DICTIONARY_FILE_NAME
    credentials = {s.value: directory / f"{s.value}{CREDENTIALS_FILE_SUFFIX}" for s in services}
    existing = [str(p) for p in (router, dictionary, *credentials.values()) if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(
            f"{directory} already has {', '.join(existing)}; pass overwrite (--force) to replace them"
        )
    directory.mkdir(parents=True, exist_ok=True)
    creds = generate_credentials(credentials)
    router_tls, client_tls = None, {}
    if tls is not None:
        own = [*credentials, *([link_certificate] if link_certificate else [])]
        router_tls, client_tls = _host_tls(tls, directory, own)
    config = router_config(keys, grants, str(dictionary), listen, router_tls)
    if link_certificate is not None:
        link_tls = client_tls[link_certificate]
        extra = {
            **extra,
            "transport/link/tls/connect_certificate": link_tls.connect_certificate,
            "transport/link/tls/connect_private_key": link_tls.connect_private_key,
        }
    for path, value in extra.items():  # "a/b/c" -> nested keys
        node: dict[str, object] = config
        *parents, leaf = path.split("/")
        for part in parents:
            child = node.setdefault(part, {})
            assert isinstance(child, dict)
            node = child
        node[leaf] = value
    write_private(router, router_config_json5(config))
    write_private(dictionary, dictionary_text(creds.values()))
    for user, path in credentials.items():
        write_private(path, credentials_toml(Credentials(user, creds[user].password, client_tls.get(user))))
    return router, credentials


def write_split_security_files(
    out_dir: str | Path,
    keys: RigKeys,
    drive_router: str,
    drive_listen: Sequence[str] | None = None,
    control_listen: Sequence[str] | None = None,
    drive_services: Sequence[str | Service] = DRIVE_SERVICES,
    control_services: Sequence[str | Service] = CONTROL_SERVICES,
    overwrite: bool = False,
    tls: bool = False,
    tls_hosts: Sequence[str] | None = None,
) -> SplitFiles:
    """Write ``<out>/drive/`` and ``<out>/control/``: each host's router config, dictionary, credentials.

    Copy ``drive/`` to the drive host and ``control/`` to the control host; each router runs with
    ``rc-hil router --config <dir>/router.json5`` and each service with
    ``RC_HIL_ZENOH_CREDENTIALS=<dir>/<service>.credentials.toml``, connected to its own host's router.

    Parameters
    ----------
    out_dir
        Output directory (created if missing).
    keys
        The rig's key builder.
    drive_router
        The drive host's router as the control host reaches it (``tcp/<drive-host>:7447``, with ``tls``
        ``tls/<drive-host>:7447``): the control router's connect endpoint and, unless ``drive_listen``
        says otherwise, where the drive router listens.
    drive_listen, control_listen
        Listen endpoints of each router (default control: ``tcp/127.0.0.1:7447``, with TLS ``tls/...``).
    drive_services, control_services
        The identities of each host.
    overwrite
        Replace existing files (fresh secrets); otherwise an existing file is an error.
    tls
        Mutual TLS on every link, the router-to-router link included: one private CA signs both
        routers' certificate (valid for ``tls_hosts``, default the drive router's host, ``localhost``
        and ``127.0.0.1``), each service's, and ``router-control``'s, which the control router presents
        to the drive router; the ACLs then also require the certificate's common name. A ``launcher``
        identity exists on both hosts and so shares its certificate (not its password).
    """
    directory = Path(out_dir).resolve()
    drive = tuple(Service(s) for s in drive_services)
    control = tuple(Service(s) for s in control_services)
    if control_listen is None:
        control_listen = ("tls/127.0.0.1:7447",) if tls else ("tcp/127.0.0.1:7447",)
    links = [drive_router, *(drive_listen or ()), *control_listen]
    mismatched = [e for e in links if e.startswith("tls/") != tls]
    if mismatched:
        wanted = "tls/..." if tls else "plain (--tls for tls/...)"
        raise ValueError(f"endpoints {mismatched}: {'with' if tls else 'without'} TLS each must be {wanted}")
    material = None
    if tls:
        host = drive_router.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
        users = dict.fromkeys([*(s.value for s in drive), *(s.value for s in control), CONTROL_LINK_USER])
        material = generate_tls_material(
            directory / ".tls-all", users, tuple(tls_hosts or dict.fromkeys((host, "localhost", "127.0.0.1")))
        )
    drive_zid = secrets.choice("123456789abcdef") + secrets.token_hex(16)[1:]
    link_password = secrets.token_urlsafe(32)
    try:
        # The drive router knows the control router by user name (it authenticates when it connects) ...
        to_control = link_grant(keys, CONTROL_LINK_USER, control)
        drive_config, drive_credentials = _host_files(
            directory / DRIVE_DIR,
            keys,
            drive,
            to_control,
            list(drive_listen or (drive_router,)),
            {"id": drive_zid},
            overwrite,
            material,
        )
        # ... and admits it with a password of its dictionary, added here (the link identity has no file).
        with (directory / DRIVE_DIR / DICTIONARY_FILE_NAME).open("a", encoding="utf-8") as handle:
            handle.write(f"{CONTROL_LINK_USER}:{link_password}\n")
        # The control router knows the drive router by its fixed Zenoh id.
        to_drive = link_grant(keys, DRIVE_LINK_USER, drive, zid=drive_zid)
        control_config, control_credentials = _host_files(
            directory / CONTROL_DIR,
            keys,
            control,
            to_drive,
            list(control_listen),
            {
                "connect/endpoints": [drive_router],
                "transport/auth/usrpwd/user": CONTROL_LINK_USER,
                "transport/auth/usrpwd/password": link_password,
            },
            overwrite,
            material,
            CONTROL_LINK_USER if tls else None,
        )
    finally:
        if material is not None:
            shutil.rmtree(directory / ".tls-all")  # each host has its copies; the set is not kept twice
    return SplitFiles(
        drive_config,
        control_config,
        {DRIVE_DIR: drive_credentials, CONTROL_DIR: control_credentials},
    )


def describe(files: SplitFiles) -> str:
    """What to copy where, for ``rc-hil security split``."""
    lines = [
        f"drive host: rc-hil router --config {files.drive_router_config}",
        f"control host: rc-hil router --config {files.control_router_config}",
    ]
    for host, services in files.credentials.items():
        for service, path in services.items():
            lines.append(f"{host} host, {service}: RC_HIL_ZENOH_CREDENTIALS={path}")
    return "\n".join(lines)
