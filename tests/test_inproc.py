"""The in-process transport: the same step objects in one loop, the files a run leaves, determinism, RC."""

from __future__ import annotations

import dataclasses
import json
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from protocols.frames import Frame
from services.launcher.inproc import load_setup, recording_blocks, run_inproc, simulate
from services.launcher.run_config import RunConfig, Transport
from services.launcher.summary import RunTrace
from services.monitor.core import MonitorConfig, MonitorCore
from services.monitor.rerun_sink import APPLICATION_ID

SUMMARY_KEYS = {"config", "services", "cycles", "stable", "stability_reason", "timing", "streams"}
CYCLE_KEYS = {"index", "rc_active", "via_error_max_m", "via_error_rms_m", "intersample_error_max_m"}
SERVICES = {"emulator", "controller", "disturbance", "trajectory"}


def short_run(tmp_path: Path, **changes: object) -> RunConfig:
    """T = 0.05 s: 2,000 samples a cycle, so a few cycles take well under a second."""
    values: dict[str, object] = {
        "out_dir": tmp_path,
        "transport": Transport.INPROC,
        "knot_span_s": 0.05,
        "cycles": 3,
        "rc_start_cycle": 1,
    }
    values.update(changes)
    return RunConfig(**values)  # type: ignore[arg-type]


def test_run_directory_has_summary_trace_recording_and_plots(tmp_path: Path) -> None:
    config = short_run(tmp_path)
    outcome = run_inproc(config, show_progress=False)
    assert outcome.out_dir == tmp_path and not outcome.interrupted
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert SUMMARY_KEYS | {"rejected_frames"} <= set(summary)
    assert summary["rejected_frames"] == 0
    assert summary["config"]["transport"] == "inproc"
    assert summary["config"]["degree"] == config.degree
    services = summary["services"]
    assert set(services) >= SERVICES
    for name in SERVICES:
        assert isinstance(services[name]["pid"], int) and services[name]["pid"] > 0
    samples = config.total_samples
    assert services["emulator"]["samples"] == samples
    assert services["controller"]["setpoints_exact"] == samples
    assert services["disturbance"]["steps"] == samples
    timing = summary["timing"]
    assert timing["samples"] == samples
    assert timing["late_commands"] == 0 and timing["missed_commands"] == 0
    assert timing["latency_us"] == {"p50": None, "p99": None, "max": None}
    assert [c["index"] for c in summary["cycles"]] == [0, 1, 2]
    for cycle in summary["cycles"]:
        assert set(cycle) >= CYCLE_KEYS
        assert cycle["via_error_max_m"] >= cycle["via_error_rms_m"] >= 0.0
    assert [c["rc_active"] for c in summary["cycles"]] == [False, True, True]
    assert isinstance(summary["stable"], bool) and isinstance(summary["stability_reason"], str)
    streams = summary["streams"]
    assert streams["hil/bench/drive/A/feedback"] == {"received": samples, "gaps": 0}
    assert streams["hil/bench/trajectory/A/setpoint"]["received"] == samples + 1

    trace = RunTrace.load(tmp_path / "trace.npz")
    np.testing.assert_array_equal(trace.sample, np.arange(samples))
    assert trace.setpoint_m.shape == trace.position_m.shape == (samples,)
    # The knot error is the target minus the measured position at the via-point's sample.
    n_per = config.samples_per_knot
    m = (config.degree + 1) // 2
    first = m * n_per
    targets = np.asarray(load_setup(config).streamer.via_points_m)
    assert trace.knot_error_m[0] == pytest.approx(targets[0] - trace.position_m[first], abs=1e-12)

    for plot in summary["plots"]:
        assert (tmp_path / plot).stat().st_size > 1000
    reader = rr.chunk.RrdReader(tmp_path / "recording.rrd")
    (entry,) = reader.recordings()
    assert entry.application_id == APPLICATION_ID
    rows: Counter[str] = Counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Rerun may warn about its own file layout; not ours to judge
        for chunk in reader.stream():
            if not chunk.is_static:
                rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    assert rows["axis_A/feedback/position_mm"] == samples
    assert rows["axis_B/command/demand_current_a"] == samples
    assert rows["axis_A/setpoint/position_mm"] == samples + 1
    assert rows["axis_A/knot/error_um"] == trace.knot_error_m.size


