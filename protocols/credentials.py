"""Secure deployment, the identities' secrets: Zenoh user/password (and TLS file paths) of one identity.

Generated fresh (:func:`generate_credentials`), written as the router's dictionary and per-service TOML
files, read back by a node from the environment (:func:`credentials_from_env`) and turned into the
``zenoh.Config`` entries that authenticate its session (:func:`client_config_entries`). Pure: no
``zenoh``, no ``cryptography``. The access list is :mod:`protocols.access`.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from protocols.keys import validate_name

__all__ = [
    "CREDENTIALS_FILE_SUFFIX",
    "DICTIONARY_FILE_NAME",
    "ENV_CREDENTIALS",
    "ENV_PASSWORD",
    "ENV_USER",
    "ClientTls",
    "Credentials",
    "check_user",
    "client_config_entries",
    "credentials_from_env",
    "credentials_toml",
    "dictionary_text",
    "generate_credentials",
    "load_credentials",
    "parse_dictionary",
]

ENV_USER = "RC_HIL_ZENOH_USER"
ENV_PASSWORD = "RC_HIL_ZENOH_PASSWORD"
ENV_CREDENTIALS = "RC_HIL_ZENOH_CREDENTIALS"

DICTIONARY_FILE_NAME = "credentials.txt"
CREDENTIALS_FILE_SUFFIX = ".credentials.toml"

# 32 random bytes, URL-safe base64 (43 characters of [A-Za-z0-9_-]): no ':' or whitespace, which the
# zenoh dictionary format (one "user:password" per line) cannot carry.
_PASSWORD_BYTES = 32
_SECRET_CHARS = re.compile(r"^[^\s:]+$")


def check_user(user: object, parameter: str) -> str:
    """``user`` if it is a valid Zenoh user name (a service name without ':' or whitespace)."""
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
class Credentials:
    """One identity's Zenoh user name, password (``repr`` hides it) and, with TLS, its certificate."""

    user: str
    password: str = field(repr=False)
    tls: ClientTls | None = None

    def __post_init__(self) -> None:
        check_user(self.user, "user")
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
    names = [check_user(u, "users") for u in users]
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
