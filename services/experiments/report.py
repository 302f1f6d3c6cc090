"""The experiment table (markdown + JSON) and figures in the spirit of the paper's Fig. 6 and Fig. 8."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # figures are files

import matplotlib.pyplot as plt
import numpy as np

from services.experiments.sweep import RC_CYCLES_REPORTED, RunOutcome

__all__ = ["FIG6_FILE", "FIG8_FILE", "GAIN_FILE", "markdown_table", "write_figures", "write_table"]

FIG6_FILE = "fig6_reference_vs_actual.png"
FIG8_FILE = "fig8_interpolation_error.png"
GAIN_FILE = "gain_study.png"
TABLE_MD = "results.md"
TABLE_JSON = "results.json"


def _um(value: float | None) -> str:
    return "-" if value is None else f"{value * 1e6:,.1f}"


def _factor(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:,.0f}×" if value >= 10 else f"{value:.2f}×"


def _verdict(stable: bool | None, margin: float | None) -> str:
    if stable is None or margin is None:
        return "-"
    return f"{margin:.2f} {'stable' if stable else 'UNSTABLE'}"


def markdown_table(outcomes: Sequence[RunOutcome], omega_c_rad_s: float | None) -> str:
    """The results as a markdown table (one row per run)."""
    header = (
        "| p | T [s] | Kp | ω0 [rad/s] | eq. 9 \\|Kp·G_wc − 1\\| | max λ_k | via error before RC [µm] | "
        f"after {RC_CYCLES_REPORTED} RC cycles [µm] | reduction | RC cycles to 100× | "
        "inter-sample error after convergence [µm] | stable (run) |"
    )
    lines = [header, "|" + "---|" * 12]
    for o in outcomes:
        run = "yes" if o.stable_by_run else f"NO: {o.stability_reason.split('(')[0].strip()}"
        lines.append(
            f"| {o.degree} | {o.knot_span_s:g} | {o.gain:g} | {o.omega0_rad_s:.1f} | "
            f"{_verdict(o.eq9_stable, o.eq9_margin)} | "
            f"{'-' if o.harmonic_factor_max is None else f'{o.harmonic_factor_max:.2f}'} | "
            f"{_um(o.via_error_before_rc_m)} | {_um(o.via_error_after_rc_m)} | "
            f"{_factor(o.reduction_factor)} | "
            f"{'-' if o.rc_cycles_to_100x is None else o.rc_cycles_to_100x} | "
            f"{_um(o.intersample_error_max_m)} | {run} |"
        )
    omega = "not reached in the measured range" if omega_c_rad_s is None else f"{omega_c_rad_s:.1f} rad/s"
    lines.append("")
    lines.append(f"Controlled plant: ω_c (−3 dB) = {omega}.")
    return "\n".join(lines) + "\n"


def write_table(
    outcomes: Sequence[RunOutcome], out_dir: Path, meta: dict[str, Any], omega_c_rad_s: float | None
) -> tuple[Path, Path]:
    """``results.md`` and ``results.json`` (every row, per-cycle errors, and ``meta``) in ``out_dir``."""
    md = out_dir / TABLE_MD
    md.write_text(markdown_table(outcomes, omega_c_rad_s))
    js = out_dir / TABLE_JSON
    payload = {**meta, "omega_c_rad_s": omega_c_rad_s, "runs": [o.row() for o in outcomes]}
    js.write_text(json.dumps(payload, indent=2, default=_json_default))
    return md, js


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def write_figures(outcomes: Sequence[RunOutcome], out_dir: Path, rc_start_cycle: int) -> list[Path]:
    """Fig. 6 (per p at the largest T: reference vs actual and q̃_i, without and with RC), Fig. 8 (q̃_i
    over t / T_TOT per p and T) and the gain study; their paths."""
    paths = []
    sweep = [o for o in outcomes if o.gain == 1.0]
    spans = sorted({o.knot_span_s for o in sweep}, reverse=True)
    degrees = sorted({o.degree for o in sweep})
    if sweep:
        t_fig6 = spans[0]
        rows = [o for o in sweep if o.knot_span_s == t_fig6]
        rows.sort(key=lambda o: o.degree)
        fig, axes = plt.subplots(len(rows), 2, figsize=(12, 2.8 * len(rows)), squeeze=False)
        for (ax_pos, ax_err), o in zip(axes, rows, strict=True):
            t = o.cycle_time_s
            ax_pos.plot(t, o.reference_without_rc_m * 1e3, color="black", lw=1.0, label="reference $q^*$")
            ax_pos.plot(t, o.position_without_rc_m * 1e3, color="tab:red", lw=0.9, label="actual, without RC")
            ax_pos.plot(
                t, o.position_with_rc_m * 1e3, color="tab:green", lw=0.9, ls="--", label="actual, with RC"
            )
            ax_pos.plot(
                o.via_time_s, o.via_points_m * 1e3, "o", color="black", ms=3, label="via-points $q^*_i$"
            )
            ax_pos.set_ylabel(f"p = {o.degree}\nposition [mm]")
            without = o.knot_cycle == rc_start_cycle - 1
            last = o.knot_cycle == o.knot_cycle.max()
            ax_err.plot(
                o.knot_index[without],
                o.knot_error_m[without] * 1e6,
                "o-",
                color="tab:red",
                ms=3,
                label=f"without RC (cycle {rc_start_cycle - 1})",
            )
            ax_err.plot(
                o.knot_index[last],
                o.knot_error_m[last] * 1e6,
                "s-",
                color="tab:green",
                ms=3,
                label=f"with RC (cycle {int(o.knot_cycle.max())})",
            )
            ax_err.axhline(0.0, color="black", lw=0.5)
            ax_err.set_ylabel(r"$\tilde q_i$ [µm]")
        axes[0][0].legend(loc="upper right", fontsize=7)
        axes[0][1].legend(loc="upper right", fontsize=7)
        axes[-1][0].set_xlabel("time in the cycle [s]")
        axes[-1][1].set_xlabel("via-point i")
        fig.suptitle(
            f"Reference and actual position of motor A, interpolation error, without and with RC "
            f"(T = {t_fig6:g} s; cf. paper Fig. 6)"
        )
        fig.tight_layout()
        paths.append(out_dir / FIG6_FILE)
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

        fig, axes = plt.subplots(
            len(spans),
            len(degrees),
            figsize=(4.2 * len(degrees), 2.8 * len(spans)),
            squeeze=False,
            sharex=True,
        )
        for r, span in enumerate(spans):
            for c, degree in enumerate(degrees):
                ax = axes[r][c]
                found = [o for o in sweep if o.knot_span_s == span and o.degree == degree]
                if not found:
                    ax.set_visible(False)
                    continue
                o = found[0]
                n = int(o.knot_index.max()) + 1
                ax.plot(o.knot_cycle + o.knot_index / n, o.knot_error_m * 1e3, lw=0.6)
                ax.axvline(rc_start_cycle, color="gray", lw=0.6, ls=":")
                ax.axhline(0.0, color="black", lw=0.4)
                state = "" if o.stable_by_run else " — UNSTABLE"
                ax.set_title(f"p = {degree}, T = {span:g} s{state}", fontsize=9)
                if c == 0:
                    ax.set_ylabel(r"$\tilde q_i$ [mm]")
                if r == len(spans) - 1:
                    ax.set_xlabel(r"$t / T_{TOT}$")
        fig.suptitle(
            "Interpolation error at the via-points over the iterations, RC from the dotted line "
            "(cf. paper Fig. 8)"
        )
        fig.tight_layout()
        paths.append(out_dir / FIG8_FILE)
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    gains = sorted({o.gain for o in outcomes}, reverse=True)
    if len(gains) > 1:
        study = [o for o in outcomes if o.study == "gain" or (o.gain == 1.0 and _same_point(o, outcomes))]
        fig, ax = plt.subplots(figsize=(8, 4))
        for o in sorted(study, key=lambda o: -o.gain):
            cycles = np.arange(len(o.via_error_max_m))
            ax.semilogy(
                cycles, np.maximum(o.via_error_max_m, 1e-9) * 1e6, "o-", ms=3, label=f"Kp = {o.gain:g}"
            )
        ax.axvline(rc_start_cycle, color="gray", lw=0.6, ls=":")
        ax.set_xlabel("cycle")
        ax.set_ylabel(r"max$_i |\tilde q_i|$ [µm]")
        ax.set_title("RC gain study: smaller Kp converges more slowly to the same error")
        ax.legend()
        fig.tight_layout()
        paths.append(out_dir / GAIN_FILE)
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def _same_point(o: RunOutcome, outcomes: Sequence[RunOutcome]) -> bool:
    """Whether ``o`` is at the (p, T) of the gain study (the gain study's Kp = 1 reference)."""
    study = [x for x in outcomes if x.study == "gain"]
    return bool(study) and (o.degree, o.knot_span_s) == (study[0].degree, study[0].knot_span_s)
