"""B-spline filters, periodic control points and the FIR interpolator against independent references."""

from __future__ import annotations

import math
from collections.abc import Callable
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.interpolate import BSpline

from services.rc_trajectory import bspline
from services.rc_trajectory.bspline import (
    BSplineFilter,
    cardinal_bspline_exact,
    fir_approximation_error,
    fir_coefficients,
    fir_coefficients_exact,
    generate,
    generate_by_filters,
    interpolation_fir,
    periodic_control_points,
    periodic_system_matrix,
    periodic_system_matrix_exact,
    smallest_r,
    stable_roots,
)


def scipy_reference(control_points: np.ndarray, degree: int, samples_per_knot: int) -> np.ndarray:
    """sum_j p_j B^p(k/N - j) by scipy, with p leading zero control points for the zero initial state."""
    n = control_points.size
    coefficients = np.concatenate([np.zeros(degree), control_points])
    knots = np.arange(-degree, n + degree + 1, dtype=float)
    return BSpline(knots, coefficients, degree)(np.arange(n * samples_per_knot) / samples_per_knot)


def stream(control_points: np.ndarray, degree: int, samples_per_knot: int) -> np.ndarray:
    gen = BSplineFilter(degree, samples_per_knot)
    out = [gen.step()]
    for value in control_points:
        assert gen.needs_control_point
        gen.push(value)
        out.extend(gen.step() for _ in range(samples_per_knot))
    return np.array(out[: control_points.size * samples_per_knot])


finite_floats = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)


# --- generation ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("degree", range(1, 8))
@pytest.mark.parametrize("samples_per_knot", [1, 2, 7, 500])
def test_generate_matches_scipy_bspline(degree: int, samples_per_knot: int) -> None:
    rng = np.random.default_rng(100 * degree + samples_per_knot)
    control_points = rng.uniform(-1.0, 1.0, size=15)
    samples = generate(control_points, degree, samples_per_knot)
    assert samples.shape == (15 * samples_per_knot,)
    np.testing.assert_allclose(
        samples, scipy_reference(control_points, degree, samples_per_knot), atol=1e-12, rtol=0
    )


@pytest.mark.parametrize("degree", [1, 2, 3, 5, 7])
def test_generate_equals_the_literal_filter_chain_of_fig1(degree: int) -> None:
    control_points = np.random.default_rng(degree).uniform(-1.0, 1.0, size=12)
    np.testing.assert_allclose(
        generate(control_points, degree, 9),
        generate_by_filters(control_points, degree, 9),
        atol=1e-12,
        rtol=0,
    )


@pytest.mark.parametrize("degree", range(1, 8))
@pytest.mark.parametrize("samples_per_knot", [1, 2, 7, 50])
def test_streaming_is_bit_for_bit_the_vectorised_form(degree: int, samples_per_knot: int) -> None:
    control_points = np.random.default_rng(degree * samples_per_knot).normal(0.0, 1e-2, size=11)
    expected = generate(control_points, degree, samples_per_knot)
    assert np.array_equal(stream(control_points, degree, samples_per_knot), expected)
    gen = BSplineFilter(degree, samples_per_knot)
    blocks = [np.array([gen.step()])] + [gen.knot(v) for v in control_points]
    assert np.array_equal(np.concatenate(blocks)[: expected.size], expected)


@settings(max_examples=40, deadline=None)
@given(
    hnp.arrays(np.float64, st.integers(1, 12), elements=finite_floats),
    st.integers(1, 7),
    st.integers(1, 9),
)
def test_property_streaming_equals_generate(control_points: np.ndarray, degree: int, n_per: int) -> None:
    assert np.array_equal(stream(control_points, degree, n_per), generate(control_points, degree, n_per))


