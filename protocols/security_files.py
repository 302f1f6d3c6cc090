"""Secure deployment, its files: fresh credentials, the router's configuration and (with TLS) certificates.

The one module that imports ``cryptography`` (EC P-256 certificates of a private CA): only the command
that makes a deployment's files (``rc-hil security``, :mod:`protocols.security_link` for a split rig)
imports it, so a node's start-up never loads it. Secrets are written mode 0600 from the start.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from protocols.access import Service, service_grants
from protocols.credentials import (
    CREDENTIALS_FILE_SUFFIX,
    DICTIONARY_FILE_NAME,
    ClientTls,
    Credentials,
    check_user,
    credentials_toml,
    dictionary_text,
    generate_credentials,
)
from protocols.keys import RigKeys
from protocols.router_config import (
    DEFAULT_ROUTER_LISTEN,
    DEFAULT_ROUTER_LISTEN_TLS,
    ROUTER_CONFIG_FILE_NAME,
    RouterTls,
    router_config,
    router_config_json5,
)

__all__ = [
    "DEFAULT_TLS_HOSTS",
    "TLS_DIR_NAME",
    "SecurityFiles",
    "TlsMaterial",
    "generate_tls_material",
    "write_private",
    "write_security_files",
]

# Names the router certificate is valid for; clients verify the host they connect to against them.
DEFAULT_TLS_HOSTS = ("localhost", "127.0.0.1")
TLS_DIR_NAME = "tls"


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
    names = [check_user(u, "users") for u in users]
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
        write_private(key_path, _key_pem(key))
    return material


@dataclass(frozen=True, slots=True)
class SecurityFiles:
    """Paths written by :func:`write_security_files`."""

    router_config: Path
    dictionary: Path
    credentials: dict[str, Path]
    tls: TlsMaterial | None = None


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path``, readable by its owner only (mode 0600)."""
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
    write_private(dictionary, dictionary_text(creds.values()))
    for user, path in credentials.items():
        write_private(path, credentials_toml(Credentials(user, creds[user].password, client_tls[user])))
    return files
