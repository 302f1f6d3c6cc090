"""Benchmark: ``generate`` against scipy's ``BSpline.__call__``, and the streaming cost per sample.

Same 1,000,000-sample grid for both (n = 20 via-points, N = 500 samples per knot, 100 periods), p = 3 and 5.
Prints figures; it is not a timed test.  Run: ``.venv/bin/python -m benchmarks.bench_bspline``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from scipy.interpolate import BSpline

from services.rc_trajectory.bspline import BSplineFilter, generate, periodic_control_points


def best_of_interleaved(fns: list[Callable[[], object]], repeats: int) -> list[float]:
    """Smallest wall time in seconds of each function over ``repeats`` rounds.

    The functions alternate within each round so that both see the same load on a shared machine.
    """
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, record in zip(fns, times, strict=True):
            start = time.perf_counter()
            fn()
            record.append(time.perf_counter() - start)
    return [min(record) for record in times]


def streaming_cost_us(control_points: np.ndarray, degree: int, samples_per_knot: int, knots: int) -> float:
    """Microseconds per sample of push + step over ``knots`` knots (the real-time service's loop)."""
    gen = BSplineFilter(degree, samples_per_knot)
    step, push = gen.step, gen.push
    start = time.perf_counter()
    step()
    for knot in range(knots):
        push(control_points[knot % control_points.size])
        for _ in range(samples_per_knot):
            step()
    return (time.perf_counter() - start) / (knots * samples_per_knot + 1) * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--via-points", type=int, default=20)
    parser.add_argument("--samples-per-knot", type=int, default=500)
    parser.add_argument("--periods", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--stream-knots", type=int, default=400)
    args = parser.parse_args()

    n, n_per, periods = args.via_points, args.samples_per_knot, args.periods
    rng = np.random.default_rng(0)
    via = 0.05 + 0.04 * np.sin(2 * np.pi * np.arange(n) / n) + 0.002 * rng.standard_normal(n)
    samples = n * n_per * periods
    print(f"grid: n={n} via-points, N={n_per} samples/knot, {periods} periods = {samples:,} samples")
    header = f"{'p':>2} {'generate ms':>12} {'scipy ms':>10} {'ratio':>7} {'max |diff|':>11}"
    print(f"{header} {'stream us/sample':>17}")
    x = np.arange(samples) / n_per
    for degree in (3, 5):
        control = np.tile(periodic_control_points(via, degree), periods)
        # Zero initial state = p leading zero coefficients on knots -p .. n+p.
        coefficients = np.concatenate([np.zeros(degree), control])
        knots = np.arange(-degree, control.size + degree + 1, dtype=float)
        spline = BSpline(knots, coefficients, degree)
        ours = generate(control, degree, n_per)
        theirs = spline(x)
        t_ours, t_scipy = best_of_interleaved(
            [lambda c=control, d=degree: generate(c, d, n_per), lambda s=spline: s(x)], args.repeats
        )
        cost = streaming_cost_us(control, degree, n_per, args.stream_knots)
        print(
            f"{degree:>2} {t_ours * 1e3:>12.2f} {t_scipy * 1e3:>10.2f} {t_scipy / t_ours:>6.1f}x "
            f"{np.max(np.abs(ours - theirs)):>11.2e} {cost:>17.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
