"""What a run leaves behind besides the recording: ``summary.json`` completed by the launcher, and plots.

The monitor writes ``summary.json`` from what crossed the bus; the launcher adds what only it knows (the
pid of every child it started) and draws the plots from ``trace.npz`` (the sample-rate signals the monitor
or the in-process runner saved): reference against actual position, and the interpolation error at each
via-point over the iterations (in the spirit of the paper's Fig. 6 and Fig. 8).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # plots are files; no display on servers or in CI

import matplotlib.pyplot as plt
import numpy as np

from services.launcher.run_config import RunConfig
from services.monitor.layout import SUMMARY_FILE, TRACE_FILE

POSITION_PLOT = "position.png"
KNOT_ERROR_PLOT = "interpolation_error.png"


@dataclass(frozen=True)
class RunTrace:
    """Sample-rate and knot-rate signals of one run (SI units).

    Attributes
    ----------
    sample, setpoint_m, position_m
        ``(k,)``: sample index, reference q_r(kTs) sent to the controller, measured position of motor A.
    knot_cycle, knot_index, knot_error_m
        ``(j,)``: per via-point instant, its cycle, its via-point index i and the error q*_i - q_i.
    """

    sample: np.ndarray
    setpoint_m: np.ndarray
    position_m: np.ndarray
    knot_cycle: np.ndarray
    knot_index: np.ndarray
    knot_error_m: np.ndarray

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **{name: getattr(self, name) for name in self.__dataclass_fields__})

    @classmethod
    def load(cls, path: Path) -> RunTrace:
        with np.load(path) as data:
            return cls(**{name: np.asarray(data[name]) for name in cls.__dataclass_fields__})


def write_plots(trace: RunTrace, out_dir: Path, ts_s: float, samples_per_cycle: int) -> list[Path]:
    """Draw the position and interpolation-error plots of a run into ``out_dir``; their paths."""
    paths = []
    t_s = trace.sample * ts_s
    fig, (ax_pos, ax_err) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    ax_pos.plot(t_s, trace.setpoint_m * 1e3, lw=0.8, label="reference $q_r$")
    ax_pos.plot(t_s, trace.position_m * 1e3, lw=0.8, label="actual $q$ (motor A)")
    ax_pos.set_ylabel("position [mm]")
    ax_pos.legend(loc="upper right")
    ax_err.plot(t_s, (trace.setpoint_m - trace.position_m) * 1e6, lw=0.6, color="tab:red")
    ax_err.set_ylabel("tracking error [µm]")
    ax_err.set_xlabel("time [s]")
    fig.tight_layout()
    paths.append(out_dir / POSITION_PLOT)
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(11, 4))
    n = int(trace.knot_index.max()) + 1 if trace.knot_index.size else 1
    iterations = trace.knot_cycle + trace.knot_index / n
    ax.plot(iterations, trace.knot_error_m * 1e6, ".", ms=3)
    ax.set_xlabel("iteration  $t / (nT)$")
    ax.set_ylabel(r"interpolation error $\tilde q_i$ [µm]")
    ax.axhline(0.0, color="black", lw=0.5)
    ax.set_title("interpolation error at the via-points over the cycles")
    fig.tight_layout()
    paths.append(out_dir / KNOT_ERROR_PLOT)
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def finish_run(config: RunConfig, pids: Mapping[str, int]) -> dict[str, Any]:
    """Complete ``summary.json`` with the launcher's knowledge and draw the plots; the summary."""
    out = config.out_dir
    path = out / SUMMARY_FILE
    summary: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    summary["config"] = {**summary.get("config", {}), **config.as_dict()}
    services = summary.setdefault("services", {})
    for name, pid in pids.items():
        entry = services.setdefault(name, {})
        entry["pid"] = pid
    trace_path = out / TRACE_FILE
    if trace_path.exists():
        trace = RunTrace.load(trace_path)
        summary["plots"] = [p.name for p in write_plots(trace, out, config.ts_s, config.samples_per_cycle)]
    path.write_text(json.dumps(summary, indent=2, sort_keys=True))
    return summary
