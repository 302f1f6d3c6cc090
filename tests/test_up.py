"""``rc-hil up`` end to end: real router and service processes over Zenoh on loopback, in lockstep."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import warnings
from collections import Counter
from pathlib import Path

import pytest
import rerun as rr

from services.launcher.run_config import RunConfig, TimingMode
from services.launcher.up import service_arguments, write_run_config

SUMMARY_KEYS = {
    "config",
    "services",
    "cycles",
    "stable",
    "stability_reason",
    "timing",
    "streams",
    "rejected_frames",
}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _rows(path: Path) -> Counter[str]:
    rows: Counter[str] = Counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")
        for chunk in rr.chunk.RrdReader(path).stream():
            if not chunk.is_static:
                rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    return rows


@pytest.mark.parametrize("mode", list(TimingMode))
def test_every_service_accepts_the_arguments_the_launcher_gives_it(mode: TimingMode, tmp_path: Path) -> None:
    config = RunConfig(out_dir=tmp_path, mode=mode, cycles=3, knot_span_s=0.1)
    write_run_config(config)
    for name, argv in service_arguments(config).items():
        result = subprocess.run(
            [sys.executable, "-m", "services.cli", *argv, "--check-config"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert result.returncode == 0, f"{name}: {argv}\n{result.stderr}"


@pytest.mark.multiprocess
@pytest.mark.slow
def test_up_lockstep_over_zenoh_leaves_a_complete_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cycles, n, samples_per_knot, knot_delay = 2, 20, 100, 2
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "up",
            "--mode",
            "lockstep",
            "--cycles",
            str(cycles),
            "--knot-span",
            "0.05",
            "--out",
            str(out),
            "--router-listen",
            f"tcp/127.0.0.1:{_free_port()}",
            "--grpc-port",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=170,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) >= SUMMARY_KEYS
    total = cycles * n * samples_per_knot + knot_delay * samples_per_knot
    assert summary["config"]["total_samples"] == total
    assert summary["timing"]["samples"] == total
    assert [c["index"] for c in summary["cycles"]] == list(range(cycles))
    assert all(not c["rc_active"] for c in summary["cycles"])  # RC starts at cycle 15
    assert summary["stable"] is True
    assert summary["rejected_frames"] == 0
    for name in ("router", "emulator", "controller", "disturbance", "trajectory", "monitor"):
        assert isinstance(summary["services"][name]["pid"], int), name
    streams = summary["streams"]
    for key in ("drive/A/feedback", "drive/B/feedback", "drive/A/command", "drive/B/command"):
        entry = streams[f"hil/bench/{key}"]
        assert entry == {"received": total, "gaps": 0}, key
    assert streams["hil/bench/trajectory/A/knot"]["gaps"] == 0
    assert (out / "position.png").stat().st_size > 0
    assert (out / "interpolation_error.png").stat().st_size > 0
    rows = _rows(out / "recording.rrd")
    position_entities = [e for e in rows if "position" in e]
    assert position_entities, sorted(rows)
    assert max(rows[e] for e in position_entities) >= total
