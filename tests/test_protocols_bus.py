"""InprocBus semantics (the fake every unit test uses) and key-expression matching against Zenoh's own."""

import subprocess
import sys
import threading
import time

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import (
    Axis,
    DriveCommand,
    DriveFeedback,
    FrameBatch,
    ProtocolError,
    RecordColumns,
    RigKeys,
    Setpoint,
    decode_any,
    decode_record,
    decode_record_table,
)
from protocols.bus import (
    BusClosedError,
    InprocBus,
    InprocNetwork,
    Message,
    RecordingPublisher,
    StreamClass,
    key_expr_matches,
    stream_class_of,
)

KEYS = RigKeys("bench")


def test_put_reaches_matching_inboxes_only() -> None:
    with InprocBus() as bus:
        feedback_a = bus.inbox([KEYS.feedback(Axis.A)])
        everything = bus.inbox([KEYS.everything()])
        command = bus.inbox([KEYS.command(Axis.A)])
        bus.publisher(KEYS.feedback(Axis.A), StreamClass.CONTROL).put(b"fb")
        assert feedback_a.recv(0) == Message(KEYS.feedback(Axis.A), b"fb")
        assert everything.recv(0) == Message(KEYS.feedback(Axis.A), b"fb")
        assert command.recv(0) is None


def test_inbox_over_several_keys_is_one_fifo_in_publication_order() -> None:
    with InprocBus() as bus:
        inbox = bus.inbox([KEYS.feedback(Axis.A), KEYS.setpoint(Axis.A)])
        fb = bus.publisher(KEYS.feedback(Axis.A), StreamClass.CONTROL)
        sp = bus.publisher(KEYS.setpoint(Axis.A), StreamClass.CONTROL)
        for i in range(5):
            fb.put(bytes([i]))
            sp.put(bytes([100 + i]))
        got = [inbox.recv(0) for _ in range(10)]
        assert [m.payload[0] for m in got if m is not None] == [v for i in range(5) for v in (i, 100 + i)]
        assert inbox.recv(0) is None


def test_peers_on_one_network_hear_each_other() -> None:
    network = InprocNetwork()
    with InprocBus(network=network) as a, InprocBus(network=network) as b:
        inbox = b.inbox([KEYS.command(Axis.B)])
        a.publisher(KEYS.command(Axis.B), StreamClass.CONTROL).put(b"x")
        assert inbox.recv(0) == Message(KEYS.command(Axis.B), b"x")
    with InprocBus() as other:
        lonely = other.inbox([KEYS.command(Axis.B)])
        InprocBus().publisher(KEYS.command(Axis.B), StreamClass.CONTROL).put(b"y")
        assert lonely.recv(0) is None


def test_recv_times_out_and_wakes_on_put_from_another_thread() -> None:
    with InprocBus() as bus:
        inbox = bus.inbox([KEYS.knot(Axis.A)])
        t0 = time.monotonic()
        assert inbox.recv(0.05) is None
        assert time.monotonic() - t0 >= 0.04
        publisher = bus.publisher(KEYS.knot(Axis.A), StreamClass.MONITOR)
        timer = threading.Timer(0.02, publisher.put, args=(b"k",))
        timer.start()
        try:
            assert inbox.recv(5.0) == Message(KEYS.knot(Axis.A), b"k")
        finally:
            timer.join()


def test_close_wakes_a_blocked_reader_and_is_idempotent() -> None:
    bus = InprocBus()
    inbox = bus.inbox([KEYS.cycle(Axis.A)])
    result: list[object] = []
    reader = threading.Thread(target=lambda: result.append(inbox.recv(None)))
    reader.start()
    time.sleep(0.01)
    bus.close()
    reader.join(timeout=2.0)
    assert not reader.is_alive() and result == [None]
    bus.close()
    with pytest.raises(BusClosedError):
        bus.inbox([KEYS.cycle(Axis.A)])


def test_put_after_close_raises() -> None:
    bus = InprocBus()
    publisher = bus.publisher(KEYS.feedback(Axis.A), StreamClass.CONTROL)
    bus.close()
    with pytest.raises(BusClosedError):
        publisher.put(b"late")


def test_liveliness_tokens_follow_declare_undeclare_and_close() -> None:
    network = InprocNetwork()
    observer = InprocBus(network=network)
    node = InprocBus(network=network)
    token = node.declare_alive("controller")
    node.declare_alive("emulator")
    InprocBus("other-rig", network=network).declare_alive("monitor")
    assert observer.alive_services() == {"controller", "emulator"}
    token.undeclare()
    token.undeclare()
    assert observer.alive_services() == {"emulator"}
    node.close()
    assert observer.alive_services() == set()


