"""``rc-hil up --transport inproc``: the same step objects as the Zenoh services, wired in one process.

One loop plays docs/architecture.md's sample timing with the frame dataclasses handed over directly (no
encoding, no bus, no clock), so a run depends only on its configuration and is repeatable bit for bit:

1. :class:`~plant_emulator.emulator.PlantEmulator` returns ``DriveFeedback(seq=k)`` for A and B, having
   applied the commands that answered feedback k-1 over ``[(k-1)Ts, kTs)``;
2. :class:`~services.rc_trajectory.streamer.TrajectoryStreamer` takes feedback A k and returns
   ``Setpoint(sample=k+1)`` (and at k = 0 also the start value ``Setpoint(0)``), knot and cycle frames;
3. :class:`~services.controller.core.PositionController` pairs feedback A k with ``Setpoint(sample=k)``
   and answers ``DriveCommand(seq=k)``;
4. :class:`~services.disturbance.core.DisturbanceService` answers feedback B k with ``DriveCommand(seq=k)``.

A drive fault while operating ends the RC update, as the trajectory node does. The run directory gets the
files a Zenoh run leaves: ``summary.json`` (the schema of :func:`services.monitor.summary.build_summary`;
``services`` hold this process's pid and each step object's counters; no transport, so the latency is
``null`` and late/missed commands count what the emulator saw), ``trace.npz``
(:class:`~services.launcher.summary.RunTrace`), ``recording.rrd`` (the monitor's entity paths and
blueprint, written from the recorded arrays with ``rr.send_columns`` at the end) and the plots.

Configuration file (``--config FILE``, TOML): the bench tables of :mod:`plant_emulator.config`
(``period_ns``, ``[axis]``, ``[drive_a]``, ...), ``[controller]`` and ``[disturbance]`` (with
``[disturbance.load]``), read exactly as the emulator, controller and disturbance CLIs read the same file;
``--ts`` overrides the file's period for all three.

The package holds the setup (:mod:`.setup`), the loop (:mod:`.loop`), the recording (:mod:`.recording`) and
the summary (:mod:`.summary`); :func:`run_inproc` composes them into a run directory.
"""

from __future__ import annotations

import json
import os

from protocols.frames import CycleFrame
from services.launcher.inproc.loop import InprocResult as InprocResult
from services.launcher.inproc.loop import simulate as simulate
from services.launcher.inproc.recording import RECORDING_FILE as RECORDING_FILE
from services.launcher.inproc.recording import recording_blocks as recording_blocks
from services.launcher.inproc.recording import write_recording as write_recording
from services.launcher.inproc.setup import InprocSetup as InprocSetup
from services.launcher.inproc.setup import load_setup as load_setup
from services.launcher.inproc.summary import inproc_summary as inproc_summary
from services.launcher.progress import cycle_progress, cycle_status
from services.launcher.run_config import RunConfig, RunOutcome
from services.launcher.summary import finish_run
from services.monitor.layout import SUMMARY_FILE, TRACE_FILE, recording_name

__all__ = [
    "RECORDING_FILE",
    "InprocResult",
    "InprocSetup",
    "inproc_summary",
    "load_setup",
    "recording_blocks",
    "run_inproc",
    "simulate",
    "write_recording",
]

TRANSPORT = "inproc"


def run_inproc(config: RunConfig, show_progress: bool = True) -> RunOutcome:
    """Run the whole loop in this process and write the run directory (see the module docstring).

    Parameters
    ----------
    config
        The run (``transport`` is taken as inproc whatever it says; the timing mode is irrelevant: there
        is nothing to pace).
    show_progress
        A progress bar per cycle with the current via-point error.
    """
    out = config.out_dir
    out.mkdir(parents=True, exist_ok=True)
    (out / "run_config.json").write_text(json.dumps(config.as_dict(), indent=2, sort_keys=True))
    setup = load_setup(config)
    with cycle_progress(show_progress) as progress:
        task = progress.add_task("cycles", total=config.total_cycles, error="")

        def on_cycle(frame: CycleFrame) -> None:
            progress.update(task, completed=frame.cycle + 1, error=cycle_status(frame))

        result = simulate(setup, config.total_samples, record=True, on_cycle=on_cycle, script=config.script())
    name = recording_name(config.rig, out.name) + " (inproc)"
    written = write_recording(result, out / RECORDING_FILE, name)
    result.trace.save(out / TRACE_FILE)
    pid = os.getpid()
    summary = inproc_summary(
        result,
        {**config.as_dict(), "transport": TRANSPORT, "inproc": setup.as_dict()},
        config.rig,
        recordings=[RECORDING_FILE],
        trace=TRACE_FILE,
        trace_truncated=False,
        loop_wall_s=result.wall_s,
        samples_per_s=result.samples_per_s,
    )
    summary["services"]["monitor"] = {"pid": pid, **written}
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, sort_keys=True))
    finish_run(config, {name: pid for name in summary["services"]})
    return RunOutcome(out_dir=out, exit_codes={TRANSPORT: 0}, interrupted=False)
