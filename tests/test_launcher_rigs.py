"""Several rigs on one machine side by side (issue 19): two ``rc-hil up`` runs at once, each on its own
rig and a router port ``--router-listen auto`` picked, each completes and records only its own frames."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from services.launcher.preflight import AUTO
from tests.launcher_harness import up_argv

CYCLES, N, SAMPLES_PER_KNOT, KNOT_DELAY = 3, 20, 100, 2
TOTAL = CYCLES * N * SAMPLES_PER_KNOT + KNOT_DELAY * SAMPLES_PER_KNOT


@pytest.mark.multiprocess
@pytest.mark.slow
def test_two_rigs_run_at_once_each_recording_only_its_own_frames(tmp_path: Path) -> None:
    rigs = ("side-a", "side-b")
    launchers = {
        rig: subprocess.Popen(
            [sys.executable, "-m", "services.cli", *up_argv(tmp_path / rig, rig, AUTO, cycles=CYCLES)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for rig in rigs
    }
    outputs: dict[str, tuple[str, str]] = {}
    try:
        for rig, launcher in launchers.items():
            outputs[rig] = launcher.communicate(timeout=240)
    finally:
        for launcher in launchers.values():
            if launcher.poll() is None:
                launcher.kill()
                launcher.wait()
    routers = set()
    for rig in rigs:
        stdout, stderr = outputs[rig]
        assert launchers[rig].returncode == 0, f"{rig}:\n{stdout}\n{stderr}"
        announced = re.search(rf"rig '{rig}', router on (tcp/127\.0\.0\.1:\d+)", stderr)
        assert announced is not None, stderr
        routers.add(announced.group(1))
        summary = json.loads((tmp_path / rig / "summary.json").read_text())
        assert summary["config"]["rig"] == rig
        assert summary["config"]["router_listen"] == announced.group(1)
        assert summary["stable"] is True, summary["stability_reason"]
        assert [c["index"] for c in summary["cycles"]] == list(range(CYCLES))
        assert summary["timing"]["samples"] == TOTAL
        assert summary["rejected_frames"] == 0
        streams = summary["streams"]
        assert streams and all(key.startswith(f"hil/{rig}/") for key in streams), sorted(streams)
        for key in ("drive/A/feedback", "drive/B/feedback", "drive/A/command", "drive/B/command"):
            assert streams[f"hil/{rig}/{key}"] == {"received": TOTAL, "gaps": 0}, (rig, key)
    assert len(routers) == 2, routers  # a router each, on ports of their own