def test_publisher_and_inbox_reject_bad_keys() -> None:
    with InprocBus() as bus:
        with pytest.raises(ValueError, match="key"):
            bus.publisher("hil/bench/**", StreamClass.CONTROL)
        with pytest.raises(ValueError, match="key"):
            bus.publisher("hil//x", StreamClass.CONTROL)
        with pytest.raises(ValueError, match="keys"):
            bus.inbox("hil/bench/**")  # a string, not a sequence of key-expressions
        with pytest.raises(ValueError, match="keys"):
            bus.inbox(["hil/b$*"])
        with pytest.raises(ValueError, match="stream"):
            bus.publisher(KEYS.feedback(Axis.A), "control")  # type: ignore[arg-type]


def test_stream_class_of_every_key_kind() -> None:
    for axis in Axis:
        for key in (KEYS.feedback(axis), KEYS.command(axis), KEYS.setpoint(axis)):
            assert stream_class_of(key) is StreamClass.CONTROL
        for key in (KEYS.knot(axis), KEYS.cycle(axis)):
            assert stream_class_of(key) is StreamClass.MONITOR
    assert stream_class_of(KEYS.health("x")) is StreamClass.MONITOR
    for axis in Axis:
        assert stream_class_of(KEYS.record(KEYS.feedback(axis))) is StreamClass.RECORD


CHUNK = st.sampled_from(["a", "b", "c"])
PATTERN_CHUNK = st.sampled_from(["a", "b", "*", "**"])


@given(st.lists(PATTERN_CHUNK, min_size=1, max_size=5), st.lists(CHUNK, min_size=1, max_size=5))
@settings(max_examples=400, deadline=None)
def test_key_expr_matching_agrees_with_zenoh(pattern: list[str], key: list[str]) -> None:
    expr = "/".join(pattern)
    concrete = "/".join(key)
    reference = zenoh.KeyExpr.autocanonize(expr).includes(zenoh.KeyExpr(concrete))  # same meaning, canon form
    assert key_expr_matches(expr, concrete) == reference