@settings(max_examples=40, deadline=None)
@given(
    hnp.arrays(np.float64, 8, elements=finite_floats),
    hnp.arrays(np.float64, 8, elements=finite_floats),
    finite_floats,
    st.integers(1, 7),
)
def test_property_linearity(x: np.ndarray, y: np.ndarray, scale: float, degree: int) -> None:
    combined = generate(scale * x + y, degree, 5)
    separate = scale * generate(x, degree, 5) + generate(y, degree, 5)
    bound = 1e-12 * (1.0 + abs(scale)) * (1.0 + np.max(np.abs(x)) + np.max(np.abs(y)))
    assert np.max(np.abs(combined - separate)) <= bound * 1e3


@settings(max_examples=40, deadline=None)
@given(
    hnp.arrays(np.float64, st.integers(1, 10), elements=finite_floats), st.integers(1, 7), st.integers(1, 9)
)
def test_property_a_leading_zero_knot_shifts_by_n_exactly(
    control_points: np.ndarray, degree: int, n_per: int
) -> None:
    shifted = generate(np.concatenate([[0.0], control_points]), degree, n_per)
    assert np.array_equal(shifted[n_per:], generate(control_points, degree, n_per))
    assert np.all(shifted[:n_per] == 0.0)


@settings(max_examples=40, deadline=None)
@given(finite_floats, st.integers(1, 7), st.integers(1, 9))
def test_property_constant_control_points_give_a_constant(value: float, degree: int, n_per: int) -> None:
    samples = generate(np.full(degree + 4, value), degree, n_per)
    # After the start-up transient of p knots (zero initial state) the curve is the constant.
    steady = samples[degree * n_per :]
    assert np.max(np.abs(steady - value)) <= 1e-13 * max(1.0, abs(value))


@pytest.mark.parametrize("n_per", [7, 40])  # Horner per sample; a block evaluated at its start
def test_derivative_matches_scipy(n_per: int) -> None:
    degree = 5
    control_points = np.random.default_rng(7).uniform(-1, 1, 10)
    coefficients = np.concatenate([np.zeros(degree), control_points])
    spline = BSpline(np.arange(-degree, 10 + degree + 1, dtype=float), coefficients, degree).derivative()
    gen = BSplineFilter(degree, n_per)
    gen.step()
    derivatives = []
    for value in control_points:
        gen.push(value)
        for _ in range(n_per):
            gen.step()
            derivatives.append(gen.derivative_per_knot())
    x = np.arange(1, 10 * n_per + 1) / n_per
    np.testing.assert_allclose(derivatives, spline(x), atol=1e-11)


def run_filter(degree: int, n_per: int, control_points: np.ndarray) -> tuple[list[float], list[float]]:
    """Samples and derivative_per_knot after each, pushing ``control_points`` knot by knot."""
    gen = BSplineFilter(degree, n_per, initial_value=0.25)
    samples, slopes = [gen.step()], [gen.derivative_per_knot()]
    for value in control_points:
        gen.push(value)
        for _ in range(n_per):
            samples.append(gen.step())
            slopes.append(gen.derivative_per_knot())
    return samples, slopes


@settings(max_examples=30, deadline=None)
@given(
    hnp.arrays(np.float64, st.integers(1, 6), elements=finite_floats),
    st.integers(1, 7),
    st.integers(bspline.BLOCK_EVALUATION_MIN_SAMPLES, 80),
)
def test_property_block_evaluation_is_bit_for_bit_horner(
    control_points: np.ndarray, degree: int, n_per: int
) -> None:
    # The same filter with blocks evaluated at their start and with Horner per sample: equal floats.
    by_block = run_filter(degree, n_per, control_points)
    saved = bspline.BLOCK_EVALUATION_MIN_SAMPLES
    bspline.BLOCK_EVALUATION_MIN_SAMPLES = n_per + 1
    try:
        by_horner = run_filter(degree, n_per, control_points)
    finally:
        bspline.BLOCK_EVALUATION_MIN_SAMPLES = saved
    assert by_block == by_horner


