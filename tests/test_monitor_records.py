"""The monitor reading columnar record batches gives what it gives reading the same frames one by one.

Streams of the three control kinds, with gaps, retransmissions, stale and wild sequence numbers and
changing values, go through ``RecordingPublisher`` into record payloads. One core reads the payloads; the
reference core reads every frame of every payload, in the same order, on the control key (the per-frame
path). Blocks, accounting, events and the trace must be identical.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import (
    Axis,
    DriveCommand,
    DriveFeedback,
    DriveState,
    ErrorCode,
    Frame,
    RigKeys,
    Setpoint,
    decode_any,
    parse_key,
)
from protocols.bus import InprocBus, RecordingPublisher, StreamClass
from protocols.frames import FrameBatch, decode_record_table
from services.monitor.columns import ColumnBlock
from services.monitor.core import MonitorConfig, MonitorCore

KEYS = RigKeys("bench")
CONTROL = {
    DriveFeedback: (KEYS.feedback(Axis.A), KEYS.feedback(Axis.B)),
    DriveCommand: (KEYS.command(Axis.A), KEYS.command(Axis.B)),
    Setpoint: (KEYS.setpoint(Axis.A),),
}
STATES = [int(DriveState.OPERATION_ENABLED), int(DriveState.ERROR), int(DriveState.SWITCH_ON_DISABLED)]
ERRORS = [0, int(ErrorCode.COMMAND_WATCHDOG)]

# Sequence steps: mostly the next sample, some gaps, repeats, steps back and far jumps (a restart).
STEPS = np.array([1] * 60 + [7, 0, -3, -25, 2_500_000])


def frame_of(cls: type, position: int, rng: np.random.Generator) -> Frame:
    pick = rng.integers
    if cls is DriveFeedback:
        return DriveFeedback(
            position,
            position * 500_000,
            [0x37, 0x08][pick(2)],
            STATES[pick(len(STATES))] if pick(8) == 0 else STATES[0],
            0,
            ERRORS[pick(2)] if pick(8) == 0 else 0,
            int(pick(-50_000, 50_000)),
            int(pick(-3000, 3000)),
            12,
        )
    if cls is DriveCommand:
        return DriveCommand(
            position,
            [0x3F, 0x37, 0xBF][pick(3)] if pick(4) == 0 else 0x3F,
            int(pick(-3000, 3000)),
            None if pick(2) else int(pick(-50_000, 50_000)),
        )
    return Setpoint(position, float(rng.uniform(-0.01, 0.11)), 0.01, position // 4000, bool(pick(6) != 0))


def record_stream(seed: int, frames: int) -> list[tuple[str, bytes]]:
    """(record key, payload) in arrival order, from RecordingPublishers fed a fuzzed stream per key."""
    rng = np.random.default_rng(seed)
    out: list[tuple[str, bytes]] = []
    with InprocBus() as bus:
        inbox = bus.inbox([KEYS.all_records()])
        publishers = []
        for cls, keys in CONTROL.items():
            for key in keys:
                recorder = RecordingPublisher(
                    bus.publisher(key, StreamClass.CONTROL),
                    bus.publisher(KEYS.record(key), StreamClass.RECORD),
                    frames_per_batch=int(rng.integers(1, 40)),
                    max_age_s=60.0,
                )
                publishers.append([cls, recorder, int(rng.integers(0, 5)), None])
        for _ in range(frames):
            entry = publishers[int(rng.integers(len(publishers)))]
            cls, recorder, position, last = entry
            if last is not None and rng.integers(10) == 0:
                frame = last  # a retransmission: the same frame again
            else:
                entry[2] = position = max(0, position + int(rng.choice(STEPS)))
                frame = frame_of(cls, position, rng)
            entry[3] = frame
            if rng.integers(2):
                recorder.put_frame(frame)
            else:
                recorder.put(frame.encode())
            if rng.integers(40) == 0:
                recorder.put(b"\xc1not a frame")
        for _, recorder, _, _ in publishers:
            recorder.flush()
        while (message := inbox.recv(0)) is not None:
            out.append((message.key, message.payload))
    return out


def per_frame(key: str, payload: bytes) -> list[tuple[str, bytes]]:
    """The payload's frames as the control key would have carried them."""
    source = parse_key(key).source
    assert source is not None
    frame = decode_any(payload)
    if isinstance(frame, FrameBatch):
        return [(source, inner) for inner in frame.frames]
    return [(source, row.encode()) for row in decode_record_table(payload).frames()]


def everything(core: MonitorCore, blocks: list[ColumnBlock]) -> dict[str, Any]:
    blocks = blocks + core.close()
    out: dict[str, Any] = {}
    for block in blocks:
        if block.entity.startswith("monitor/"):
            continue  # the monitor's own totals, sampled at each poll: after a frame there, a batch here
        entry = out.setdefault(block.entity, [[], [], []])
        entry[0] += block.sample.tolist()
        entry[1] += block.values.tolist()
        entry[2] += [] if block.cycle is None else block.cycle.tolist()
    streams = {k: v.as_dict() for k, v in core.accounting.streams.items()}
    trace = {k: v.tolist() for k, v in core.trace_arrays().items()}
    return {"rows": out, "streams": streams, "trace": trace, "latest": core.latest_sample}


@given(st.integers(0, 2**32 - 1), st.integers(1, 600), st.integers(1, 64))
@settings(max_examples=60, deadline=None)
def test_columns_give_what_the_frames_give(seed: int, frames: int, block_rows: int) -> None:
    stream = record_stream(seed, frames)
    config = MonitorConfig(block_rows=block_rows)
    columns, frames = MonitorCore(config), MonitorCore(config)
    blocks_columns: list[ColumnBlock] = []
    blocks_frames: list[ColumnBlock] = []
    for t_ns, (key, payload) in enumerate(stream):
        blocks_columns += columns.step(key, payload, t_ns)
        for control_key, inner in per_frame(key, payload):
            blocks_frames += frames.step(control_key, inner, t_ns)
    assert everything(columns, blocks_columns) == everything(frames, blocks_frames)


def test_a_clean_stream_of_record_batches_has_every_row_once() -> None:
    core = MonitorCore(MonitorConfig(block_rows=50))
    with InprocBus() as bus:
        inbox = bus.inbox([KEYS.all_records()])
        key = KEYS.feedback(Axis.A)
        recorder = RecordingPublisher(
            bus.publisher(key, StreamClass.CONTROL), bus.publisher(KEYS.record(key), StreamClass.RECORD)
        )
        for k in range(1000):
            if k not in (300, 301):
                recorder.put_frame(DriveFeedback(k, k, 0x37, 8, 0, 0, k, 1, 2))
        recorder.flush()
        blocks: list[ColumnBlock] = []
        while (message := inbox.recv(0)) is not None:
            blocks += core.step(message.key, message.payload, 0)
    blocks += core.close()
    samples = np.concatenate([b.sample for b in blocks if b.entity == "axis_A/feedback/position_m"])
    assert samples.tolist() == [k for k in range(1000) if k not in (300, 301)]
    assert {b.rows for b in blocks if b.entity == "axis_A/feedback/position_m"} <= {50, 48}
    assert core.accounting.streams[key].as_dict() == {"received": 998, "gaps": 2, "gap_events": 1}
