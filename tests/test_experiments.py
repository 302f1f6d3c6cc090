"""The paper's qualitative results (§4, Fig. 6, Fig. 8) on the default bench, with short in-process runs.

A reduced sweep: the outcomes asserted are the paper's, not numbers stored from an earlier run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.experiments.bandwidth import measure_bandwidth, setup_for
from services.experiments.frequency_response import FrequencyResponse, harmonic_convergence
from services.experiments.report import markdown_table, write_figures, write_table
from services.experiments.sweep import RunOutcome, SweepConfig, make_spec, run_sweep
from services.rc_trajectory.frequency_response import load_frequency_response
from services.rc_trajectory.repetitive import stability_from_response

CONFIG_FILE: Path | None = None  # the default bench and controller

# Enough frequencies for eq. (9) up to omega0 = 2 pi / 0.05 s and for the cutoff, in few samples.
OMEGAS = np.array([3.0, 10.0, 20.0, 31.4, 45.0, 56.0, 62.8, 70.0, 90.0, 125.7, 160.0])


@pytest.fixture(scope="module")
def response() -> FrequencyResponse:
    return measure_bandwidth(setup_for(CONFIG_FILE, 0.0005), OMEGAS)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory: pytest.TempPathFactory, response: FrequencyResponse) -> dict[str, RunOutcome]:
    out = tmp_path_factory.mktemp("experiment")
    # T = 0.1 s (4,000 samples a cycle) converges in a few RC cycles: p and Kp are compared there.
    fast = SweepConfig(cycles=8, rc_start_cycle=1, tail_cycles=2, config_file=CONFIG_FILE)
    # T = 0.05 s needs time for the unstable harmonics to grow out of the residual error.
    slow = SweepConfig(cycles=28, rc_start_cycle=4, tail_cycles=2, config_file=CONFIG_FILE)
    # Kp = 0.5 needs more cycles to reach the same error (that is the point of the comparison).
    longer = SweepConfig(cycles=12, rc_start_cycle=1, tail_cycles=2, config_file=CONFIG_FILE)
    specs = {
        "p1": make_spec(fast, 1, 0.1, 1.0, "sweep", out),
        "p3": make_spec(fast, 3, 0.1, 1.0, "sweep", out),
        "p5": make_spec(fast, 5, 0.1, 1.0, "sweep", out),
        "p3_half_gain": make_spec(longer, 3, 0.1, 0.5, "gain", out),
        "t005": make_spec(slow, 3, 0.05, 1.0, "sweep", out),
    }
    results = run_sweep(list(specs.values()), response, workers=2)
    return dict(zip(specs, results, strict=True))


def test_bandwidth_is_the_papers_and_is_saved_in_the_trajectory_format(
    tmp_path: Path, response: FrequencyResponse
) -> None:
    assert response.omega_c_rad_s is not None
    assert 55.0 <= response.omega_c_rad_s <= 72.0  # paper §4: omega_c ~ 63 rad/s
    path = tmp_path / "g.csv"
    response.save(path)
    omega, g = load_frequency_response(path)
    np.testing.assert_array_equal(omega, OMEGAS)
    np.testing.assert_allclose(g, response.response)


def test_eq9_flags_only_the_knot_span_whose_omega0_is_far_above_the_cutoff(
    response: FrequencyResponse,
) -> None:
    report_025 = stability_from_response(response.omega_rad_s, response.response, 0.25, 1.0)
    report_005 = stability_from_response(response.omega_rad_s, response.response, 0.05, 1.0)
    assert report_025.stable
    assert not report_005.stable
    # The per-harmonic factor agrees: T = 0.05 has a harmonic that grows, T = 0.25 none.
    for degree in (1, 3, 5):
        assert np.max(harmonic_convergence(response.omega_rad_s, response.response, 0.05, degree)) > 1.0
        assert np.max(harmonic_convergence(response.omega_rad_s, response.response, 0.25, degree)) < 1.0


@pytest.mark.multiprocess
def test_knot_span_005_diverges_and_the_run_reports_it(outcomes: dict[str, RunOutcome]) -> None:
    o = outcomes["t005"]
    assert o.eq9_stable is False
    assert not o.stable_by_run and o.stability_reason
    before = o.via_error_before_rc_m
    # RC first cuts the large low-harmonic error, then the error grows from cycle to cycle.
    errors = np.asarray(o.via_error_max_m)
    best = int(np.argmin(errors))
    assert errors[best] < before
    assert np.max(errors[best:]) > 3 * errors[best]


@pytest.mark.multiprocess
def test_knot_span_01_converges(outcomes: dict[str, RunOutcome]) -> None:
    for name in ("p1", "p3", "p5"):
        o = outcomes[name]
        assert o.stable_by_run, o.stability_reason
        assert o.final_via_error_max_m < o.via_error_before_rc_m / 100.0


@pytest.mark.multiprocess
def test_higher_degree_gives_smaller_intersample_error(outcomes: dict[str, RunOutcome]) -> None:
    errors = [outcomes[name].intersample_error_max_m for name in ("p1", "p3", "p5")]
    assert errors[0] > errors[1] > errors[2]


@pytest.mark.multiprocess
def test_half_gain_converges_more_slowly_to_the_same_error(outcomes: dict[str, RunOutcome]) -> None:
    full, half = outcomes["p3"], outcomes["p3_half_gain"]
    start = 1
    # Same error without RC (the gain only acts once RC is on) ...
    assert half.via_error_max_m[start - 1] == pytest.approx(full.via_error_max_m[start - 1], rel=1e-9)
    # ... larger after two RC updates ...
    assert half.via_error_max_m[start + 2] > 2 * full.via_error_max_m[start + 2]
    # ... and, given the cycles, down to the same small error (Kp does not change where RC converges).
    assert half.final_via_error_max_m < half.via_error_before_rc_m / 100.0
    assert half.intersample_error_max_m == pytest.approx(full.intersample_error_max_m, rel=0.1)


@pytest.mark.multiprocess
def test_table_and_figures_are_written(tmp_path: Path, outcomes: dict[str, RunOutcome]) -> None:
    rows = list(outcomes.values())
    md, js = write_table(rows, tmp_path, {"command": "test"}, 63.0)
    text = md.read_text()
    assert text == markdown_table(rows, 63.0)
    assert sum(line.startswith("| ") for line in text.splitlines()) == len(rows) + 1  # header + rows
    payload = json.loads(js.read_text())
    assert len(payload["runs"]) == len(rows)
    row = payload["runs"][0]
    for key in (
        "degree",
        "knot_span_s",
        "gain",
        "omega0_rad_s",
        "eq9_margin",
        "eq9_stable",
        "via_error_before_rc_m",
        "via_error_after_rc_m",
        "reduction_factor",
        "intersample_error_max_m",
        "stable_by_run",
    ):
        assert key in row
    assert row["omega0_rad_s"] == pytest.approx(2 * math.pi / row["knot_span_s"])
    figures = write_figures(rows, tmp_path, 1)
    assert {p.name for p in figures} >= {"fig6_reference_vs_actual.png", "fig8_interpolation_error.png"}
    for path in figures:
        assert path.stat().st_size > 5000
