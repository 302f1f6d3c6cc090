"""The operator's experiment of ``rc-hil experiment``: RC switched on, off, and on again with a lower gain.

A run with live commands at given cycles (:mod:`services.launcher.script`), played in process through the
services' own command tables: RC on at ``S`` (the sweep's RC start), off at ``S + 0.6 L``, on again at
``S + L`` with :math:`K_p = 0.5`, where ``L`` is the sweep's RC phase (``cycles - S``): for the defaults
15, 30 and 40, as an engineer at the bench would do it to see the error fall, come back, and fall again
more slowly. The script is written beside the results (``operator_script.toml``) so that
``rc-hil up --script`` replays the same experiment on the real loop.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from protocols.control import event_record
from services.launcher.inproc import InprocResult, simulate
from services.launcher.run_config import RunConfig, Transport
from services.launcher.script import ScriptCommand, load_script

__all__ = ["OperatorExperiment", "operator_script", "run_operator_experiment", "script_toml"]

SCRIPT_FILE = "operator_script.toml"
RESULT_FILE = "operator_script.json"
FIGURE_FILE = "operator_script.png"
LOW_GAIN = 0.5


def operator_script(rc_start: int, cycles: int, low_gain: float = LOW_GAIN) -> list[ScriptCommand]:
    """RC on at ``rc_start``, off at ``rc_start + 0.6 L``, on again at ``rc_start + L`` with Kp =
    ``low_gain`` (``L = cycles - rc_start``, at least 3)."""
    span = max(3, cycles - rc_start)
    off = rc_start + max(1, round(0.6 * span))
    again = rc_start + span
    return [
        ScriptCommand(rc_start, "trajectory", "rc", {"on": True}),
        ScriptCommand(off, "trajectory", "rc", {"on": False}),
        ScriptCommand(again, "trajectory", "rc", {"on": True}),
        ScriptCommand(again, "trajectory", "gain", {"kp": low_gain}),
    ]


def script_toml(script: list[ScriptCommand]) -> str:
    """``script`` as a ``--script`` file."""
    blocks = []
    for command in script:
        args = ", ".join(f"{k} = {json.dumps(v)}" for k, v in command.args.items())
        blocks.append(
            f'[[command]]\ncycle = {command.cycle}\nservice = "{command.service}"\n'
            f'command = "{command.command}"\nargs = {{ {args} }}\n'
        )
    return "\n".join(blocks)


@dataclass(frozen=True)
class OperatorExperiment:
    """What the experiment produced: per cycle the via-point error, the commands as taken, the files."""

    via_error_max_m: list[float]
    rc_active: list[bool]
    commands: list[dict[str, Any]]
    files: list[Path]


def run_operator_experiment(base: RunConfig, out_dir: Path) -> OperatorExperiment:
    """Play :func:`operator_script` on ``base``'s loop (its degree, T, Ts, bench) and write its files.

    ``base.cycles`` and ``base.rc_start_cycle`` set the script; the run lasts ``L`` cycles after the last
    command (``L`` as in :func:`operator_script`), RC starting only by the script.
    """
    from services.launcher.inproc import load_setup

    assert base.cycles is not None
    script = operator_script(base.rc_start_cycle, base.cycles)
    out_dir.mkdir(parents=True, exist_ok=True)
    script_path = out_dir / SCRIPT_FILE
    script_path.write_text(script_toml(script))
    script = load_script(script_path)  # exactly what `rc-hil up --script` would read
    last = max(c.cycle for c in script)
    total = last + max(3, base.cycles - base.rc_start_cycle)
    # The base's loop (degree, T, Ts, gain, r, bench, via-points), run in process for the script's length.
    config = dataclasses.replace(
        base,
        out_dir=out_dir,
        transport=Transport.INPROC,
        cycles=total,
        duration_s=None,
        rc_start_cycle=total + 1,  # RC only by the script
        script_file=script_path,
    )
    result = simulate(load_setup(config), config.total_samples, script=script)
    experiment = OperatorExperiment(
        via_error_max_m=[c.via_error_max_m for c in result.cycles],
        rc_active=[c.rc_active for c in result.cycles],
        commands=[event_record(e) for e in result.commands],
        files=[script_path, out_dir / RESULT_FILE, out_dir / FIGURE_FILE],
    )
    (out_dir / RESULT_FILE).write_text(
        json.dumps(
            {
                "degree": config.degree,
                "knot_span_s": config.knot_span_s,
                "ts_s": config.ts_s,
                "cycles": [
                    {"cycle": i, "via_error_max_m": e, "rc_active": a}
                    for i, (e, a) in enumerate(
                        zip(experiment.via_error_max_m, experiment.rc_active, strict=True)
                    )
                ],
                "commands": experiment.commands,
            },
            indent=2,
        )
    )
    _plot(result, experiment, out_dir / FIGURE_FILE, config)
    return experiment


def _plot(result: InprocResult, experiment: OperatorExperiment, path: Path, config: RunConfig) -> None:
    fig, ax = plt.subplots(figsize=(10, 4))
    cycles = list(range(len(experiment.via_error_max_m)))
    errors_um = [e * 1e6 for e in experiment.via_error_max_m]
    ax.semilogy(
        cycles, errors_um, "o-", color="tab:blue", ms=3, lw=1.0, label="via-point error, max per cycle"
    )
    labels: dict[int, list[str]] = {}
    for event in experiment.commands:  # one marker per cycle, naming every command taken there
        args = ", ".join(f"{k}={v}" for k, v in event["args"].items() if k != "cycle")
        labels.setdefault(event["effective_cycle"], []).append(f"{event['command']} {args}")
    for cycle, texts in labels.items():
        ax.axvline(cycle, color="tab:gray", ls=":", lw=1.0)
        ax.annotate(
            "; ".join(texts),
            (cycle, max(errors_um)),
            rotation=90,
            va="top",
            ha="right",
            fontsize=8,
            color="tab:gray",
        )
    ax.set_xlabel("cycle (period n T)")
    ax.set_ylabel("via-point error max [µm]")
    ax.set_title(
        f"Operator's script: RC on, off, on with Kp = {LOW_GAIN} "
        f"(p = {config.degree}, T = {config.knot_span_s:g} s)"
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
