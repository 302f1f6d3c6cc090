"""``rc-hil up`` end to end: real router and service processes over Zenoh on loopback, in lockstep."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from protocols.keys import Axis, RigKeys
from protocols.session import resolve_settings, zenoh_config
from services.launcher.run_config import RunConfig, TimingMode
from services.launcher.up import service_arguments, wait_for_port, write_run_config
from tests.helpers import SUMMARY_KEYS, free_port, rc_hil, rrd_rows
from tests.launcher_harness import up_argv


@pytest.mark.parametrize("mode", list(TimingMode))
def test_every_service_accepts_the_arguments_the_launcher_gives_it(mode: TimingMode, tmp_path: Path) -> None:
    config = RunConfig(out_dir=tmp_path, mode=mode, cycles=3, knot_span_s=0.1)
    write_run_config(config)
    for name, argv in service_arguments(config).items():
        result = rc_hil(*argv, "--check-config")
        assert result.returncode == 0, f"{name}: {argv}\n{result.stderr}"


@pytest.mark.multiprocess
@pytest.mark.slow
def test_up_lockstep_over_zenoh_leaves_a_complete_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cycles, n, samples_per_knot, knot_delay = 2, 20, 100, 2
    result = rc_hil(*up_argv(out, "bench", f"tcp/127.0.0.1:{free_port()}", cycles), timeout_s=170)
    assert result.returncode == 0, result.stdout + result.stderr
    # The terminal says how to open the recording (no live stream was asked for: --grpc-port 0).
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("rc-hil up: recording")]
    assert line.split()[-2:] == [str(Path(sys.executable).with_name("rerun")), str(out / "recording.rrd")]
    assert "live stream" not in result.stderr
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
    rows = rrd_rows(out / "recording.rrd")
    position_entities = [e for e in rows if "position" in e]
    assert position_entities, sorted(rows)
    assert max(rows[e] for e in position_entities) >= total


MALFORMED = b"\xc1 is never a msgpack byte"


@pytest.mark.multiprocess
@pytest.mark.slow
def test_summary_counts_what_every_service_refused_at_the_top(tmp_path: Path) -> None:
    """An outside client puts malformed frames on the command, set-point and feedback keys of a running
    ``rc-hil up``: each service refuses the ones on the keys it reads, and the top-level
    ``rejected_frames`` of ``summary.json`` is the whole rig's total, not the monitor's own count (the
    monitor reads none of these keys)."""
    out, endpoint = tmp_path / "run", f"tcp/127.0.0.1:{free_port()}"
    argv = up_argv(out, "bench", endpoint, cycles=2)
    keys, per_key = RigKeys(), 100
    # Who reads each key in this run: the emulator the commands, the controller drive A's feedback and
    # set-points, the disturbance service drive B's feedback (the trajectory may read A's feedback too).
    readers = {
        keys.command(Axis.A): "emulator",
        keys.command(Axis.B): "emulator",
        keys.setpoint(Axis.A): "controller",
        keys.feedback(Axis.A): "controller",
        keys.feedback(Axis.B): "disturbance",
    }
    with (tmp_path / "up.log").open("w") as log:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", *argv], stdout=log, stderr=log)
        try:
            wait_for_port(endpoint, 60.0, lambda: up.poll() is None)
            settings = resolve_settings(connect=[endpoint], mode="client", env={})
            with zenoh.open(zenoh_config(settings)) as session:
                running = threading.Event()
                feedback = session.declare_subscriber(keys.feedback(Axis.A), lambda _sample: running.set())
                assert running.wait(60.0), "the loop never published feedback"  # emulator starts last
                publishers = [session.declare_publisher(key) for key in readers]
                for _ in range(per_key):
                    for publisher in publishers:
                        publisher.put(MALFORMED)
                feedback.undeclare()
            assert up.wait(timeout=120) == 0
        finally:
            if up.poll() is None:
                up.kill()
                up.wait()
    summary = json.loads((out / "summary.json").read_text())
    refused = {name: entry.get("rejected_frames", 0) for name, entry in summary["services"].items()}
    assert summary["rejected_frames"] == sum(refused.values()), refused
    for service in set(readers.values()):
        want = per_key * sum(1 for reader in readers.values() if reader == service)
        assert refused[service] >= want, (service, refused)
    assert summary["rejected_frames"] >= per_key * len(readers) > refused["monitor"]
