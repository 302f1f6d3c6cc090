"""``rc-hil monitor``: command-line parsing apart from the node (``services.monitor.node.main``)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from protocols.cli_options import NodeCli, bad_parameters, node_command
from services.monitor.core import MonitorConfig
from services.monitor.node import MonitorNodeConfig, ViewerMode, main
from services.monitor.thinning import DEFAULT_LIVE_RATE_HZ

__all__ = ["monitor"]


def _run_config(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--run-config {str(path)!r}: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"--run-config {str(path)!r}: expected a JSON object, got {type(data).__name__}")
    return data


@node_command
def monitor(
    cli: NodeCli,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Run directory for recording.rrd and summary.json (default runs/<time>)."),
    ] = None,
    viewer: Annotated[
        ViewerMode, typer.Option("--viewer", help="Live view: none, spawn (native viewer) or web.")
    ] = ViewerMode.NONE,
    grpc_port: Annotated[
        int, typer.Option("--grpc-port", help="Port of the live gRPC stream the monitor hosts (0: none).")
    ] = 9876,
    web_port: Annotated[
        int, typer.Option("--web-port", help="Port of the web viewer (--viewer web).")
    ] = 9090,
    web_host: Annotated[
        str,
        typer.Option(
            "--web-host", help="Interface of the web page and the live stream (loopback; 0.0.0.0: all)."
        ),
    ] = "127.0.0.1",
    samples: Annotated[
        int | None, typer.Option("--samples", help="Stop after feedback of sample N-1 arrived.")
    ] = None,
    ts: Annotated[
        float, typer.Option("--ts", help="Sample period Ts in seconds (the time timeline).")
    ] = 0.0005,
    metres_per_count: Annotated[
        float, typer.Option("--metres-per-count", help="Encoder scale of the feedback, metres per count.")
    ] = 1e-6,
    knots_per_cycle: Annotated[
        int | None, typer.Option("--knots-per-cycle", help="Via-points per period n (exact knot gaps).")
    ] = None,
    run_config: Annotated[
        Path | None, typer.Option("--run-config", help="JSON of the run's parameters for summary.json.")
    ] = None,
    recording_id: Annotated[
        str | None, typer.Option("--recording-id", help="Recording id (default: the run's existing one).")
    ] = None,
    server_memory_limit: Annotated[
        str,
        typer.Option(
            "--server-memory-limit", help="Memory the live stream keeps for late viewers, e.g. 256MiB."
        ),
    ] = "256MiB",
    live_rate: Annotated[
        float,
        typer.Option(
            "--live-rate",
            help="Envelope buckets a second of the live stream's per-sample series (0: every sample; "
            "the recording keeps every sample).",
        ),
    ] = DEFAULT_LIVE_RATE_HZ,
) -> None:
    """Record every frame of the rig to Rerun, count frames and gaps, write summary.json at the end."""
    with bad_parameters():
        period_ns = round(ts * 1e9)
        if not ts > 0 or period_ns <= 0:
            raise ValueError(f"--ts must be > 0, got {ts!r}")
        config = MonitorNodeConfig(
            out_dir=out if out is not None else Path("runs") / time.strftime("%Y%m%d-%H%M%S"),
            node=cli.options(),
            monitor=MonitorConfig(
                rig=cli.rig,
                period_ns=period_ns,
                metres_per_count=metres_per_count,
                knots_per_cycle=knots_per_cycle,
            ),
            viewer=viewer,
            grpc_port=grpc_port or None,
            web_port=web_port,
            web_host=web_host,
            samples=samples,
            run_config=_run_config(run_config),
            recording_id=recording_id,
            server_memory_limit=server_memory_limit,
            live_rate_hz=live_rate,
        )
    cli.run(config, main)
