"""The emulator behind a LinUDP face: some drives served as LinMot drives over LinUDP V2, the others on Zenoh.

``DriveCommand.demand_position_counts``, as a LinMot drive fed streaming position commands.
The axes named there are served as LinMot drives over LinUDP V2 on UDP (a drive bridge,
``rc-hil bridge linudp``, puts them on Zenoh); the others stay on their Zenoh keys. Real time only
(a LinUDP drive has no lockstep), paced by :func:`~plant_emulator.linudp_face.run_realtime`; the
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from typing import Any

from protocols.frames import DriveCommand, DriveState, HealthStatus, ProtocolError
from protocols.keys import Axis
from protocols.node import NodeContext, TotalsMirror

from .emulator import AXES, PlantEmulator
from .linudp_face import LinUdpFace, LinUdpFaceConfig, run_realtime
from .settings import CORE_COUNTERS, EmulatorNodeConfig, demand_laws

__all__ = ["run_linudp"]


def run_linudp(config: EmulatorNodeConfig, node: NodeContext) -> dict[str, Any]:
    """Run the emulator with ``config.linudp_ports``' axes behind a LinUDP face, the others on Zenoh.

    Prints ``linudp face ready: {"A": [host, port], ...}`` on stdout once the sockets are bound (the
    ports actually bound, for a port of 0). Returns the final counters and figures.
    """
    emulator = PlantEmulator(config.emulator, demand_laws(config.emulator, config.command_mode))
    native = [axis for axis in AXES if axis not in config.linudp_ports]
    keys = node.keys
    inbox = node.bus.inbox([keys.command(axis) for axis in native]) if native else None
    publishers = {axis: node.control_publisher(keys.feedback(axis)) for axis in native}
    axis_of_key = {keys.command(axis): axis for axis in native}
    mirror = TotalsMirror(node.counters)
    started_ns = time.monotonic_ns()
    next_sync_ns = started_ns

    def sync() -> None:
        counts = emulator.counters
        mirror.update({name: counts[name] for name in ("samples", *CORE_COUNTERS)})
        elapsed_s = (time.monotonic_ns() - started_ns) / 1e9
        if elapsed_s > 0:
            node.figures.set("samples_per_s", counts["samples"] / elapsed_s)

    def native_commands() -> dict[Axis, list[DriveCommand]]:
        pending: dict[Axis, list[DriveCommand]] = {axis: [] for axis in native}
        while inbox is not None and (message := inbox.recv(0)) is not None:
            node.counters.add("frames_in")
            try:
                pending[axis_of_key[message.key]].append(DriveCommand.decode(message.payload))
            except (ProtocolError, KeyError):
                node.counters.add("rejected_frames")
        return pending

    def on_feedback(feedback: Mapping[Axis, Any]) -> None:
        nonlocal next_sync_ns
        for axis in native:
            publishers[axis].put_frame(feedback[axis])
        if native:
            node.counters.add("frames_out", len(native))
        now_ns = time.monotonic_ns()
        if now_ns >= next_sync_ns:
            next_sync_ns = now_ns + round(config.health_period_s * 1e9)
            sync()
            faulted = any(frame.state == DriveState.ERROR for frame in feedback.values())
            status = HealthStatus.FAULTED if faulted else HealthStatus.RUNNING
            if status != node.status:
                node.set_status(status)

    face_config = LinUdpFaceConfig(
        ports=config.linudp_ports,
        host=config.linudp_host,
        metres_per_count=config.emulator.encoder.metres_per_count,
    )
    try:
        with LinUdpFace(face_config) as face:
            bound = {axis.value: list(face.address(axis)) for axis in config.linudp_ports}
            print(f"linudp face ready: {json.dumps(bound)}", flush=True)
            run_realtime(
                emulator,
                face,
                node.stop,
                native_commands=native_commands,
                on_feedback=on_feedback,
                samples=config.samples,
            )
            face_counters = face.counters()
    finally:
        if inbox is not None:
            inbox.close()
    sync()
    return {
        "counters": node.counters.snapshot(),
        "figures": node.figures.snapshot(),
        "linudp": face_counters,
    }
