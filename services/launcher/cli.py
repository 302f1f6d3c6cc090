"""Typer front end of ``rc-hil up``: parse the options, build a :class:`RunConfig`, run it."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Annotated

import typer

from protocols.cli_options import bad_parameters
from services.launcher.run_config import DriveControl, RunConfig, TimingMode, Transport, ViewerMode
from services.launcher.up import LaunchError, run_zenoh
from services.monitor.thinning import DEFAULT_LIVE_RATE_HZ
from services.rc_trajectory.viapoints import load_via_points


def default_out_dir() -> Path:
    """``runs/<UTC timestamp>``, the default run directory."""
    return Path("runs") / dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")


def up(
    mode: Annotated[
        TimingMode, typer.Option("--mode", help="realtime: paced at Ts; lockstep: as fast as the loop.")
    ] = (TimingMode.REALTIME),
    transport: Annotated[
        Transport, typer.Option("--transport", help="zenoh: one OS process per service; inproc: one process.")
    ] = Transport.ZENOH,
    cycles: Annotated[int | None, typer.Option("--cycles", help="Periods to run (default 20).")] = None,
    duration: Annotated[
        float | None,
        typer.Option("--duration", help="Seconds of trajectory time to run instead of --cycles."),
    ] = None,
    degree: Annotated[int, typer.Option("--degree", help="B-spline degree p.")] = 3,
    knot_span: Annotated[float, typer.Option("--knot-span", help="Knot span T in seconds.")] = 0.25,
    ts: Annotated[float, typer.Option("--ts", help="Sample period Ts in seconds.")] = 0.0005,
    gain: Annotated[float, typer.Option("--gain", help="Repetitive gain Kp (eq. 8).")] = 1.0,
    rc_start: Annotated[int, typer.Option("--rc-start", help="Cycle at which RC switches on.")] = 15,
    fir_half_length: Annotated[int, typer.Option("--fir-half-length", help="r of the FIR H(z) (eq. 6).")] = 4,
    via_points: Annotated[
        Path | None, typer.Option("--via-points", help="CSV or TOML file of n via-points in metres.")
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="TOML file for the bench and the controller.")
    ] = None,
    script: Annotated[
        Path | None,
        typer.Option("--script", help="TOML file of live commands to apply at given cycles ([[command]])."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Run directory (default runs/<timestamp>).")
    ] = None,
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="Use this Zenoh router instead of the embedded one.")
    ] = None,
    viewer: Annotated[
        ViewerMode, typer.Option("--viewer", help="Live Rerun view: none, spawn or web.")
    ] = ViewerMode.NONE,
    grpc_port: Annotated[
        int, typer.Option("--grpc-port", help="Port of the live Rerun stream the monitor hosts (0: none).")
    ] = 9876,
    web_port: Annotated[
        int, typer.Option("--web-port", help="Port of the web viewer (--viewer web).")
    ] = 9090,
    web_host: Annotated[
        str,
        typer.Option(
            "--web-host", help="Interface of the web viewer and the live stream (loopback; 0.0.0.0: all)."
        ),
    ] = "127.0.0.1",
    live_rate: Annotated[
        float,
        typer.Option(
            "--live-rate",
            help="Envelope buckets a second of the live view's per-sample series (0: every sample; the "
            "recording keeps every sample).",
        ),
    ] = DEFAULT_LIVE_RATE_HZ,
    no_emulator: Annotated[
        bool, typer.Option("--no-emulator", help="Leave the drive keys to a real drive endpoint (bridge).")
    ] = False,
    drive_control: Annotated[
        DriveControl,
        typer.Option(
            "--drive-control",
            help="current: rc-hil's cascade gives the current; position-stream: the drive's own loop.",
        ),
    ] = DriveControl.CURRENT,
    drive_wait: Annotated[
        float, typer.Option("--drive-wait", help="--no-emulator: longest wait (s) for drive feedback.")
    ] = 10.0,
    rt_priority: Annotated[
        str,
        typer.Option(
            "--rt-priority",
            help="auto: the real-time loop's services SCHED_FIFO where permitted (else one warning naming "
            "CAP_SYS_NICE; lockstep at normal priority); off; or a base priority 1..99 for both modes, "
            "refused where not permitted.",
        ),
    ] = "auto",
    rig: Annotated[str, typer.Option("--rig", help="Rig name: every key lives under hil/{rig}/.")] = "bench",
    router_listen: Annotated[
        str,
        typer.Option(
            "--router-listen",
            help="Endpoint of the embedded router; auto: a free loopback port (for rigs side by side).",
        ),
    ] = "tcp/127.0.0.1:7447",
    only: Annotated[
        str | None,
        typer.Option(
            "--only",
            help="Split rig, one launcher per host: 'emulator' on the drive host, "
            "'monitor,disturbance,controller,trajectory' on the control host (comma-separated).",
        ),
    ] = None,
    router_connect: Annotated[
        list[str] | None,
        typer.Option(
            "--router-connect",
            help="Link the embedded router to another host's router (router to router; repeatable).",
        ),
    ] = None,
    zenoh_mode: Annotated[
        str | None,
        typer.Option(
            "--zenoh-mode",
            help="peer|client for every service (default: peer on one host, client with --only).",
        ),
    ] = None,
    peer_wait: Annotated[
        float,
        typer.Option(
            "--peer-wait", help="--only emulator: longest wait (s) for the control side's services."
        ),
    ] = 60.0,
    allow_insecure: Annotated[
        bool,
        typer.Option(
            "--allow-insecure",
            help="--no-emulator over a non-loopback router without credentials: run anyway (logged "
            "as a warning). Env RC_HIL_ALLOW_INSECURE=1.",
        ),
    ] = False,
    check_config: Annotated[
        bool, typer.Option("--check-config", help="Print the run configuration as JSON and exit.")
    ] = False,
) -> None:
    """Run the whole loop: router, emulator, controller, disturbance, trajectory and monitor."""
    with bad_parameters():
        n_via_points = len(load_via_points(via_points)) if via_points is not None else 20
        run_config = RunConfig(
            out_dir=out if out is not None else default_out_dir(),
            mode=mode,
            transport=transport,
            cycles=cycles if cycles is not None or duration is not None else 20,
            duration_s=duration,
            degree=degree,
            knot_span_s=knot_span,
            ts_s=ts,
            gain=gain,
            rc_start_cycle=rc_start,
            fir_half_length=fir_half_length,
            via_points_file=via_points,
            config_file=config,
            connect=tuple(connect or ()),
            router_listen=router_listen,
            viewer=viewer,
            grpc_port=grpc_port,
            web_port=web_port,
            web_host=web_host,
            live_rate_hz=live_rate,
            no_emulator=no_emulator,
            rig=rig,
            n_via_points=n_via_points,
            drive_control=drive_control,
            rt_priority=rt_priority,
            drive_wait_s=drive_wait,
            allow_insecure=allow_insecure,
            only=tuple(name.strip() for name in (only or "").split(",") if name.strip()),
            router_connect=tuple(router_connect or ()),
            zenoh_mode=zenoh_mode,
            peer_wait_s=peer_wait,
            script_file=script,
        )
        if run_config.router_connect and run_config.connect:
            raise ValueError("--router-connect links the embedded router; with --connect none is started")
    if check_config:
        typer.echo(json.dumps(run_config.as_dict(), indent=2, sort_keys=True))
        return
    if transport is Transport.INPROC:
        if drive_control is not DriveControl.CURRENT:
            raise typer.BadParameter("--drive-control position-stream needs --transport zenoh")
        if no_emulator or connect or run_config.only or run_config.router_connect:
            raise typer.BadParameter(
                "--transport inproc runs every step object in this process: "
                "--no-emulator, --connect, --only and --router-connect need --transport zenoh"
            )
        from services.launcher.inproc import run_inproc

        outcome = run_inproc(run_config)
    else:
        try:
            outcome = run_zenoh(run_config)
        except LaunchError as exc:
            typer.secho(f"rc-hil up failed: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1) from None
    typer.echo(f"run directory: {outcome.out_dir}")
    if outcome.interrupted:
        raise typer.Exit(130)