def test_filter_protocol_errors_and_reset() -> None:
    gen = BSplineFilter(3, 4)
    assert not gen.needs_control_point
    with pytest.raises(RuntimeError, match="too early"):
        gen.push(1.0)
    assert gen.step() == 0.0
    with pytest.raises(RuntimeError, match="push"):
        gen.step()
    gen.push(1.0)
    with pytest.raises(RuntimeError, match="too early"):
        gen.push(2.0)
    first = [gen.step() for _ in range(4)]
    gen.reset()
    assert gen.samples_emitted == 0
    gen.step()
    gen.push(1.0)
    assert [gen.step() for _ in range(4)] == first
    assert gen.knot_delay == 2
    assert gen.needs_control_point


@pytest.mark.parametrize("degree", [1, 3, 6])
def test_initial_value_is_leading_constant_control_points(degree: int) -> None:
    n_per, start = 6, -0.37
    control_points = np.random.default_rng(degree).uniform(-1, 1, 9)
    gen = BSplineFilter(degree, n_per, initial_value=start)
    out = [gen.step()]
    for value in control_points:
        out.extend(gen.knot(value))
    padded = generate(np.concatenate([np.full(degree + 1, start), control_points]), degree, n_per)
    assert np.array_equal(np.array(out[: 9 * n_per]), padded[(degree + 1) * n_per :])
    assert out[0] == pytest.approx(start, abs=1e-15)


def test_state_dict_round_trip_continues_bit_for_bit() -> None:
    control_points = np.random.default_rng(2).uniform(-1, 1, 12)
    gen = BSplineFilter(5, 7)
    out = [gen.step()]
    for value in control_points[:5]:
        gen.push(value)
        out.extend(gen.step() for _ in range(3))
        out.extend(gen.step() for _ in range(4))
    gen.push(control_points[5])
    out.extend(gen.step() for _ in range(2))
    restored = BSplineFilter(5, 7)
    restored.load_state_dict(gen.state_dict())
    out.extend(restored.step() for _ in range(5))
    for value in control_points[6:]:
        out.extend(restored.knot(value))
    assert np.array_equal(np.array(out[: 12 * 7]), generate(control_points, 5, 7))
    with pytest.raises(ValueError, match="degree"):
        BSplineFilter(3, 7).load_state_dict(gen.state_dict())


def test_pushing_nan_is_rejected() -> None:
    gen = BSplineFilter(3, 4)
    gen.step()
    with pytest.raises(ValueError, match="control_point"):
        gen.push(math.nan)


@pytest.mark.parametrize("degree", [1, 3, 5, 7, 9])
def test_knot_delay_is_the_peak_of_the_basis(degree: int) -> None:
    n_per = 10
    impulse = generate(np.concatenate([[1.0], np.zeros(degree + 1)]), degree, n_per)
    assert int(np.argmax(impulse)) == BSplineFilter(degree, n_per).knot_delay * n_per


# --- Table 1 ---------------------------------------------------------------------------------------------

TABLE_1 = {
    1: [0, 1],
    2: [0, Fraction(1, 2), Fraction(1, 2)],
    3: [0, Fraction(1, 6), Fraction(4, 6), Fraction(1, 6)],
    4: [0, Fraction(1, 24), Fraction(11, 24), Fraction(11, 24), Fraction(1, 24)],
    5: [0, Fraction(1, 120), Fraction(26, 120), Fraction(66, 120), Fraction(26, 120), Fraction(1, 120)],
}


@pytest.mark.parametrize("degree", sorted(TABLE_1))
def test_table_1_exactly(degree: int) -> None:
    assert list(fir_coefficients_exact(degree)) == TABLE_1[degree]
    assert list(fir_coefficients(degree)) == [float(c) for c in TABLE_1[degree]]


def eulerian(p: int) -> list[int]:
    """Eulerian numbers A(p, k), k = 0..p-1, from their recurrence (independent of the B-spline formula)."""
    row = [1]
    for size in range(2, p + 1):
        row = [
            (k + 1) * (row[k] if k < len(row) else 0) + (size - k) * (row[k - 1] if k >= 1 else 0)
            for k in range(size)
        ]
    return row


