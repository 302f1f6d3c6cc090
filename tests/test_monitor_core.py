"""Monitor core: per-key accounting and gap counting, batching that loses no row, the run summary."""

from __future__ import annotations

import json
import subprocess
import sys

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import (
    Axis,
    ControlWord,
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    DriveState,
    DriveTiming,
    FrameBatch,
    HealthFrame,
    KnotFrame,
    RecordColumns,
    RigKeys,
    Setpoint,
)
from services.monitor.accounting import FrameAccounting, RejectReason
from services.monitor.columns import BlockKind, ColumnBatcher, ColumnBlock
from services.monitor.core import MonitorConfig, MonitorCore
from services.monitor.routing import SETPOINT_RECENT_FRAMES
from tests.helpers import SUMMARY_KEYS

KEYS = RigKeys("bench")
TS_NS = 500_000


def feedback(
    seq: int, counts: int = 0, state: int = DriveState.OPERATION_ENABLED, error: int = 0
) -> DriveFeedback:
    return DriveFeedback(seq, seq * TS_NS, 0, state, 0, error, counts, 10, 12)


def knot(cycle: int, index: int, n: int = 20, error_m: float = 1e-3, updated: int = -1) -> KnotFrame:
    return KnotFrame(
        cycle, index, (cycle * n + index) * 500, 0.05, 0.05 - error_m, error_m, updated, 0.0, 0.01, True
    )


def health(
    service: str, counters: dict[str, int], figures: dict[str, float], status: str = "running"
) -> HealthFrame:
    return HealthFrame(service, 4242, 1, status, counters, figures)


