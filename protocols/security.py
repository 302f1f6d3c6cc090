"""Secure deployment option: router authentication (Zenoh user/password) and an access-control list.

Who may put what is derived from :class:`~protocols.keys.RigKeys`, never from hand-written key strings:

=============  ==============================================  ==============================================
service        may put (ingress ``put``)                       may subscribe to (``declare_subscriber``)
=============  ==============================================  ==============================================
emulator       ``drive/A/feedback``, ``drive/B/feedback``      ``drive/A/command``, ``drive/B/command``
bridge-a       ``drive/A/feedback``                            ``drive/A/command``
bridge-b       ``drive/B/feedback``                            ``drive/B/command``
controller     ``drive/A/command``                             ``drive/A/feedback``, ``trajectory/A/setpoint``
disturbance    ``drive/B/command``                             ``drive/B/feedback``
trajectory     ``trajectory/{A,B}/{setpoint,knot,cycle}``      ``drive/{A,B}/feedback`` and their record keys
monitor        (nothing)                                       ``record/**``, ``trajectory/*/{knot,cycle}``
launcher       (nothing)                                       ``hil/{rig}/**``
=============  ==============================================  ==============================================

A service that may put a control key (feedback, command, set-point) may also put that key's record copy
``record/<key>`` (:meth:`~protocols.keys.RigKeys.record`), which the monitor records, and nobody else may.

The drive bridges (``rc-hil bridge linudp --axis A|B``, one real drive each) are one identity per axis,
named as they publish health (``bridge-a``, ``bridge-b``). Every service may also put its own health key
``service/{name}/health``, declare its liveliness token there, subscribe to and query every service's
health key. The router's ``default_permission`` is ``deny``: anything not granted above is dropped by
the router, in both directions (ingress: what a service sends to the router; egress: what the router
forwards to a service). The Zenoh user name of a service is its service name, so the router knows which
grant applies; unauthenticated sessions are refused at connection time.

This module is pure (no ``zenoh`` import): it returns plain dicts / JSON5 text and ``(path, value)`` pairs
that :mod:`protocols.session` and :mod:`protocols.router` insert into a ``zenoh.Config``. The settings
were verified with zenoh-python 1.10.2 (``tests/test_security.py``); see ``docs/security.md``.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from protocols.keys import RECORDED_KINDS, Axis, RigKeys, parse_key, validate_name

__all__ = [
    "CREDENTIALS_FILE_SUFFIX",
    "DEFAULT_ROUTER_LISTEN",
    "DEFAULT_ROUTER_LISTEN_TLS",
    "DEFAULT_TLS_HOSTS",
    "DICTIONARY_FILE_NAME",
    "ENV_CREDENTIALS",
    "ENV_PASSWORD",
    "ENV_USER",
    "ROUTER_CONFIG_FILE_NAME",
    "TLS_DIR_NAME",
    "ClientTls",
    "Credentials",
    "Grant",
    "RouterTls",
    "SecurityFiles",
    "Service",
    "TlsMaterial",
    "access_control_config",
    "client_config_entries",
    "credentials_from_env",
    "credentials_toml",
    "dictionary_text",
    "generate_credentials",
    "generate_tls_material",
    "load_credentials",
    "parse_dictionary",
    "router_config",
    "router_config_json5",
    "service_grants",
    "write_security_files",
]

ENV_USER = "RC_HIL_ZENOH_USER"
ENV_PASSWORD = "RC_HIL_ZENOH_PASSWORD"
ENV_CREDENTIALS = "RC_HIL_ZENOH_CREDENTIALS"

DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_ROUTER_LISTEN_TLS = "tls/127.0.0.1:7447"
# Names the router certificate is valid for; clients verify the host they connect to against them.
DEFAULT_TLS_HOSTS = ("localhost", "127.0.0.1")
TLS_DIR_NAME = "tls"
ROUTER_CONFIG_FILE_NAME = "router.json5"
DICTIONARY_FILE_NAME = "credentials.txt"
CREDENTIALS_FILE_SUFFIX = ".credentials.toml"

# 32 random bytes, URL-safe base64 (43 characters of [A-Za-z0-9_-]): no ':' or whitespace, which the
# zenoh dictionary format (one "user:password" per line) cannot carry.
_PASSWORD_BYTES = 32
_SECRET_CHARS = re.compile(r"^[^\s:]+$")


class Service(StrEnum):
    """The identities the access-control list knows; the value is the Zenoh user name and service name."""

    EMULATOR = "emulator"
    BRIDGE_A = "bridge-a"
    BRIDGE_B = "bridge-b"
    CONTROLLER = "controller"
    DISTURBANCE = "disturbance"
    TRAJECTORY = "trajectory"
    MONITOR = "monitor"
    LAUNCHER = "launcher"
    OPERATOR = "operator"


@dataclass(frozen=True, slots=True)
class Grant:
    """What one authenticated identity may do on the bus.

    Parameters
    ----------
    user
        Zenoh user name (also the service name on its health key).
    publishes
        Key-expressions the identity may put, besides its own health key.
    subscribes
        Key-expressions the identity may subscribe to (and the router may forward to it), besides every
        service's health key.
    serves
        Keys it may declare a queryable on and answer queries of (a service's own control key).
    queries
        Key-expressions it may send queries to (the operator's: every service's control key).
    """

    user: str
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    speaks_for: tuple[str, ...] = ()
    """Services whose health key and liveliness token this identity may also put and declare: the
    services behind a router-to-router link (:mod:`protocols.security_link`)."""
    zid: str | None = None
    """Match the identity by Zenoh id instead of user name: a linked router that this router connects
    to does not authenticate to it (user/password goes from the connecting side to the listening one)."""

    def __post_init__(self) -> None:
        _check_user(self.user, "user")
        for name in self.speaks_for:
            validate_name(name, "speaks_for")
        object.__setattr__(self, "speaks_for", tuple(self.speaks_for))
        if self.zid is not None and not re.fullmatch(r"[1-9a-f][0-9a-f]{0,31}", self.zid):
            raise ValueError(
                f"zid must be 1 to 32 lower-case hex digits, not starting with 0, got {self.zid!r}"
            )
        for name in ("publishes", "subscribes", "serves", "queries"):
            value = getattr(self, name)
            if isinstance(value, str) or not all(isinstance(k, str) and k for k in value):
                raise ValueError(f"{name} must be a sequence of non-empty key-expressions, got {value!r}")
            object.__setattr__(self, name, tuple(value))


def service_grants(keys: RigKeys, services: Iterable[str | Service] = tuple(Service)) -> dict[str, Grant]:
    """Least-privilege grants of the rc-hil services (the table in the module docstring).

    Parameters
    ----------
    keys
        The rig's key builder; every granted key comes from it.
    services
        Which identities to include (default: all of :class:`Service`).

    Returns
    -------
    dict
        Service name -> :class:`Grant`.

    Raises
    ------
    ValueError
        If a name in ``services`` is not a :class:`Service`.
    """
    drive_feedback = tuple(keys.feedback(axis) for axis in Axis)
    drive_commands = tuple(keys.command(axis) for axis in Axis)
    trajectory_out = tuple(
        key for axis in Axis for key in (keys.setpoint(axis), keys.knot(axis), keys.cycle(axis))
    )
    table = {
        Service.EMULATOR: (drive_feedback, drive_commands),
        # One real drive per bridge: its axis only, as `rc-hil bridge linudp --axis` serves.
        Service.BRIDGE_A: ((keys.feedback(Axis.A),), (keys.command(Axis.A),)),
        Service.BRIDGE_B: ((keys.feedback(Axis.B),), (keys.command(Axis.B),)),
        Service.CONTROLLER: ((keys.command(Axis.A),), (keys.feedback(Axis.A), keys.setpoint(Axis.A))),
        Service.DISTURBANCE: ((keys.command(Axis.B),), (keys.feedback(Axis.B),)),
        # Drive feedback directly, or batched from its record key (with a set-point lookahead).
        Service.TRAJECTORY: (trajectory_out, drive_feedback + tuple(keys.record(k) for k in drive_feedback)),
        Service.MONITOR: ((), keys.monitored()),
        Service.LAUNCHER: ((), (keys.everything(),)),
        # Live commands (protocols.control): only the operator asks; it reads what `rc-hil status` shows.
        Service.OPERATOR: ((), tuple(keys.record(k) for k in drive_feedback)),
    }
    # Every service but the two tools answers live commands on its own control key and records the
    # ones it took on its own event key.
    tools = (Service.LAUNCHER, Service.OPERATOR)
    grants: dict[str, Grant] = {}
    for name in services:
        try:
            service = Service(name)
        except ValueError:
            known = ", ".join(s.value for s in Service)
            raise ValueError(f"services: {name!r} is not one of {known}") from None
        publishes, subscribes = table[service]
        # Whoever may publish a control key may publish its record copy (and nobody else).
        records = tuple(keys.record(key) for key in publishes if parse_key(key).kind in RECORDED_KINDS)
        serves: tuple[str, ...] = ()
        events: tuple[str, ...] = ()
        if service not in tools:
            serves, events = (keys.control(service.value),), (keys.event(service.value),)
        queries = (keys.all_control(),) if service is Service.OPERATOR else ()
        grants[service.value] = Grant(
            service.value, publishes + records + events, subscribes, serves, queries
        )
    return grants


def _rule(rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, object]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(dict.fromkeys(key_exprs)),  # de-duplicated, order kept
    }


def access_control_config(
    keys: RigKeys, grants: Mapping[str, Grant], require_certificate: bool = False
) -> dict[str, object]:
    """The router's ``access_control`` block: default deny, one subject and one policy per identity.

    Per identity ``u`` (subject ``usernames: [u]``) the rules allow:

    * ingress ``put`` on ``u``'s publishes and its own health key;
    * ingress ``declare_subscriber`` on ``u``'s subscribes and every health key;
    * ingress ``liveliness_token`` on its own health key, ``liveliness_query`` and
      ``declare_liveliness_subscriber`` on every health key;
    * egress ``put`` (delivery to ``u``) on ``u``'s subscribes and every health key;
    * egress ``liveliness_token`` on every health key (liveliness queries and subscribers see tokens);
    * egress ``declare_subscriber`` on ``hil/{rig}/**``, so a publisher learns of every subscriber that
      wants its key (a declaration carries no data).

    * for a service that ``serves`` its control key: ingress ``declare_queryable`` and ``reply`` there,
      egress ``query`` (queries delivered to it) there;
    * for the identity that ``queries`` (the operator): ingress ``query``, egress ``reply`` on those keys.

    Everything else (other queries and queryables, deletes, other keys) falls to
    ``default_permission: deny``: only the operator may send a live command.

    Parameters
    ----------
    keys
        The rig's key builder.
    grants
        Identity -> :class:`Grant`, e.g. from :func:`service_grants`.
    require_certificate
        With mutual TLS: a subject matches only if the user name *and* the client certificate's common
        name are both ``u`` (zenoh ANDs the properties of one subject).

    Returns
    -------
    dict
        JSON-ready value of the ``access_control`` config key.
    """
    if not grants:
        raise ValueError("grants must name at least one identity")
    rules: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    subjects: list[dict[str, object]] = []
    all_health = keys.all_health()
    for name, grant in grants.items():
        if name != grant.user:
            raise ValueError(f"grants: key {name!r} differs from its grant's user {grant.user!r}")
        own_health = [keys.health(user) for user in (grant.user, *grant.speaks_for)]
        user_rules = [
            _rule(f"{name}/ingress/put", "ingress", ["put"], [*grant.publishes, *own_health]),
            _rule(
                f"{name}/ingress/declare_subscriber",
                "ingress",
                ["declare_subscriber"],
                [*grant.subscribes, all_health],
            ),
            _rule(f"{name}/ingress/liveliness_token", "ingress", ["liveliness_token"], own_health),
            _rule(
                f"{name}/ingress/liveliness",
                "ingress",
                ["liveliness_query", "declare_liveliness_subscriber"],
                [all_health],
            ),
            _rule(f"{name}/egress/put", "egress", ["put"], [*grant.subscribes, all_health]),
            _rule(f"{name}/egress/liveliness_token", "egress", ["liveliness_token"], [all_health]),
            _rule(f"{name}/egress/declare_subscriber", "egress", ["declare_subscriber"], [keys.everything()]),
        ]
        if grant.serves:  # a service's queryable: declared by it, queries delivered to it, its replies out
            user_rules += [
                _rule(f"{name}/ingress/queryable", "ingress", ["declare_queryable", "reply"], grant.serves),
                _rule(f"{name}/egress/query", "egress", ["query"], grant.serves),
            ]
        if grant.queries:  # the operator: its queries in, the replies delivered to it
            user_rules += [
                _rule(f"{name}/ingress/query", "ingress", ["query"], grant.queries),
                _rule(f"{name}/egress/reply", "egress", ["reply", "declare_queryable"], grant.queries),
            ]
        rules.extend(user_rules)
        subject: dict[str, object] = {"id": name, "usernames": [grant.user]}
        if grant.zid is not None:
            subject = {"id": name, "zids": [grant.zid]}
        elif require_certificate:
            subject["cert_common_names"] = [grant.user]
        subjects.append(subject)
        policies.append({"id": name, "rules": [r["id"] for r in user_rules], "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _check_user(user: object, parameter: str) -> str:
    validate_name(user, parameter)
    assert isinstance(user, str)
    if not _SECRET_CHARS.match(user):
        raise ValueError(f"{parameter} {user!r} must not contain ':' or whitespace")
    return user


def _check_password(password: object, parameter: str) -> str:
    if not isinstance(password, str) or not password:
        raise ValueError(f"{parameter} must be a non-empty string")
    if not _SECRET_CHARS.match(password):
        raise ValueError(f"{parameter} must not contain ':' or whitespace")
    return password


@dataclass(frozen=True, slots=True)
class ClientTls:
    """PEM files a client session needs for mutual TLS (paths as the client process sees them)."""

    root_ca_certificate: str
    connect_certificate: str
    connect_private_key: str

    def __post_init__(self) -> None:
        for name in ("root_ca_certificate", "connect_certificate", "connect_private_key"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ValueError(f"tls.{name} must be a non-empty path, got {value!r}")


@dataclass(frozen=True, slots=True)
class RouterTls:
    """PEM files of the router's TLS listener (paths as the router process sees them)."""

    root_ca_certificate: str
    listen_certificate: str
    listen_private_key: str


@dataclass(frozen=True, slots=True)
class Credentials:
    """One identity's Zenoh user name, password (``repr`` hides it) and, with TLS, its certificate."""

    user: str
    password: str = field(repr=False)
    tls: ClientTls | None = None

    def __post_init__(self) -> None:
        _check_user(self.user, "user")
        _check_password(self.password, "password")


def generate_credentials(users: Iterable[str]) -> dict[str, Credentials]:
    """Fresh random credentials, one per user.

    Passwords come from :mod:`secrets` (the OS's cryptographic generator), on purpose not from a seeded
    generator: they must not be reproducible.

    Raises
    ------
    ValueError
        If ``users`` is empty, repeats a name, or a name is not a valid user name.
    """
    names = [_check_user(u, "users") for u in users]
    if not names:
        raise ValueError("users must name at least one identity")
    if len(set(names)) != len(names):
        raise ValueError(f"users must be distinct, got {names!r}")
    return {u: Credentials(u, secrets.token_urlsafe(_PASSWORD_BYTES)) for u in names}


def dictionary_text(credentials: Iterable[Credentials]) -> str:
    """The router's ``transport/auth/usrpwd/dictionary_file`` content: one ``user:password`` per line."""
    lines = [f"{c.user}:{c.password}" for c in credentials]
    if not lines:
        raise ValueError("credentials must not be empty")
    return "\n".join(lines) + "\n"


def parse_dictionary(text: str, source: str = "dictionary") -> dict[str, Credentials]:
    """Parse the zenoh dictionary format (``user:password`` per line; blank lines ignored).

    Raises
    ------
    ValueError
        Naming ``source`` and the line number for a malformed line or a repeated user.
    """
    result: dict[str, Credentials] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        user, sep, password = line.partition(":")
        if not sep:
            raise ValueError(f"{source} line {number}: expected 'user:password'")
        try:
            creds = Credentials(user, password)
        except ValueError as exc:
            raise ValueError(f"{source} line {number}: {exc}") from None
        if user in result:
            raise ValueError(f"{source} line {number}: user {user!r} appears twice")
        result[user] = creds
    return result


def credentials_toml(credentials: Credentials) -> str:
    """A per-service credentials file (TOML), as read back by :func:`load_credentials`."""
    # json.dumps gives a valid TOML basic string (TOML basic strings use JSON's escapes).
    text = (
        f"# Zenoh credentials of rc-hil service {credentials.user!r}: keep private (file mode 0600).\n"
        f"user = {json.dumps(credentials.user)}\n"
        f"password = {json.dumps(credentials.password)}\n"
    )
    if credentials.tls is not None:
        text += "\n[tls]\n" + "".join(
            f"{name} = {json.dumps(getattr(credentials.tls, name))}\n"
            for name in ("root_ca_certificate", "connect_certificate", "connect_private_key")
        )
    return text


def _tls_from_toml(table: object, file: Path) -> ClientTls | None:
    """The optional ``[tls]`` table; relative paths are taken relative to the credentials file."""
    if table is None:
        return None
    if not isinstance(table, dict):
        raise ValueError("tls must be a table")
    names = ("root_ca_certificate", "connect_certificate", "connect_private_key")
    missing = [n for n in names if not isinstance(table.get(n), str) or not table[n]]
    if missing:
        raise ValueError(f"tls: string key(s) {', '.join(missing)} missing")
    return ClientTls(*(str(file.parent / table[n]) for n in names))  # an absolute path stays as is


def load_credentials(path: str | os.PathLike[str], user: str | None = None) -> Credentials:
    """Load one identity's credentials from a TOML file (``user``/``password``) or a zenoh dictionary.

    Parameters
    ----------
    path
        A ``.toml`` file with string keys ``user`` and ``password`` and an optional ``[tls]`` table
        (``root_ca_certificate``, ``connect_certificate``, ``connect_private_key``), or a dictionary file
        (``user:password`` lines).
    user
        Which entry to take from a dictionary with several lines (required then); for TOML, if given it
        must match the file's ``user``.

    Raises
    ------
    ValueError
        Naming the file and the problem (unreadable, malformed, missing key, unknown user).
    """
    file = Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"credentials file {str(file)!r} cannot be read: {exc}") from None
    if file.suffix == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"credentials file {str(file)!r} is not valid TOML: {exc}") from None
        missing = [k for k in ("user", "password") if not isinstance(data.get(k), str)]
        if missing:
            raise ValueError(f"credentials file {str(file)!r}: string key(s) {', '.join(missing)} missing")
        try:
            creds = Credentials(data["user"], data["password"], _tls_from_toml(data.get("tls"), file))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"credentials file {str(file)!r}: {exc}") from None
        if user is not None and user != creds.user:
            raise ValueError(f"credentials file {str(file)!r} is for user {creds.user!r}, not {user!r}")
        return creds
    entries = parse_dictionary(text, source=f"credentials file {str(file)!r}")
    if user is not None:
        if user not in entries:
            raise ValueError(f"credentials file {str(file)!r} has no user {user!r}")
        return entries[user]
    if len(entries) != 1:
        raise ValueError(
            f"credentials file {str(file)!r} has {len(entries)} entries; name the user "
            f"(${ENV_USER}) to pick one"
        )
    return next(iter(entries.values()))


def credentials_from_env(env: Mapping[str, str] | None = None) -> Credentials | None:
    """Client credentials from the environment, or ``None`` when none are configured.

    ``RC_HIL_ZENOH_CREDENTIALS`` (a file for :func:`load_credentials`; ``RC_HIL_ZENOH_USER`` picks the
    entry of a multi-user dictionary) wins over ``RC_HIL_ZENOH_USER`` + ``RC_HIL_ZENOH_PASSWORD``.

    Raises
    ------
    ValueError
        If only one of user / password is set, or the file is bad.
    """
    environ = os.environ if env is None else env
    path = environ.get(ENV_CREDENTIALS, "").strip()
    user = environ.get(ENV_USER, "").strip() or None
    if path:
        return load_credentials(path, user)
    password = environ.get(ENV_PASSWORD, "")
    if user is None and not password:
        return None
    if user is None:
        raise ValueError(f"{ENV_PASSWORD} is set but {ENV_USER} is not")
    if not password:
        raise ValueError(f"{ENV_USER} is set but neither {ENV_PASSWORD} nor {ENV_CREDENTIALS} is")
    return Credentials(user, password)


def client_config_entries(credentials: Credentials) -> list[tuple[str, str]]:
    """``(path, json5 value)`` pairs for ``zenoh.Config.insert_json5`` that authenticate a session.

    A node session in the secure deployment must also be in client mode (see ``docs/security.md``) and,
    with TLS, connect to a ``tls/...`` endpoint whose host is named in the router certificate.
    """
    entries = [
        ("transport/auth/usrpwd/user", json.dumps(credentials.user)),
        ("transport/auth/usrpwd/password", json.dumps(credentials.password)),
    ]
    if credentials.tls is not None:
        tls = credentials.tls
        entries += [
            ("transport/link/tls/root_ca_certificate", json.dumps(tls.root_ca_certificate)),
            ("transport/link/tls/connect_certificate", json.dumps(tls.connect_certificate)),
            ("transport/link/tls/connect_private_key", json.dumps(tls.connect_private_key)),
            # Without enable_mtls the client does not present its certificate at all.
            ("transport/link/tls/enable_mtls", "true"),
        ]
    return entries


def router_config(
    keys: RigKeys,
    grants: Mapping[str, Grant],
    dictionary_file: str | os.PathLike[str],
    listen: Sequence[str] = (DEFAULT_ROUTER_LISTEN,),
    tls: RouterTls | None = None,
) -> dict[str, object]:
    """Full router configuration: user/password authentication plus :func:`access_control_config`.

    Usable by the embedded Python router (``zenoh.Config.from_json5``) and by ``zenohd -c`` alike.

    Parameters
    ----------
    keys
        The rig's key builder.
    grants
        Identity -> :class:`Grant`.
    dictionary_file
        Path of the ``user:password`` file *as the router process sees it* (inside its container).
    listen
        Router endpoints (all ``tls/...`` when ``tls`` is given).
    tls
        Mutual TLS: only ``tls`` links are accepted, every client must present a certificate signed by
        ``root_ca_certificate``, and the ACL also matches the certificate's common name.
    """
    if isinstance(listen, str) or not listen:
        raise ValueError(f"listen must be a non-empty sequence of endpoints, got {listen!r}")
    if not str(dictionary_file):
        raise ValueError("dictionary_file must be a path")
    transport: dict[str, object] = {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}}
    if tls is not None:
        plain = [e for e in listen if not e.startswith("tls/")]
        if plain:
            raise ValueError(f"listen {plain!r}: with TLS every router endpoint must be tls/...")
        transport["link"] = {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate": tls.root_ca_certificate,
                "listen_certificate": tls.listen_certificate,
                "listen_private_key": tls.listen_private_key,
                "enable_mtls": True,
            },
        }
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": transport,
        "access_control": access_control_config(keys, grants, require_certificate=tls is not None),
    }


def router_config_json5(config: Mapping[str, object]) -> str:
    """Serialise a router config (JSON is valid JSON5) with a header comment."""
    header = (
        "// rc-hil router: user/password authentication and access control (see docs/security.md).\n"
        "// Generated by `rc-hil security init`; regenerate rather than edit by hand.\n"
    )
    return header + json.dumps(config, indent=2) + "\n"


@dataclass(frozen=True, slots=True)
class TlsMaterial:
    """PEM files written by :func:`generate_tls_material` (paths on the machine that generated them)."""

    root_ca_certificate: Path
    router_certificate: Path
    router_private_key: Path
    certificates: dict[str, tuple[Path, Path]]  # user -> (certificate, private key)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _san(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _leaf_certificate(
    common_name: str,
    hosts: Sequence[str],
    server: bool,
    ca_certificate: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    not_before: datetime.datetime,
    not_after: datetime.datetime,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    authority = x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key())
    certificate = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_certificate.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(_san(hosts), critical=False)
        .add_extension(authority, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return certificate, key


def _certificate_pem(certificate: x509.Certificate) -> str:
    return certificate.public_bytes(serialization.Encoding.PEM).decode("ascii")


def _key_pem(key: ec.EllipticCurvePrivateKey) -> str:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    ).decode("ascii")


def generate_tls_material(
    directory: str | os.PathLike[str],
    users: Iterable[str],
    hosts: Sequence[str] = DEFAULT_TLS_HOSTS,
    valid_days: int = 365,
    now: datetime.datetime | None = None,
) -> TlsMaterial:
    """Write a fresh private CA, a router certificate and one client certificate per user (EC P-256).

    The CA's private key is not written: it only signs this set. To add an identity or rotate, generate
    a new set (``rc-hil security init --tls --force``).

    Parameters
    ----------
    directory
        Output directory (created if missing); private keys get mode 0600.
    users
        Client identities; each certificate's common name is the user name (the ACL's
        ``cert_common_names``).
    hosts
        DNS names / IP addresses clients use to reach the router (the certificate's subject alternative
        names; clients verify them).
    valid_days
        Validity of every certificate, from ``now``.
    now
        Start of validity (default: the current UTC time, minus 5 min of clock-skew margin).
    """
    names = [_check_user(u, "users") for u in users]
    if not names:
        raise ValueError("users must name at least one identity")
    if isinstance(hosts, str) or not hosts or not all(isinstance(h, str) and h for h in hosts):
        raise ValueError(f"hosts must be a non-empty sequence of host names, got {hosts!r}")
    if not isinstance(valid_days, int) or valid_days < 1:
        raise ValueError(f"valid_days must be a positive integer, got {valid_days!r}")
    start = (now or datetime.datetime.now(datetime.UTC)) - datetime.timedelta(minutes=5)
    end = start + datetime.timedelta(days=valid_days)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_certificate = (
        x509.CertificateBuilder()
        .subject_name(_name("rc-hil private CA"))
        .issuer_name(_name("rc-hil private CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    material = TlsMaterial(
        root_ca_certificate=out / "ca.pem",
        router_certificate=out / "router.pem",
        router_private_key=out / "router-key.pem",
        certificates={u: (out / f"{u}.pem", out / f"{u}-key.pem") for u in names},
    )
    material.root_ca_certificate.write_text(_certificate_pem(ca_certificate), encoding="ascii")
    leaves = [("router", hosts, True, material.router_certificate, material.router_private_key)]
    leaves += [(u, [u], False, cert, key) for u, (cert, key) in material.certificates.items()]
    for common_name, leaf_hosts, server, cert_path, key_path in leaves:
        certificate, key = _leaf_certificate(
            common_name, leaf_hosts, server, ca_certificate, ca_key, start, end
        )
        cert_path.write_text(_certificate_pem(certificate), encoding="ascii")
        _write_private(key_path, _key_pem(key))
    return material


@dataclass(frozen=True, slots=True)
class SecurityFiles:
    """Paths written by :func:`write_security_files`."""

    router_config: Path
    dictionary: Path
    credentials: dict[str, Path]
    tls: TlsMaterial | None = None


def _write_private(path: Path, text: str) -> None:
    # Created 0600 from the start, so the secret is never readable by others, not even briefly.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as handle:
        handle.write(text)
    os.chmod(path, 0o600)


def write_security_files(
    out_dir: str | os.PathLike[str],
    keys: RigKeys,
    services: Iterable[str | Service] = tuple(Service),
    listen: Sequence[str] | None = None,
    mount_dir: str | None = None,
    tls: bool = False,
    tls_hosts: Sequence[str] = DEFAULT_TLS_HOSTS,
    overwrite: bool = False,
) -> SecurityFiles:
    """Generate fresh credentials and write the router config, dictionary and per-service files.

    Writes ``router.json5``, ``credentials.txt`` (the router's dictionary) and
    ``<service>.credentials.toml`` per service into ``out_dir``, and with ``tls`` a ``tls/`` directory of
    PEM files (:func:`generate_tls_material`). Secrets get mode 0600.

    Parameters
    ----------
    out_dir
        Output directory (created if missing).
    keys
        The rig's key builder.
    services
        Identities to create (default: every :class:`Service`).
    listen
        Router endpoints written into ``router.json5`` (default ``tcp/127.0.0.1:7447``, with TLS
        ``tls/127.0.0.1:7447``).
    mount_dir
        Directory where the router and the services see ``out_dir`` (e.g. a container mount point); the
        paths written into ``router.json5`` and the credential files start with it. Default: ``out_dir``
        as an absolute path.
    tls
        Also generate certificates and require mutual TLS (see :func:`router_config`).
    tls_hosts
        Host names / addresses the router certificate is valid for (with ``tls``).
    overwrite
        Replace existing files; otherwise an existing file is an error (old credentials stay valid).

    Raises
    ------
    FileExistsError
        If a file exists and ``overwrite`` is false.
    """
    directory = Path(out_dir).resolve()
    grants = service_grants(keys, services)
    if listen is None:
        listen = (DEFAULT_ROUTER_LISTEN_TLS if tls else DEFAULT_ROUTER_LISTEN,)
    seen_as = mount_dir.rstrip("/") if mount_dir else str(directory)
    if not seen_as:
        raise ValueError("mount_dir must not be '/' or empty")
    dictionary = directory / DICTIONARY_FILE_NAME
    credentials = {u: directory / f"{u}{CREDENTIALS_FILE_SUFFIX}" for u in grants}
    targets = [directory / ROUTER_CONFIG_FILE_NAME, dictionary, *credentials.values()]
    if tls:
        targets.append(directory / TLS_DIR_NAME)
    existing = [str(p) for p in targets if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(
            f"out_dir already has {', '.join(existing)}; "
            "pass overwrite (rc-hil security init --force) to replace them"
        )
    directory.mkdir(parents=True, exist_ok=True)
    material = None
    router_tls = None
    client_tls: dict[str, ClientTls | None] = dict.fromkeys(grants)
    if tls:
        material = generate_tls_material(directory / TLS_DIR_NAME, grants, tls_hosts)

        def seen(path: Path) -> str:
            return f"{seen_as}/{path.relative_to(directory)}"

        router_tls = RouterTls(
            seen(material.root_ca_certificate),
            seen(material.router_certificate),
            seen(material.router_private_key),
        )
        for user, (cert, key) in material.certificates.items():
            client_tls[user] = ClientTls(seen(material.root_ca_certificate), seen(cert), seen(key))
    creds = generate_credentials(grants)
    config = router_config(keys, grants, f"{seen_as}/{DICTIONARY_FILE_NAME}", listen, router_tls)
    files = SecurityFiles(directory / ROUTER_CONFIG_FILE_NAME, dictionary, credentials, material)
    files.router_config.write_text(router_config_json5(config), encoding="utf-8")
    _write_private(dictionary, dictionary_text(creds.values()))
    for user, path in credentials.items():
        _write_private(path, credentials_toml(Credentials(user, creds[user].password, client_tls[user])))
    return files
