"""``rc-hil emulator``: the thin Zenoh node around :class:`~plant_emulator.emulator.PlantEmulator`.

It publishes ``DriveFeedback`` for drives A and B every sample on ``hil/{rig}/drive/{axis}/feedback`` and
reads ``DriveCommand`` from ``hil/{rig}/drive/{axis}/command`` (docs/architecture.md, "Sample timing").


Health frames (~2 Hz, service ``emulator``) carry the counters and the figures
``jitter_{p50,p99,max}_us``, ``jitter_max_sample``, lockstep ``latency_{p50,p99,max}_us`` (the whole
run), the same over the last health
period only as ``jitter_recent_*`` and ``latency_recent_*`` (what a window of a run did: a load that
starts mid-run hardly moves the whole-run percentiles), ``period_mean_us`` and ``samples_per_s``.

Command mode (``command_mode``)
    ``current``: both drives take the commanded current. ``position-stream``: drive A runs the emulated
    drive-internal position controller (:class:`~plant_emulator.linudp_face.PositionStreamDemand`) on

The loop body both pacings share is :class:`~plant_emulator.loop.DriveLoop`; the pacing is
:mod:`plant_emulator.realtime_loop` or :mod:`plant_emulator.lockstep_loop`, the LinUDP face
:mod:`plant_emulator.linudp_loop`; the configuration :mod:`plant_emulator.settings`.
"""

from __future__ import annotations

import json
import threading
from typing import Any

from protocols.bus import Bus
from protocols.node import Counters, NodeContext, StopFlag
from protocols.node_shell import open_node

from .linudp_loop import run_linudp
from .lockstep_loop import LockstepLoop
from .realtime_loop import RealtimeLoop
from .settings import EXTRA_COUNTERS as EXTRA_COUNTERS
from .settings import SERVICE as SERVICE
from .settings import DriveControl as DriveControl
from .settings import EmulatorNodeConfig as EmulatorNodeConfig
from .settings import TimingMode as TimingMode
from .settings import config_with_period as config_with_period
from .settings import demand_laws as demand_laws

__all__ = [
    "EXTRA_COUNTERS",
    "SERVICE",
    "DriveControl",
    "EmulatorNodeConfig",
    "TimingMode",
    "config_with_period",
    "demand_laws",
    "main",
    "run",
    "run_linudp",
]


def run(config: EmulatorNodeConfig, node: NodeContext) -> dict[str, Any]:
    """Run the emulator loop on an already set-up node context until done or stopped.

    Returns
    -------
    dict
        ``{"counters": ..., "figures": ...}`` at the end of the run.
    """
    if config.linudp_ports:
        return run_linudp(config, node)
    loop: RealtimeLoop | LockstepLoop
    loop = LockstepLoop(config, node) if config.mode is TimingMode.LOCKSTEP else RealtimeLoop(config, node)
    done = threading.Event()

    def refresh_figures() -> None:
        # Percentiles cost ~0.1 ms: computed here, off the sample loop, so they never delay a sample.
        while not done.wait(config.health_period_s):
            loop.publish_figures()

    thread = threading.Thread(target=refresh_figures, name=f"{SERVICE}-figures", daemon=True)
    thread.start()
    try:
        if isinstance(loop, LockstepLoop):
            loop.run_lockstep()
        else:
            loop.run_realtime()
    finally:
        done.set()
        thread.join(timeout=2.0)
        loop.close()
    return loop.summary()


def main(
    config: EmulatorNodeConfig,
    *,
    bus: Bus | None = None,
    stop: StopFlag | None = None,
    print_summary: bool = True,
) -> int:
    """Entry point of ``rc-hil emulator``: run until ``samples`` are published or SIGINT/SIGTERM.

    Parameters
    ----------
    config
        Node configuration.
    bus
        A bus to use (tests: :class:`~protocols.bus.InprocBus`); a Zenoh bus from ``config.node`` if None.
    stop
        Stop flag a test or runner can set.
    print_summary
        Print the final counters and figures as one JSON line on stdout.

    Returns
    -------
    int
        Process exit status (0).
    """
    counters = Counters(*EXTRA_COUNTERS)
    with open_node(
        SERVICE, config, counters=counters, bus=bus, stop=stop, health_period_s=config.health_period_s
    ) as node:
        summary = run(config, node)
    if print_summary:
        print(
            json.dumps({"service": SERVICE, "mode": config.mode.value, **summary}, sort_keys=True), flush=True
        )
    return 0