def rows_by_entity(blocks: list[ColumnBlock]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Concatenate the blocks of each entity in emission order: entity -> (samples, values)."""
    samples: dict[str, list[np.ndarray]] = {}
    values: dict[str, list[np.ndarray]] = {}
    for block in blocks:
        samples.setdefault(block.entity, []).append(block.sample)
        values.setdefault(block.entity, []).append(block.values)
    return {e: (np.concatenate(samples[e]), np.concatenate(values[e])) for e in samples}


# --------------------------------------------------------------------------------------------- accounting
def test_in_order_stream_has_no_gaps() -> None:
    acc = FrameAccounting()
    for seq in range(1000):
        assert acc.accept("k", seq) is None
    stats = acc.stats("k")
    assert (stats.received, stats.gaps, stats.gap_events, stats.rejected) == (1000, 0, 0, {})


def test_gaps_count_every_missing_sequence_number() -> None:
    rng = np.random.default_rng(7)
    sent = np.sort(rng.choice(10_000, size=9_000, replace=False)) + 5
    acc = FrameAccounting()
    for seq in sent:
        assert acc.accept("k", int(seq)) is None
    stats = acc.stats("k")
    expected_missing = int(sent[-1] - sent[0] + 1 - len(sent))
    assert stats.received == len(sent)
    assert stats.gaps == expected_missing
    assert stats.gap_events == int(np.count_nonzero(np.diff(sent) > 1))


def test_repeated_and_stale_numbers_are_rejected_with_reason() -> None:
    acc = FrameAccounting()
    for seq in (0, 1, 2, 3):
        acc.accept("k", seq)
    assert acc.accept("k", 3) is RejectReason.REPEATED_SEQUENCE
    assert acc.accept("k", 1) is RejectReason.STALE_SEQUENCE
    assert acc.accept("k", 4) is None
    stats = acc.stats("k")
    assert stats.received == 5
    assert stats.gaps == 0
    assert stats.rejected == {"repeated_sequence": 1, "stale_sequence": 1}
    assert acc.rejected_total == 2


def test_one_wild_number_does_not_derail_the_stream_but_a_restart_resyncs() -> None:
    acc = FrameAccounting(max_jump=1000)
    for seq in range(100):
        acc.accept("k", seq)
    assert acc.accept("k", 4_000_000_000) is RejectReason.SEQUENCE_JUMP
    for seq in range(100, 200):  # the genuine stream goes on unharmed
        assert acc.accept("k", seq) is None
    assert acc.accept("k", 0) is RejectReason.STALE_SEQUENCE
    # A producer restarted from zero: the first frame is refused, the next one confirms the new numbering.
    acc2 = FrameAccounting(max_jump=10)
    for seq in range(1000, 1010):
        acc2.accept("k", seq)
    assert acc2.accept("k", 0) is RejectReason.SEQUENCE_JUMP
    assert acc2.accept("k", 1) is None
    assert acc2.accept("k", 2) is None
    stats = acc2.stats("k")
    assert (stats.received, stats.resyncs, stats.gaps) == (12, 1, 0)


@pytest.mark.parametrize(
    ("dropped", "known_n", "gaps"),
    [
        # Learned knot count: exact once the first cycle has shown its last knot.
        ({(1, 19), (2, 0), (2, 1), (2, 7), (3, 19)}, None, 4),
        # A drop at the very end of cycle 0 is invisible to learning (n looks like 19) ...
        ({(0, 19), (1, 0)}, None, 1),
        # ... and counted when n is given.
        ({(0, 19), (1, 0)}, 20, 2),
    ],
)
def test_knot_gaps_use_cycle_and_knot_numbering(dropped: set, known_n: int | None, gaps: int) -> None:
    n = 20
    order = [(c, i) for c in range(4) for i in range(n)]
    acc = FrameAccounting()
    for pos in order:
        if pos not in dropped:
            assert acc.accept("knot", pos, minor_count=known_n) is None
    stats = acc.stats("knot")
    assert stats.received == len(order) - len(dropped)
    assert stats.gaps == gaps  # (3, 19), when dropped, is the last and simply never seen
    assert acc.accept("knot", (2, 3)) is RejectReason.STALE_SEQUENCE


def test_unnumbered_frames_are_only_counted() -> None:
    acc = FrameAccounting()
    for _ in range(5):
        assert acc.accept("health") is None
    assert acc.stats("health").received == 5


def test_max_jump_is_validated() -> None:
    with pytest.raises(ValueError, match="max_jump"):
        FrameAccounting(max_jump=0)


# --------------------------------------------------------------------------------------------- rejection
def test_bad_frames_are_counted_per_key_with_reason() -> None:
    core = MonitorCore()
    rng = np.random.default_rng(1)
    key = KEYS.feedback(Axis.A)
    core.step(key, feedback(0).encode(), 0)
    garbage = 0
    for _ in range(200):
        payload = rng.bytes(int(rng.integers(0, 40)))
        core.step(key, payload, 0)
        garbage += 1
    good = feedback(1).encode()
    core.step(key, good[:-3], 0)  # truncated
    core.step(key, b"\x93\x02" + good[2:], 0)  # wrong schema version
    core.step(key, Setpoint(1, 0.0, 0.0, 0, False).encode(), 0)  # another frame type on this key
    core.step("hil/bench/drive/C/feedback", good, 0)  # no such axis
    core.step("hil/other/drive/A/feedback", good, 0)  # another rig
    core.step(KEYS.health("controller"), health("trajectory", {}, {}).encode(), 0)
    core.step(key, good, 0)
    streams = core.accounting.streams
    stats = streams[key]
    # Random bytes are occasionally valid msgpack but never a valid frame.
    assert stats.rejected["malformed"] == garbage + 2
    assert stats.rejected["wrong_frame_type"] == 1
    assert stats.received == 2
    assert streams["hil/bench/drive/C/feedback"].rejected == {"unknown_key": 1}
    assert streams["hil/other/drive/A/feedback"].rejected == {"unknown_key": 1}
    assert streams[KEYS.health("controller")].rejected == {"service_mismatch": 1}
    assert core.accounting.rejected_total == garbage + 2 + 1 + 3


def test_identical_repeats_are_duplicates_not_rejections() -> None:
    core = MonitorCore()
    key = KEYS.feedback(Axis.A)
    first = feedback(0, counts=5).encode()
    for _ in range(4):  # lockstep re-publishes sample 0 until it is answered
        core.step(key, first, 0)
    core.step(key, feedback(0, counts=6).encode(), 0)  # same seq, other content: refused
    core.step(key, feedback(1).encode(), 0)
    core.step(key, feedback(1).encode(), 0)
    core.step_frame(key, feedback(2), 0)
    core.step_frame(key, feedback(2), 0)
    # The trajectory answers a re-published feedback 0 with set-points 0 and 1 again: both repeats.
    sp_key = KEYS.setpoint(Axis.A)
    for sample in (0, 1, 0, 1, 0, 1):
        core.step(sp_key, Setpoint(sample, 0.0, 0.0, 0, False).encode(), 0)
    stats = core.accounting.streams[key]
    assert (stats.received, stats.duplicates, stats.rejected) == (3, 5, {"repeated_sequence": 1})
    sp_stats = core.accounting.streams[sp_key]
    assert (sp_stats.received, sp_stats.duplicates, sp_stats.rejected) == (2, 4, {})
    rows = rows_by_entity(core.close())
    assert rows["axis_A/feedback/position_m"][0].tolist() == [0, 1, 2]
    assert rows["axis_A/setpoint/position_m"][0].tolist() == [0, 1]


def test_a_resent_lookahead_of_setpoints_is_duplicates_not_rejections() -> None:
    """On a repeat of feedback 0 the trajectory sends its whole first answer again: the 201 set-points of
    a 0.1 s look-ahead at 2 kHz, as record batches. Every one of them was accepted before."""
    core = MonitorCore()
    sp_key = KEYS.setpoint(Axis.A)
    record = KEYS.record(sp_key)
    first_answer = [Setpoint(sample, 0.001 * sample, 0.0, 0, False) for sample in range(201)]
    for start in range(0, 201, 100):  # the recording publisher's batches (100 rows)
        core.step(record, RecordColumns.from_frames(first_answer[start : start + 100]).encode(), 0)
    for start in range(0, 201, 100):  # the same answer again
        core.step(record, RecordColumns.from_frames(first_answer[start : start + 100]).encode(), 0)
    core.step(record, RecordColumns.from_frames([Setpoint(201, 0.201, 0.0, 0, False)]).encode(), 0)
    core.step(sp_key, Setpoint(150, 9.0, 0.0, 0, False).encode(), 0)  # an old sample, other content
    stats = core.accounting.streams[sp_key]
    assert (stats.received, stats.duplicates, stats.gaps) == (202, 201, 0)
    assert stats.rejected == {"stale_sequence": 1}


def test_the_setpoint_memory_is_its_last_accepted_rows_over_many_batches() -> None:
    """Batches taken at once are held, not encoded, until a frame has to be checked against them; the
    memory is still the key's last ``SETPOINT_RECENT_FRAMES`` accepted rows, across batches."""
    core = MonitorCore()
    sp_key = KEYS.setpoint(Axis.A)
    record = KEYS.record(sp_key)
    answer = [Setpoint(sample, 0.001 * sample, 0.0, 0, False) for sample in range(1500)]
    for start in range(0, 1500, 100):
        core.step(record, RecordColumns.from_frames(answer[start : start + 100]).encode(), 0)
    oldest_held = 1500 - SETPOINT_RECENT_FRAMES
    core.step(sp_key, answer[oldest_held].encode(), 0)  # inside the memory: a repeat
    core.step(sp_key, answer[1499].encode(), 0)
    core.step(sp_key, answer[oldest_held - 1].encode(), 0)  # one row older: no longer recognised
    stats = core.accounting.streams[sp_key]
    assert (stats.received, stats.duplicates) == (1500, 2)
    assert stats.rejected == {"stale_sequence": 1}


def test_record_batches_are_accounted_on_their_control_key() -> None:
    core = MonitorCore()
    key = KEYS.feedback(Axis.A)
    record = KEYS.record(key)
    frames = [feedback(seq, counts=seq) for seq in range(60)]
    core.step(record, RecordColumns.from_frames(frames[:20]).encode(), 0)
    # Batch 20..39 lost on the way: its 20 sequence numbers are the key's gaps.
    core.step(record, RecordColumns.from_frames(frames[40:]).encode(), 0)
    core.step(record, RecordColumns.from_frames([frames[59], frames[40]]).encode(), 0)  # repeat, stale
    # What the publisher could not put in columns comes as a FrameBatch: refused on the control key.
    core.step(record, FrameBatch((b"\x00junk",)).encode(), 0)
    core.step(record, b"\x91\x01", 0)  # not a batch: the record key's own refusal
    core.step(record, feedback(61).encode(), 0)  # a frame, but not a batch
    core.step(record, RecordColumns.from_frames([DriveCommand(0, 0, 0)]).encode(), 0)  # another key's rows
    bad_column = msgpack.packb([1, 8, 1, 1, [b"\x00" * 4] * 9])  # 4 bytes where timestamp_ns needs 8
    core.step(record, bad_column, 0)
    streams = core.accounting.streams
    stats = streams[key]
    assert (stats.received, stats.gaps, stats.duplicates) == (40, 20, 1)
    assert stats.rejected == {"malformed": 1, "stale_sequence": 1}
    assert streams[record].rejected == {"malformed": 2, "wrong_frame_type": 2}
    assert "timestamp_ns" in streams[record].last_error
    assert streams[record].received == 0
    rows = rows_by_entity(core.close())
    assert rows["axis_A/feedback/position_m"][0].tolist() == [*range(20), *range(40, 60)]


def test_a_record_frame_batch_of_frames_is_accounted_like_columns() -> None:
    core = MonitorCore()
    key = KEYS.command(Axis.B)
    commands = [DriveCommand(seq, 0x3F, seq) for seq in range(5)]
    core.step(KEYS.record(key), FrameBatch(tuple(c.encode() for c in commands)).encode(), 0)
    assert core.accounting.streams[key].received == 5


def test_a_record_key_of_another_rig_is_refused() -> None:
    core = MonitorCore()
    other = RigKeys("other")
    record = other.record(other.command(Axis.A))
    core.step(record, RecordColumns.from_frames([DriveCommand(0, 0, 0)]).encode(), 0)
    assert core.accounting.streams[record].rejected == {"unknown_key": 1}
    assert core.accounting.received_total == 0


def test_unknown_keys_are_bounded() -> None:
    core = MonitorCore()
    for i in range(1000):
        core.step(f"hil/bench/junk{i}", b"", 0)
    assert len(core.accounting.streams) <= 257
    assert core.accounting.rejected_total == 1000


# --------------------------------------------------------------------------------------------- batching
def test_batcher_emits_full_blocks_and_close_flushes_everything() -> None:
    batcher = ColumnBatcher(block_rows=50, flush_interval_ns=10**9)
    group = batcher.group("g", ("a", "b"))
    assert batcher.poll(0) == []
    blocks: list[ColumnBlock] = []
    for k in range(123):
        group.append((k, 2.0 * k, -k))
        blocks.extend(batcher.poll(1))
    assert [b.rows for b in blocks] == [50, 50, 50, 50]  # two full blocks, one per entity each
    assert batcher.pending_rows == 23
    blocks.extend(batcher.drain())
    assert batcher.pending_rows == 0
    rows = rows_by_entity(blocks)
    np.testing.assert_array_equal(rows["a"][0], np.arange(123))
    np.testing.assert_array_equal(rows["a"][1], 2.0 * np.arange(123))
    np.testing.assert_array_equal(rows["b"][1], -np.arange(123.0))


def test_batcher_flushes_on_time() -> None:
    batcher = ColumnBatcher(block_rows=1000, flush_interval_ns=100)
    batcher.group("g", ("a",))
    assert batcher.poll(0) == []
    batcher.append("g", (1, 1.0))
    assert batcher.poll(99) == []
    (block,) = batcher.poll(100)
    assert block.rows == 1
    assert batcher.poll(150) == []


def test_batcher_rejects_bad_parameters_and_redeclaration() -> None:
    with pytest.raises(ValueError, match="block_rows"):
        ColumnBatcher(block_rows=0)
    with pytest.raises(ValueError, match="flush_interval_ns"):
        ColumnBatcher(flush_interval_ns=0)
    batcher = ColumnBatcher()
    group = batcher.group("g", ("a",))
    assert batcher.group("g", ("a",)) is group  # same declaration: the same group
    with pytest.raises(ValueError, match="already declared"):
        batcher.group("g", ("a", "b"))


@settings(max_examples=60, deadline=None)
@given(
    ops=st.lists(
        st.one_of(
            st.tuples(st.just("row"), st.sampled_from(["g1", "g2", "g3"]), st.floats(-1e9, 1e9)),
            st.tuples(st.just("poll"), st.integers(0, 50), st.just(0.0)),
        ),
        max_size=300,
    ),
    block_rows=st.integers(1, 17),
)
def test_batching_loses_no_row_and_keeps_order(ops: list[tuple], block_rows: int) -> None:
    batcher = ColumnBatcher(block_rows=block_rows, flush_interval_ns=20)
    for name in ("g1", "g2", "g3"):
        batcher.group(name, (f"{name}/x",), cycle=name == "g3")
    sent: dict[str, list[tuple[int, float]]] = {"g1": [], "g2": [], "g3": []}
    blocks: list[ColumnBlock] = []
    t_ns = 0
    for i, (op, arg, value) in enumerate(ops):
        if op == "row":
            row = (i, 7, value) if arg == "g3" else (i, value)
            sent[arg].append((i, value))
            batcher.append(arg, row)
        else:
            t_ns += arg
            blocks.extend(batcher.poll(t_ns))
    blocks.extend(batcher.drain())
    assert all(b.rows <= block_rows for b in blocks)
    got = rows_by_entity(blocks)
    for name, rows in sent.items():
        if not rows:
            assert f"{name}/x" not in got
            continue
        samples, values = got[f"{name}/x"]
        assert samples.tolist() == [r[0] for r in rows]
        assert values.tolist() == [r[1] for r in rows]
    for block in blocks:
        assert (block.cycle is not None) == block.entity.startswith("g3")


# --------------------------------------------------------------------------------------------- core
def run_loop(core: MonitorCore, samples: int, drop_feedback: set[int] = frozenset()) -> list[ColumnBlock]:
    """A synthetic loop: feedback A/B, commands A/B, set-points one ahead, a knot every 50 samples."""
    blocks: list[ColumnBlock] = []
    rng = np.random.default_rng(3)
    positions = rng.integers(-50_000, 50_000, size=samples)
    for k in range(samples):
        t_ns = k * TS_NS
        frames = []
        if k not in drop_feedback:
            frames.append((KEYS.feedback(Axis.A), feedback(k, int(positions[k]))))
        frames += [
            (KEYS.feedback(Axis.B), feedback(k, -int(positions[k]))),
            (KEYS.setpoint(Axis.A), Setpoint(k + 1, (k + 1) * 1e-5, 0.0, 0, False)),
            (KEYS.command(Axis.A), DriveCommand(k, int(ControlWord.operate()), 100, None)),
            (KEYS.command(Axis.B), DriveCommand(k, int(ControlWord.operate()), -100, None)),
        ]
        if k % 50 == 0:
            frames.append((KEYS.knot(Axis.A), knot(k // 1000, (k // 50) % 20, updated=(k // 50) % 20)))
        for key, frame in frames:
            blocks.extend(core.step(key, frame.encode(), t_ns))
    return blocks


def test_core_rows_per_entity_and_tracking_error() -> None:
    core = MonitorCore(MonitorConfig(metres_per_count=1e-6, knots_per_cycle=20))
    n = 2_000
    dropped = {100, 101, 102, 1500}
    blocks = run_loop(core, n, drop_feedback=dropped)
    blocks += core.close()
    rows = rows_by_entity(blocks)
    assert rows["axis_A/feedback/position_m"][0].size == n - len(dropped)
    assert rows["axis_B/feedback/position_m"][0].size == n
    assert rows["axis_A/setpoint/position_m"][0].size == n
    assert rows["axis_B/command/demand_current_ma"][0].size == n
    # The state and the control word never change here: one row each, at the first sample.
    assert rows["axis_A/drive/state"][1].tolist() == [DriveState.OPERATION_ENABLED]
    assert rows["axis_A/command/control_word"][1].tolist() == [int(ControlWord.operate())]
    # Tracking error at sample k pairs set-point k (published with feedback k-1) with feedback k.
    samples, error = rows["axis_A/tracking_error_m"]
    expected_samples = [k for k in range(1, n) if k not in dropped]
    assert samples.tolist() == expected_samples
    rng = np.random.default_rng(3)
    positions = rng.integers(-50_000, 50_000, size=n)
    expected = np.array([k * 1e-5 - positions[k] * 1e-6 for k in expected_samples])
    np.testing.assert_allclose(error, expected, rtol=0, atol=1e-15)
    assert rows["axis_A/knot/error_m"][0].size == n // 50
    # One vector row per RC update: every control point's change from p* (0 before its first update).
    samples, changes = rows["axis_A/control_points/change_m"]
    assert changes.shape == (n // 50, 20)
    expected_changes = np.zeros((n // 50, 20))
    for row in range(n // 50):
        expected_changes[row, : min(row, 19) + 1] = 0.01
    np.testing.assert_allclose(changes, expected_changes, rtol=0, atol=1e-15)
    stats = core.accounting.streams[KEYS.feedback(Axis.A)]
    assert (stats.received, stats.gaps, stats.gap_events) == (n - 4, 4, 2)
    assert core.batcher.pending_rows == 0
    assert core.batcher.rows_in == core.batcher.rows_out


def test_control_points_are_changes_from_p_star_and_rc_switches_are_markers() -> None:
    core = MonitorCore()  # n unknown: the vector widens as higher control points are updated
    frames = [
        KnotFrame(0, 0, 100, 0.05, 0.049, 1e-3, 2, 0.020, 0.021, True),  # p*_2 = 0.020
        KnotFrame(0, 1, 200, 0.06, 0.059, 1e-3, 4, 0.030, 0.0305, True),  # p*_4 = 0.030
        KnotFrame(0, 2, 300, 0.07, 0.070, 0.0, 2, 0.021, 0.0225, True),  # p^r_2 moved on: 0.0025 from p*
    ]
    blocks = [b for frame in frames for b in core.step(KEYS.knot(Axis.A), frame.encode(), 0)]
    setpoints = [Setpoint(k, 0.0, 0.0, 0, k in (3, 4, 7)) for k in range(10)]
    core.step(KEYS.record(KEYS.setpoint(Axis.A)), RecordColumns.from_frames(setpoints).encode(), 0)
    blocks += core.close()
    changes = [b for b in blocks if b.entity == "axis_A/control_points/change_m"]
    assert [b.values.shape for b in changes] == [(1, 3), (2, 5)]
    np.testing.assert_allclose(changes[0].values, [[0, 0, 0.001]], atol=1e-15)
    np.testing.assert_allclose(changes[1].values, [[0, 0, 0.001, 0, 0.0005], [0, 0, 0.0025, 0, 0.0005]])
    # RC on at 3 and 7, off at 5 and 8 (the first flag, off, is no switch), from the record batch at
    # once and frame by frame alike.
    single = MonitorCore()
    for frame in setpoints:
        single.step(KEYS.setpoint(Axis.A), frame.encode(), 0)
    for emitted in (blocks, single.close()):
        markers = {
            b.entity: (b.sample.tolist(), b.values.tolist()) for b in emitted if "/markers/" in b.entity
        }
        assert markers == {
            "axis_A/markers/rc_on": ([3, 7], [0.0, 0.0]),
            "axis_A/markers/rc_off": ([5, 8], [0.0, 0.0]),
        }


def test_core_time_flush_reaches_slow_series_within_the_interval() -> None:
    core = MonitorCore(MonitorConfig(flush_interval_ns=200_000_000))
    core.step(KEYS.knot(Axis.A), knot(0, 0).encode(), 0)
    emitted = core.poll(150_000_000)
    assert "axis_A/knot/error_m" not in {b.entity for b in emitted}
    emitted = core.poll(400_000_000)
    assert "axis_A/knot/error_m" in {b.entity for b in emitted}


def test_drive_fault_and_instability_become_events() -> None:
    core = MonitorCore()
    key = KEYS.feedback(Axis.A)
    core.step(key, feedback(0).encode(), 0)
    core.step(key, feedback(1, state=DriveState.ERROR, error=1).encode(), 0)
    core.step(
        KEYS.cycle(Axis.A), CycleFrame(0, 1.0, 0.5, 1.0, True, False, "via error grew 3 cycles").encode(), 0
    )
    events = [b for b in core.close() if b.kind is BlockKind.TEXT]
    texts = [t for b in events for t in b.values.tolist()]
    assert any("ERROR" in t and "COMMAND_WATCHDOG" in t for t in texts)
    assert any("via error grew 3 cycles" in t for t in texts)


def _entities(blocks: list[ColumnBlock]) -> dict[str, tuple[list[int], list[float]]]:
    out: dict[str, tuple[list[int], list[float]]] = {}
    for block in blocks:
        samples, values = out.setdefault(block.entity, ([], []))
        samples += block.sample.tolist()
        values += block.values.tolist()
    return out


@pytest.mark.parametrize("as_columns", [True, False])
def test_the_drive_schedule_is_recorded_every_sample_with_missed_and_late_slots_as_events(
    as_columns: bool,
) -> None:
    core = MonitorCore()
    rows = [DriveTiming(k, 1_000 * k, k == 3, 2 if k == 4 else 0) for k in range(6)]
    record_key = KEYS.record(KEYS.timing(Axis.A))
    if as_columns:
        blocks = core.step(record_key, RecordColumns.from_frames(rows).encode(), 0)
    else:  # a record batch of frames (the fallback path), frame by frame
        blocks = core.step(record_key, FrameBatch(tuple(r.encode() for r in rows)).encode(), 0)
    series = _entities(blocks + core.close())
    assert series["axis_A/timing/lateness_us"] == (list(range(6)), [float(k) for k in range(6)])
    assert series["axis_A/timing/missed"] == ([3, 4], [1.0, 0.0])
    assert series["axis_A/timing/late"] == ([3, 4], [0.0, 2.0])
    stream = core.summary({})["streams"][KEYS.timing(Axis.A)]
    assert stream == {"received": 6, "gaps": 0}
    # A lost record batch is a gap of the schedule's stream, as of any recorded stream.
    core.step(record_key, RecordColumns.from_frames([DriveTiming(9, 0, False, 0)]).encode(), 0)
    gapped = core.summary({})["streams"][KEYS.timing(Axis.A)]
    assert gapped["received"] == 7 and gapped["gaps"] == 3


def test_slow_groups_flush_every_few_intervals() -> None:
    from services.monitor.columns import SLOW_FLUSHES

    batcher = ColumnBatcher(block_rows=1000, flush_interval_ns=100)
    fast = batcher.group("fast", ("fast",))
    slow = batcher.group("slow", ("slow",), slow=True)
    batcher.poll(0)
    fast.append((1, 1.0))
    slow.append((1, 2.0))
    assert [b.entity for b in batcher.poll(100)] == ["fast"], "a slow group waits for its own flush"
    emitted = [b.entity for t in range(2, SLOW_FLUSHES + 1) for b in batcher.poll(100 * t)]
    assert emitted == ["slow"]
    slow.append((2, 3.0))
    assert [b.entity for b in batcher.drain()] == ["slow"], "drain (the end of a run) takes everything"


def test_a_services_health_is_two_vector_entities_of_rates_and_figures() -> None:
    """Counters become their increase per second between frames (0.5 s apart here); a counter that went
    down (the service restarted) gives no rate for that frame (NaN in its column); a counter first seen
    later widens the entity from that row on, the earlier columns keeping their place."""
    core = MonitorCore()
    frames = [
        ({"samples": 10, "overruns": 0}, {"jitter_max_us": 5.0}),
        ({"samples": 10, "overruns": 0}, {"jitter_max_us": 5.0}),
        ({"samples": 20, "overruns": 0}, {"jitter_max_us": 6.0}),
        ({"samples": 5, "overruns": 0}, {"jitter_max_us": 6.0}),
        ({"samples": 10, "overruns": 1, "faults": 0}, {"jitter_max_us": 6.0}),
        ({"samples": 15, "overruns": 1, "faults": 1}, {"jitter_max_us": 6.0}),
    ]
    for i, (counters, figures) in enumerate(frames):
        frame = HealthFrame("emulator", 4242, 1 + i * 500_000_000, "running", counters, figures)
        core.step(KEYS.health("emulator"), frame.encode(), 0)
    blocks = [b for b in core.close() if b.entity.startswith("timing/emulator/")]
    assert {b.entity for b in blocks} == {"timing/emulator/rates", "timing/emulator/figures"}
    rates = [b for b in blocks if b.entity == "timing/emulator/rates"]
    narrow = next(b for b in rates if b.values.shape[1] == 2)
    wide = next(b for b in rates if b.values.shape[1] == 3)
    assert narrow.names == ("samples_per_s", "overruns_per_s")
    # faults first comes in frame 4 with no rate yet (nothing to differ from): it widens at frame 5.
    np.testing.assert_array_equal(narrow.values, [[0.0, 0.0], [20.0, 0.0], [np.nan, 0.0], [10.0, 2.0]])
    assert wide.names == ("samples_per_s", "overruns_per_s", "faults_per_s")
    np.testing.assert_array_equal(wide.values, [[10.0, 0.0, 2.0]])
    figures = next(b for b in blocks if b.entity == "timing/emulator/figures")
    assert figures.names == ("jitter_max_us",)
    np.testing.assert_array_equal(figures.values[:, 0], [5.0, 5.0, 6.0, 6.0, 6.0, 6.0])


# --------------------------------------------------------------------------------------------- summary


def test_summary_has_every_key_and_figures_from_health_and_cycles() -> None:
    core = MonitorCore()
    run_loop(core, 200, drop_feedback={10})
    emulator = health(
        "emulator",
        {"samples": 200, "late_a": 2, "late_b": 1, "missed_a": 0, "missed_b": 4},
        {"latency_p50_us": 120.0, "latency_p99_us": 480.5, "latency_max_us": 900.0},
    )
    core.step(KEYS.health("emulator"), emulator.encode(), 0)
    core.step(KEYS.health("controller"), health("controller", {"stale_setpoints": 3}, {}).encode(), 0)
    for c in range(3):
        frame = CycleFrame(c, 1e-3 / (c + 1), 5e-4 / (c + 1), 2e-3, c > 0, True, "")
        core.step(KEYS.cycle(Axis.A), frame.encode(), 0)
    core.step(KEYS.feedback(Axis.A), b"\x00", 0)
    summary = json.loads(json.dumps(core.summary({"degree": 3}, monitor_pid=77, recording_id="r")))
    assert summary.keys() >= SUMMARY_KEYS
    assert summary["config"] == {"degree": 3}
    assert summary["services"]["emulator"]["pid"] == 4242
    assert summary["services"]["controller"]["stale_setpoints"] == 3
    assert summary["services"]["monitor"]["pid"] == 77
    assert [c["index"] for c in summary["cycles"]] == [0, 1, 2]
    assert summary["cycles"][1] == {
        "index": 1,
        "rc_active": True,
        "via_error_max_m": 5e-4,
        "via_error_rms_m": 2.5e-4,
        "intersample_error_max_m": 2e-3,
        "stable": True,
    }
    assert summary["stable"] is True
    assert summary["stability_reason"] == ""
    assert summary["timing"]["samples"] == 200
    assert summary["timing"]["late_commands"] == 3
    assert summary["timing"]["missed_commands"] == 4
    assert summary["timing"]["latency_us"] == {"p50": 120.0, "p99": 480.5, "max": 900.0}
    assert summary["timing"]["latency_source"] == "emulator"
    assert summary["streams"][KEYS.feedback(Axis.A)]["received"] == 199
    assert summary["streams"][KEYS.feedback(Axis.A)]["gaps"] == 1
    assert summary["streams"][KEYS.feedback(Axis.B)] == {"received": 200, "gaps": 0}
    assert summary["rejected_frames"] == 1
    assert summary["recording_id"] == "r"


def test_summary_real_time_latency_is_the_answering_services_and_names_the_longest_stall() -> None:
    core = MonitorCore()
    emulator = health(
        "emulator",
        {"samples": 120_000, "missed_a": 3, "missed_b": 1},
        {"jitter_max_us": 612.5, "jitter_max_sample": 81_234.0, "jitter_p99_us": 40.0, "slipped_us": 1500.0},
    )
    core.step(KEYS.health("emulator"), emulator.encode(), 0)
    answers = {"controller": (210.0, 390.0, 1100.0), "disturbance": (190.0, 420.0, 800.0)}
    for name, (p50, p99, top) in answers.items():
        figures = {"answer_latency_p50_us": p50, "answer_latency_p99_us": p99, "answer_latency_max_us": top}
        core.step(KEYS.health(name), health(name, {}, figures).encode(), 0)
    timing = core.summary({})["timing"]
    assert timing["answer_latency_us"] == {
        name: {"p50": p50, "p99": p99, "max": top} for name, (p50, p99, top) in answers.items()
    }
    assert timing["latency_us"] == {"p50": 210.0, "p99": 420.0, "max": 1100.0}, "the worst of the two"
    assert timing["latency_source"].startswith("answer latency")
    assert timing["longest_stall_us"] == 612.5 and timing["longest_stall_sample"] == 81_234
    assert timing["slipped_us"] == 1500.0, "emulated time the emulator's own stalls took"
    assert timing["missed_commands"] == 4


def test_summary_top_level_rejected_frames_is_the_whole_rigs_total() -> None:
    core = MonitorCore()
    core.step(KEYS.health("controller"), health("controller", {"rejected_frames": 7172}, {}).encode(), 0)
    core.step(KEYS.health("emulator"), health("emulator", {"rejected_frames": 7172}, {}).encode(), 0)
    core.step(KEYS.health("bridge-b"), health("bridge-b", {"rejected_frames": 3}, {}).encode(), 0)
    core.step(KEYS.health("trajectory"), health("trajectory", {"frames_in": 10}, {}).encode(), 0)
    # The monitor's own health frame lags; its count in the summary is its accounting's, now.
    core.step(KEYS.health("monitor"), health("monitor", {"rejected_frames": 0}, {}).encode(), 0)
    core.step(KEYS.feedback(Axis.A), b"\xc1", 0)
    core.step(KEYS.cycle(Axis.A), b"\xc1", 0)
    for summary in (core.summary({}, monitor_pid=77), core.summary({})):
        counts = {name: entry.get("rejected_frames") for name, entry in summary["services"].items()}
        assert counts == {
            "controller": 7172,
            "emulator": 7172,
            "bridge-b": 3,
            "trajectory": None,
            "monitor": 2,
        }
        assert summary["rejected_frames"] == 7172 + 7172 + 3 + 2
    assert MonitorCore().summary({})["rejected_frames"] == 0


def test_summary_reports_the_first_unstable_cycle_and_missing_timing() -> None:
    core = MonitorCore()
    core.step(KEYS.cycle(Axis.A), CycleFrame(0, 1e-3, 1e-3, 1e-3, True, True, "").encode(), 0)
    core.step(KEYS.cycle(Axis.A), CycleFrame(1, 9e-3, 9e-3, 9e-3, True, False, "diverging").encode(), 0)
    summary = core.summary({})
    assert summary["stable"] is False
    assert summary["stability_reason"] == "cycle 1: diverging"
    assert summary["timing"]["samples"] is None
    assert summary["timing"]["latency_us"] == {"p50": None, "p99": None, "max": None}
    assert summary["timing"]["longest_stall_us"] is None and summary["timing"]["latency_source"] is None


def test_summary_unstable_from_health_status() -> None:
    core = MonitorCore()
    core.step(KEYS.health("trajectory"), health("trajectory", {}, {}, status="unstable").encode(), 0)
    summary = core.summary({})
    assert summary["stable"] is False
    assert "trajectory" in summary["stability_reason"]


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="period_ns"):
        MonitorConfig(period_ns=0)
    with pytest.raises(ValueError, match="metres_per_count"):
        MonitorConfig(metres_per_count=-1.0)


def test_core_imports_neither_zenoh_nor_rerun() -> None:
    code = (
        "import sys, services.monitor.core; print(sorted(m for m in ('zenoh', 'rerun') if m in sys.modules))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "[]"
