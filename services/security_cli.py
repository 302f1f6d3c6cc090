"""``rc-hil security``: credentials and the router's authentication + access-control configuration."""

from __future__ import annotations

from typing import Annotated

import typer

from protocols import security_link
from protocols.access import Service
from protocols.credentials import ENV_CREDENTIALS
from protocols.endpoints import validate_endpoint
from protocols.keys import RigKeys
from protocols.security_files import DEFAULT_TLS_HOSTS, write_security_files

app = typer.Typer(
    help="Secure deployment: router authentication and access control (docs/security.md).",
    no_args_is_help=True,
)


@app.command("init")
def security_init(
    out: Annotated[str, typer.Option("--out", help="Directory for router.json5 and the credential files.")],
    rig: Annotated[str, typer.Option("--rig", help="Rig name of the keys the ACL covers.")] = "bench",
    listen: Annotated[
        list[str] | None,
        typer.Option("--listen", help="Router endpoint written into router.json5 (repeatable)."),
    ] = None,
    service: Annotated[
        list[str] | None, typer.Option("--service", help="Identity to create (repeatable); default all.")
    ] = None,
    mount_dir: Annotated[
        str | None,
        typer.Option("--mount-dir", help="Where router and services see --out (container mount)."),
    ] = None,
    tls: Annotated[bool, typer.Option("--tls", help="Also generate certs; require mutual TLS.")] = False,
    tls_host: Annotated[
        list[str] | None,
        typer.Option("--tls-host", help="Router host name/IP clients connect to (repeatable, with --tls)."),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing files (new secrets).")] = False,
) -> None:
    """Write fresh random credentials, the router's dictionary and its auth + ACL config."""
    try:
        files = write_security_files(
            out,
            RigKeys(rig),
            services=service or tuple(Service),
            listen=listen,
            mount_dir=mount_dir,
            tls=tls,
            tls_hosts=tls_host or DEFAULT_TLS_HOSTS,
            overwrite=force,
        )
    except (ValueError, FileExistsError) as exc:
        raise typer.BadParameter(str(exc)) from None
    typer.echo(f"router config: {files.router_config}")
    typer.echo(f"router dictionary: {files.dictionary}")
    for user, path in files.credentials.items():
        typer.echo(f"{user}: {ENV_CREDENTIALS}={path}")


@app.command("split")
def security_split(
    out: Annotated[str, typer.Option("--out", help="Directory for drive/ and control/ (one per host).")],
    drive_router: Annotated[
        str,
        typer.Option(
            "--drive-router",
            help="The drive host's router as the control host reaches it, e.g. tcp/192.168.1.10:7447.",
        ),
    ],
    rig: Annotated[str, typer.Option("--rig", help="Rig name of the keys the ACLs cover.")] = "bench",
    drive_listen: Annotated[
        list[str] | None,
        typer.Option("--drive-listen", help="Drive router endpoints (repeatable); default --drive-router."),
    ] = None,
    control_listen: Annotated[
        list[str] | None,
        typer.Option(
            "--control-listen", help="Control router endpoints; default tcp/127.0.0.1:7447 (tls/ with --tls)."
        ),
    ] = None,
    tls: Annotated[
        bool, typer.Option("--tls", help="Mutual TLS on every link, router to router included.")
    ] = False,
    tls_host: Annotated[
        list[str] | None,
        typer.Option(
            "--tls-host", help="Names the routers' certificate is valid for (repeatable, with --tls)."
        ),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing files (new secrets).")] = False,
) -> None:
    """Two hosts, one router each, linked: authenticated link, access lists on both (docs/security.md)."""
    try:
        validate_endpoint(drive_router, "--drive-router")
        files = security_link.write_split_security_files(
            out,
            RigKeys(rig),
            drive_router,
            drive_listen=drive_listen,
            control_listen=control_listen,
            overwrite=force,
            tls=tls,
            tls_hosts=tls_host,
        )
    except (ValueError, FileExistsError) as exc:
        raise typer.BadParameter(str(exc)) from None
    typer.echo(security_link.describe(files))