def test_wire_contract_and_bus_seam_import_without_zenoh() -> None:
    code = (
        "import sys, protocols, protocols.bus, protocols.frames, protocols.keys, protocols.units\n"
        "sys.exit(int('zenoh' in sys.modules))"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def _drain(inbox: object) -> list[bytes]:
    out = []
    while (message := inbox.recv(0)) is not None:  # type: ignore[attr-defined]
        out.append(message.payload)
    return out


def _recorder(bus: InprocBus, key: str, frames_per_batch: int, max_age_s: float) -> RecordingPublisher:
    return RecordingPublisher(
        bus.publisher(key, StreamClass.CONTROL),
        bus.publisher(KEYS.record(key), StreamClass.RECORD),
        frames_per_batch=frames_per_batch,
        max_age_s=max_age_s,
    )


def test_recording_publisher_sends_each_frame_once_and_a_batched_record() -> None:
    key = KEYS.command(Axis.A)
    with InprocBus() as bus:
        control_in = bus.inbox([key])
        record_in = bus.inbox([KEYS.record(key)])
        recorder = _recorder(bus, key, frames_per_batch=4, max_age_s=60.0)
        commands = [DriveCommand(seq, 0x3F, seq, None if seq % 3 else -seq) for seq in range(10)]
        for command in commands[:5]:
            recorder.put(command.encode())  # bytes: decoded once for the record
        for command in commands[5:]:
            recorder.put_frame(command)  # the frame itself
        assert _drain(control_in) == [c.encode() for c in commands]  # the loop's path: every frame at once
        batches = [decode_record(DriveCommand, p) for p in _drain(record_in)]
        assert batches == [commands[0:4], commands[4:8]]  # columns (RecordColumns), in order
        recorder.flush()
        recorder.flush()  # nothing held: no empty batch
        assert [decode_record(DriveCommand, p) for p in _drain(record_in)] == [commands[8:]]
        assert recorder.batches == 3 and recorder.key == key


def test_put_control_then_hold_is_put_frame_with_the_record_work_later() -> None:
    """The emulator's order: both drives' control frames first, then their records."""
    key = KEYS.feedback(Axis.A)
    frames = [DriveCommand(seq, 0x3F, seq, None) for seq in range(6)]
    results = []
    for split in (False, True):
        with InprocBus() as bus:
            control_in, record_in = bus.inbox([key]), bus.inbox([KEYS.record(key)])
            recorder = _recorder(bus, key, frames_per_batch=3, max_age_s=60.0)
            for frame in frames:
                if split:
                    batches = recorder.batches
                    recorder.put_control(frame)
                    assert recorder.batches == batches  # no record work in put_control
                    recorder.hold(frame, checked=True)
                else:
                    recorder.put_frame(frame)
            results.append((_drain(control_in), [decode_record(DriveCommand, p) for p in _drain(record_in)]))
    assert results[0] == results[1]
    assert results[1][1] == [frames[0:3], frames[3:6]]


def test_recording_publisher_records_bytes_that_are_not_frames_in_their_place() -> None:
    key = KEYS.feedback(Axis.A)
    with InprocBus() as bus:
        record_in = bus.inbox([KEYS.record(key)])
        recorder = _recorder(bus, key, frames_per_batch=5, max_age_s=60.0)
        feedback = [DriveFeedback(seq, seq, 0, 8, 0, 0, 0, 0, 0) for seq in range(4)]
        recorder.put_frame(feedback[0])
        recorder.put_frame(feedback[1])
        recorder.put(b"\xc1garbage")
        recorder.put(DriveCommand(1, 0, 0).encode())  # a frame, but of another key
        recorder.put_frame(feedback[2])
        payloads = _drain(record_in)  # five held: one batch of runs, in order
        assert [type(decode_any(p)) for p in payloads] == [
            RecordColumns,
            FrameBatch,
            RecordColumns,
            RecordColumns,
        ]
        assert decode_record(DriveFeedback, payloads[0]) == feedback[:2]
        assert FrameBatch.decode(payloads[1]).frames == (b"\xc1garbage",)
        assert decode_record_table(payloads[2]).frame_type is DriveCommand  # the monitor refuses it there
        assert decode_record(DriveFeedback, payloads[3]) == feedback[2:3]
        with pytest.raises(ProtocolError, match=r"Setpoint\.position_m"):
            recorder.put_frame(Setpoint(0, float("nan"), 0.0, 0, False))  # never reaches either key
        recorder.flush()
        assert _drain(record_in) == []


def test_recording_publisher_sends_a_partial_batch_once_it_is_old() -> None:
    key = KEYS.feedback(Axis.B)
    with InprocBus() as bus:
        record_in = bus.inbox([KEYS.record(key)])
        recorder = _recorder(bus, key, frames_per_batch=100, max_age_s=0.01)
        recorder.put(b"first")
        assert _drain(record_in) == []
        time.sleep(0.02)
        recorder.put(b"second")  # finds the oldest held frame over max_age_s: both go out
        assert [FrameBatch.decode(p).frames for p in _drain(record_in)] == [(b"first", b"second")]


@pytest.mark.parametrize(("frames_per_batch", "max_age_s"), [(0, 0.1), (257, 0.1), (True, 0.1), (4, 0.0)])
def test_recording_publisher_validates_its_parameters(frames_per_batch: int, max_age_s: float) -> None:
    with InprocBus() as bus:
        publisher = bus.publisher(KEYS.feedback(Axis.A), StreamClass.CONTROL)
        with pytest.raises(ValueError, match=r"frames_per_batch|max_age_s"):
            RecordingPublisher(publisher, publisher, frames_per_batch, max_age_s)


def test_put_frames_sends_one_batch_on_the_control_key_and_holds_the_frames_for_the_record() -> None:
    from protocols.frames import Setpoint, decode_frames, decode_record

    with InprocBus() as bus:
        key = KEYS.setpoint(Axis.A)
        control = bus.inbox([key])
        record = bus.inbox([KEYS.record(key)])
        recorder = _recorder(bus, key, frames_per_batch=3, max_age_s=10.0)
        frames = [Setpoint(k, 0.01 * k, 0.0, 0, False) for k in range(3)]
        recorder.put_frames(frames)
        sent = _drain(control)
        assert len(sent) == 1 and decode_frames(Setpoint, sent[0]) == frames
        batches = _drain(record)
        assert len(batches) == 1 and decode_record(Setpoint, batches[0]) == frames
        recorder.put_frames([])  # nothing to send
        assert _drain(control) == []


def test_a_phase_shortens_the_first_batch_and_checked_frames_give_the_same_columns() -> None:
    from protocols.frames import DriveFeedback, RecordColumns

    with InprocBus() as bus:
        key = KEYS.feedback(Axis.B)
        record = bus.inbox([KEYS.record(key)])
        recorder = RecordingPublisher(
            bus.publisher(key, StreamClass.CONTROL),
            bus.publisher(KEYS.record(key), StreamClass.RECORD),
            frames_per_batch=10,
            max_age_s=10.0,
            phase=4,
        )
        frames = [DriveFeedback(k, 0, 0, 8, 0, 0, k, 0, 0) for k in range(16)]
        for frame in frames:
            recorder.put_frame(frame)
        batches = _drain(record)
        # 6 rows first (10 - phase 4), then full batches of 10; the fast build gives the checked bytes.
        assert batches == [
            RecordColumns.from_frames(frames[:6]).encode(),
            RecordColumns.from_frames(frames[6:16]).encode(),
        ]