@pytest.mark.parametrize("degree", range(1, 11))
def test_fir_coefficients_are_eulerian_numbers_over_p_factorial(degree: int) -> None:
    expected = [Fraction(0)] + [Fraction(a, math.factorial(degree)) for a in eulerian(degree)]
    assert list(fir_coefficients_exact(degree)) == expected
    assert sum(fir_coefficients_exact(degree)) == 1


@pytest.mark.parametrize("degree", range(1, 8))
def test_cardinal_bspline_matches_scipy_basis_element(degree: int) -> None:
    basis = BSpline.basis_element(np.arange(degree + 2, dtype=float), extrapolate=False)
    for x in [Fraction(k, 7) for k in range(1, 7 * (degree + 1))]:
        assert float(cardinal_bspline_exact(degree, x)) == pytest.approx(float(basis(float(x))), abs=1e-14)


# --- Appendix A and the periodic solve --------------------------------------------------------------------


def circulant_from_row(row: dict[int, int], n: int, scale: int) -> list[list[Fraction]]:
    return [[Fraction(row.get((j - i + n // 2) % n - n // 2, 0), scale) for j in range(n)] for i in range(n)]


def test_appendix_a_exactly() -> None:
    n = 9
    assert periodic_system_matrix_exact(1, n) == [[Fraction(int(i == j)) for j in range(n)] for i in range(n)]
    assert periodic_system_matrix_exact(3, n) == circulant_from_row({-1: 1, 0: 4, 1: 1}, n, 6)
    assert periodic_system_matrix_exact(5, n) == circulant_from_row(
        {-2: 1, -1: 26, 0: 66, 1: 26, 2: 1}, n, 120
    )


@pytest.mark.parametrize("degree", [1, 3, 5, 7])
@pytest.mark.parametrize("n", [3, 8, 20, 51])
def test_periodic_control_points_solve_the_system(degree: int, n: int) -> None:
    via = np.random.default_rng(n + degree).uniform(0.0, 0.1, n)
    control = periodic_control_points(via, degree)
    np.testing.assert_allclose(control, np.linalg.solve(periodic_system_matrix(degree, n), via), atol=1e-13)


@pytest.mark.parametrize("degree", [3, 5])
def test_periodic_spline_passes_the_via_points_in_steady_state(degree: int) -> None:
    n, n_per, cycles = 20, 25, 3
    via = 0.05 + 0.04 * np.sin(2 * np.pi * np.arange(n) / n) + 0.003 * np.random.default_rng(1).normal(size=n)
    samples = generate(np.tile(periodic_control_points(via, degree), cycles), degree, n_per)
    m = BSplineFilter(degree, n_per).knot_delay
    for c in (1, 2):
        instants = (c * n + np.arange(n) + m) * n_per
        instants = instants[instants < samples.size]
        np.testing.assert_allclose(samples[instants], via[: instants.size], atol=1e-14)


def test_even_degree_is_rejected_with_the_reason() -> None:
    with pytest.raises(ValueError, match=r"degree must be odd.*singular"):
        periodic_control_points(np.ones(6), 2)
    with pytest.raises(ValueError, match="degree must be odd"):
        interpolation_fir(4, 3)


# --- the FIR interpolator ---------------------------------------------------------------------------------


@pytest.mark.parametrize("degree", [1, 3, 5, 7, 9])
def test_fir_matches_the_exact_inverse_of_a_p(degree: int) -> None:
    n, r = 80, 8
    inverse = np.linalg.inv(periodic_system_matrix(degree, n))
    row = inverse[n // 2, n // 2 - r : n // 2 + r + 1]  # h(k) is row i at column i + k (symmetric)
    np.testing.assert_allclose(interpolation_fir(degree, r), row, atol=1e-12)


@pytest.mark.parametrize("degree", [3, 5])
def test_closed_forms_agree_with_the_roots(degree: int) -> None:
    np.testing.assert_allclose(
        interpolation_fir(degree, 10, method="closed_form"),
        interpolation_fir(degree, 10, method="roots"),
        atol=1e-13,
    )


def test_stable_roots_are_inside_and_the_paper_alphas() -> None:
    assert stable_roots(3) == pytest.approx((-2 + math.sqrt(3),))
    u = (-15 + math.sqrt(105), -15 - math.sqrt(105))
    alphas = [0.5 * (2 + ui + math.sqrt(4 * ui + ui * ui)) for ui in u]
    assert stable_roots(5) == pytest.approx(tuple(alphas), rel=1e-12)
    for degree in (3, 5, 7, 9, 11):
        assert all(-1 < a < 0 for a in stable_roots(degree))
        assert len(stable_roots(degree)) == (degree - 1) // 2


@pytest.mark.parametrize("degree", [3, 5, 7])
@pytest.mark.parametrize("r", [0, 2, 4, 7])
def test_fir_error_against_dense_matrices(degree: int, r: int) -> None:
    n = 96
    a_p = periodic_system_matrix(degree, n)
    h = interpolation_fir(degree, r)
    h_circ = np.zeros((n, n))
    for i in range(n):
        for k, tap in zip(range(-r, r + 1), h, strict=True):
            h_circ[i, (i + k) % n] += tap
    via_error = np.max(np.sum(np.abs(a_p @ h_circ - np.eye(n)), axis=1))
    assert fir_approximation_error(degree, r).via_point_error == pytest.approx(via_error, rel=1e-9, abs=1e-15)
    # Also on a concrete via-point sequence: the miss is bounded by the worst case.
    via = np.random.default_rng(r).uniform(-1, 1, n)
    assert np.max(np.abs(a_p @ (h_circ @ via) - via)) <= via_error * np.max(np.abs(via)) + 1e-15


def test_paper_claim_r4_under_half_a_percent() -> None:
    cubic, quintic = fir_approximation_error(3, 4), fir_approximation_error(5, 4)
    # Holds for the cubic under every measure ...
    assert cubic.via_point_error < 0.005
    assert cubic.control_point_error < 0.005
    assert cubic.largest_omitted_ratio < 0.005
    # ... and fails for the quintic under every measure (see the module docstring).
    assert quintic.via_point_error > 0.05
    assert quintic.control_point_error > 0.02
    assert quintic.largest_omitted_ratio > 0.015
    assert smallest_r(3, 0.005) == 4
    assert smallest_r(5, 0.005) == 8
    assert smallest_r(5, 0.005, metric="control_point") == 6


@pytest.mark.parametrize("degree", [3, 5, 7])
@pytest.mark.parametrize("tolerance", [1e-2, 1e-4, 1e-8])
def test_smallest_r_is_the_smallest(degree: int, tolerance: float) -> None:
    r = smallest_r(degree, tolerance)
    assert fir_approximation_error(degree, r).via_point_error <= tolerance
    if r > 0:
        assert fir_approximation_error(degree, r - 1).via_point_error > tolerance


# --- bad input ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: generate([1.0, math.nan], 3, 4), "control_points"),
        (lambda: generate([1.0, math.inf], 3, 4), "control_points"),
        (lambda: generate([], 3, 4), "control_points"),
        (lambda: generate([[1.0, 2.0]], 3, 4), "control_points"),
        (lambda: generate([1.0], 0, 4), "degree"),
        (lambda: generate([1.0], 2.5, 4), "degree"),
        (lambda: generate([1.0], True, 4), "degree"),
        (lambda: generate([1.0], 3, 0), "samples_per_knot"),
        (lambda: BSplineFilter(0, 4), "degree"),
        (lambda: BSplineFilter(3, 0), "samples_per_knot"),
        (lambda: periodic_control_points([0.0, math.nan, 1.0], 3), "via_points"),
        (lambda: periodic_control_points([], 3), "via_points"),
        (lambda: interpolation_fir(3, -1), "r"),
        (lambda: fir_coefficients(0), "degree"),
        (lambda: smallest_r(3, 0.0), "tolerance"),
    ],
)
def test_bad_input_names_the_parameter(call: Callable[[], object], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        call()