def test_recording_has_the_monitors_series(tmp_path: Path) -> None:
    """What the monitor would log from the same frames, the in-process recording logs too."""
    setup = load_setup(short_run(tmp_path, cycles=2))
    core = MonitorCore(MonitorConfig(knots_per_cycle=setup.streamer.n))
    blocks = []

    def tap(key: str, frame: Frame) -> None:
        blocks.extend(core.step_frame(key, frame, 0))

    result = simulate(setup, 4000, record=True, tap=tap)
    blocks.extend(core.close())
    monitor_rows: Counter[str] = Counter()
    for block in blocks:
        if block.entity.startswith("axis_") or block.entity == "events":
            monitor_rows[block.entity] += block.rows
    ours: Counter[str] = Counter()
    for block in recording_blocks(result):
        if block.entity.startswith("axis_") or block.entity == "events":
            ours[block.entity] += block.rows
    # Feedback 0 reaches the monitor before the first set-point: the join keeps it, as in process.
    assert ours == monitor_rows
    trace = core.trace_arrays()
    np.testing.assert_array_equal(trace["sample"], result.trace.sample)
    np.testing.assert_array_equal(trace["position_m"], result.trace.position_m)
    np.testing.assert_array_equal(trace["setpoint_m"], result.trace.setpoint_m)
    np.testing.assert_array_equal(trace["knot_error_m"], result.trace.knot_error_m)


def test_two_runs_are_identical(tmp_path: Path) -> None:
    setup = load_setup(short_run(tmp_path))
    first, second = simulate(setup, 5000), simulate(setup, 5000)
    for name in (f.name for f in dataclasses.fields(RunTrace)):
        np.testing.assert_array_equal(getattr(first.trace, name), getattr(second.trace, name))
    assert first.cycles == second.cycles and first.knots == second.knots
    assert first.counters == second.counters


def test_shared_config_file_reaches_every_step_object(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text(
        "[axis]\nmoving_mass_kg = 1.5\n[controller]\nposition_gain_1_s = 70.0\n"
        "[disturbance.load]\nstiffness_n_per_m = 250.0\n"
    )
    setup = load_setup(short_run(tmp_path, config_file=path, ts_s=0.00025))
    assert setup.emulator.axis.moving_mass_kg == 1.5
    assert setup.controller.position_gain_1_s == 70.0
    assert setup.disturbance.load.stiffness_n_per_m == 250.0  # type: ignore[attr-defined]
    # --ts is the period of all three
    assert setup.emulator.period_ns == setup.controller.period_ns == setup.disturbance.period_ns == 250_000
    path.write_text("[controller]\nno_such_gain = 1.0\n")
    with pytest.raises(ValueError, match="no_such_gain"):
        load_setup(short_run(tmp_path, config_file=path))


def test_rc_cuts_the_via_point_error_a_hundredfold_within_fifteen_cycles(tmp_path: Path) -> None:
    """Paper Fig. 6 at T = 0.25 s: RC from cycle 2 (cycle 1 is the plain B-spline in steady state)."""
    config = short_run(tmp_path, knot_span_s=0.25, rc_start_cycle=2, cycles=18)
    result = simulate(load_setup(config), config.total_samples)
    errors = {c.cycle: c.via_error_max_m for c in result.cycles}
    assert not result.unstable_reason
    assert errors[1] > 1e-3  # the plain B-spline misses its via-points by millimetres on this bench
    assert errors[16] <= errors[1] / 100.0
