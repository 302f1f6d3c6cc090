"""The trajectory node over the in-memory bus in a thread, and the ``rc-hil trajectory`` command line."""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner, Result

from protocols.bus import InprocBus, InprocNetwork, StreamClass, publisher_for, record_batch_rows
from protocols.frames import (
    CycleFrame,
    DriveFeedback,
    DriveState,
    ErrorCode,
    Frame,
    FrameBatch,
    HealthFrame,
    KnotFrame,
    Setpoint,
    decode_any,
    decode_frames,
)
from protocols.keys import Axis, KeyKind, RigKeys
from protocols.node import NodeOptions, StopFlag
from services.cli import build_app
from services.rc_trajectory.fault_gate import DriveFaultGate
from services.rc_trajectory.node import TrajectoryNodeConfig, run
from services.rc_trajectory.streamer import StreamerConfig, TrajectoryStreamer, default_via_points
from services.rc_trajectory.viapoints import load_via_points
from tests.helpers import feedback as drive_feedback
from tests.helpers import free_port

KEYS = RigKeys("bench")
WAIT_S = 5.0
STREAMER = StreamerConfig(
    via_points_m=default_via_points(20), knot_span_s=0.01, ts_s=5e-4, rc_start_cycle=1, initial_position_m=0.0
)


def feedback(seq: int, position_m: float, state: DriveState = DriveState.OPERATION_ENABLED) -> DriveFeedback:
    error_code = int(ErrorCode.POSITION_LAG) if state == DriveState.ERROR else 0
    return drive_feedback(seq, round(position_m * 1e6), state, error_code=error_code)


class Peer:
    """Fake emulator: publishes drive A feedback, collects the node's frames."""

    def __init__(self, bus: InprocBus) -> None:
        self.feedback = bus.publisher(KEYS.feedback(Axis.A), StreamClass.CONTROL)
        self.frames = bus.inbox([KEYS.setpoint(Axis.A), KEYS.knot(Axis.A), KEYS.cycle(Axis.A)])
        self.health = bus.inbox([KEYS.all_health()])

    def until_setpoint(self, sample: int) -> list[Frame]:
        """Frames up to and including ``Setpoint(sample)``."""
        out: list[Frame] = []
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            message = self.frames.recv(0.5)
            if message is None:
                continue
            out.extend(expand(message.payload))
            if any(isinstance(f, Setpoint) and f.sample == sample for f in out):
                return out
        raise AssertionError(f"no Setpoint({sample}) within the bound")

    def wait_health(self, predicate: object) -> HealthFrame:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            message = self.health.recv(0.1)
            if message is not None:
                frame = HealthFrame.decode(message.payload)
                if frame.service == "trajectory" and predicate(frame):  # type: ignore[operator]
                    return frame
        raise AssertionError("no matching health frame")


@pytest.fixture
def network() -> Iterator[InprocNetwork]:
    yield InprocNetwork()


def start(config: TrajectoryNodeConfig, network: InprocNetwork) -> tuple[threading.Thread, StopFlag]:
    stop = StopFlag()
    thread = threading.Thread(
        target=run,
        args=(config,),
        kwargs={
            "bus": InprocBus("bench", network),
            "stop": stop,
            "install_signals": False,
            "health_period_s": 0.05,
        },
        daemon=True,
    )
    thread.start()
    return thread, stop


def handshake(peer: Peer, seq: int, position_m: float) -> list[Frame]:
    """Repeat feedback ``seq`` until the node answers (it subscribes just after going alive)."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        peer.feedback.put(feedback(seq, position_m).encode())
        message = peer.frames.recv(0.02)
        if message is not None:
            frames = expand(message.payload)
            if any(isinstance(f, Setpoint) and f.sample == seq + 1 for f in frames):
                return frames
            return [*frames, *peer.until_setpoint(seq + 1)]
    raise AssertionError("the node never answered")


def expand(payload: bytes) -> list[Frame]:
    """The frames of one message: a frame, or the set-points of a FrameBatch."""
    frame = decode_any(payload)
    return [decode_any(f) for f in frame.frames] if isinstance(frame, FrameBatch) else [frame]


def drive(peer: Peer, reference: TrajectoryStreamer, first: int, last: int, sp: float) -> tuple[list, list]:
    """Feedback first..last-1 with the position = the previous set-point (a one-sample-lag plant)."""
    got: list[Frame] = []
    want: list[Frame] = []
    for k in range(first, last):
        measured = round(sp * 1e6) * 1e-6
        peer.feedback.put(feedback(k, sp).encode())
        want.extend(reference.step(measured, k))
        frames = peer.until_setpoint(k + 1)
        got.extend(frames)
        sp = frames[-1].position_m
    return got, want


def test_node_streams_the_step_objects_frames(network: InprocNetwork, tmp_path: Path) -> None:
    state_file = tmp_path / "state.json"
    config = TrajectoryNodeConfig(node=NodeOptions(), streamer=STREAMER, state_file=state_file)
    thread, stop = start(config, network)
    peer = Peer(InprocBus("bench", network))
    reference = TrajectoryStreamer(STREAMER)
    try:
        frames = handshake(peer, 0, 0.0)
        assert frames == reference.step(0.0, 0)
        got, want = drive(peer, reference, 1, 900, frames[-1].position_m)
        assert got == want
        assert any(isinstance(f, CycleFrame) for f in got) and sum(isinstance(f, KnotFrame) for f in got) > 20
        health = peer.wait_health(lambda h: h.counters["cycles"] >= 1 and h.counters["frames_in"] >= 900)
        assert health.status == "running" and health.counters["knots"] == sum(
            isinstance(f, KnotFrame) for f in got
        )
        assert state_file.is_file()
    finally:
        stop.set("test")
        thread.join(WAIT_S)
    assert not thread.is_alive()
    saved = json.loads(state_file.read_text())
    assert saved["next_seq"] == 900

    # A restarted node resumes from the saved state exactly where the reference is.
    thread, stop = start(config, network)
    try:
        last_sp = got[-1].position_m
        peer.feedback.put(feedback(900, last_sp).encode())
        want = reference.step(round(last_sp * 1e6) * 1e-6, 900)
        deadline = time.monotonic() + WAIT_S
        while True:  # the first feedback may be sent before the new node subscribed: resend it
            message = peer.frames.recv(0.05)
            if message is not None:
                break
            assert time.monotonic() < deadline
            peer.feedback.put(feedback(900, last_sp).encode())
        resumed = [decode_any(message.payload)]
        if not (isinstance(resumed[0], Setpoint) and resumed[0].sample == 901):
            resumed += peer.until_setpoint(901)
        assert resumed == want
        first = resumed[-1]
        got, want = drive(peer, reference, 901, 1300, first.position_m)
        assert got == want
        assert not np.array_equal(reference.control_points, reference.ideal_control_points)  # RC learned
    finally:
        stop.set("test")
        thread.join(WAIT_S)
    assert not thread.is_alive()


def test_a_faulted_drive_makes_the_service_unstable(network: InprocNetwork) -> None:
    thread, stop = start(TrajectoryNodeConfig(node=NodeOptions(), streamer=STREAMER), network)
    peer = Peer(InprocBus("bench", network))
    try:
        sp = handshake(peer, 0, 0.0)[-1].position_m
        for k in range(1, 5):
            peer.feedback.put(feedback(k, sp).encode())
            sp = peer.until_setpoint(k + 1)[-1].position_m
        peer.feedback.put(feedback(5, sp, DriveState.ERROR).encode())
        peer.until_setpoint(6)
        health = peer.wait_health(lambda h: h.status == "unstable")
        assert health.counters["drive_faults"] == 1
        for k in range(6, 440):  # the fault latches: the drive stays in ERROR
            peer.feedback.put(feedback(k, sp, DriveState.ERROR).encode())
            frames = peer.until_setpoint(k + 1)
            cycles = [f for f in frames if isinstance(f, CycleFrame)]
            if cycles:
                assert not cycles[0].stable and "drive fault" in cycles[0].reason
                break
        else:
            raise AssertionError("no cycle frame")
    finally:
        stop.set("test")
        thread.join(WAIT_S)
    assert not thread.is_alive()


def test_a_fault_latched_before_the_drive_operated_is_not_divergence(network: InprocNetwork) -> None:
    thread, stop = start(TrajectoryNodeConfig(node=NodeOptions(), streamer=STREAMER), network)
    peer = Peer(InprocBus("bench", network))
    try:
        deadline = time.monotonic() + WAIT_S
        while (first := peer.frames.recv(0.02)) is None:  # start-up: the drive still holds an old fault
            peer.feedback.put(feedback(0, 0.0, DriveState.ERROR).encode())
            assert time.monotonic() < deadline
        if 1 not in {f.sample for f in expand(first.payload)}:
            peer.until_setpoint(1)
        for k in range(1, 4):
            peer.feedback.put(feedback(k, 0.0, DriveState.ERROR).encode())
            peer.until_setpoint(k + 1)
        health = peer.wait_health(lambda h: h.counters["frames_in"] >= 4)
        assert health.status == "running" and health.counters["drive_faults"] == 0
    finally:
        stop.set("test")
        thread.join(WAIT_S)
    assert not thread.is_alive()


def test_with_lookahead_the_node_reads_record_batches_and_answers_with_setpoint_batches(
    network: InprocNetwork,
) -> None:
    # 300 samples: three 100-row feedback batches (knots of 40 samples allow up to 560)
    streamer = dataclasses.replace(STREAMER, knot_span_s=0.02, lookahead_samples=300)
    config = TrajectoryNodeConfig(node=NodeOptions(), streamer=streamer)
    assert config.uses_record_input and config.to_dict()["feedback_input"] == "record"
    thread, stop = start(config, network)
    bus = InprocBus("bench", network)
    source = publisher_for(bus, KEYS.feedback(Axis.A))  # what the emulator declares
    setpoint_in = bus.inbox([KEYS.setpoint(Axis.A)])
    reference = TrajectoryStreamer(streamer)
    try:
        deadline = time.monotonic() + WAIT_S
        while "trajectory" not in bus.alive_services():
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(0.05)  # its inbox is declared right after it goes alive
        want: dict[int, Setpoint] = {}
        for k in range(600):
            source.put(feedback(k, 0.01).encode())
            want.update({f.sample: f for f in reference.step(0.01, k) if isinstance(f, Setpoint)})
        source.flush()
        got: dict[int, Setpoint] = {}
        batches = 0
        while len(got) < len(want):
            message = setpoint_in.recv(WAIT_S)
            assert message is not None, (len(got), len(want))
            batches += 1
            got.update({f.sample: f for f in decode_frames(Setpoint, message.payload)})
        assert got == want and max(got) == 599 + 1 + 300
        # a batch of set-points per record batch of feedback (an age flush may split one)
        assert batches <= 2 * (600 // record_batch_rows(KeyKind.FEEDBACK, streamer.ts_s)) + 1
    finally:
        stop.set("test")
        thread.join(WAIT_S)
    assert not thread.is_alive()


def test_record_batches_with_a_fault_a_frame_batch_and_a_bad_payload_match_single_steps(
    network: InprocNetwork,
) -> None:
    """The batch path and the row-by-row one give the set-points of one step per feedback: a fault and
    its recovery inside a batch (row by row), a FrameBatch of feedback on the record key (row by row), a
    payload that is neither (refused, counted, nothing lost)."""
    # 300 samples: three 100-row feedback batches (knots of 40 samples allow up to 560)
    streamer = dataclasses.replace(STREAMER, knot_span_s=0.02, lookahead_samples=300)
    config = TrajectoryNodeConfig(node=NodeOptions(), streamer=streamer)
    thread, stop = start(config, network)
    bus = InprocBus("bench", network)
    source = publisher_for(bus, KEYS.feedback(Axis.A))
    record_key = KEYS.record(KEYS.feedback(Axis.A))
    raw = bus.publisher(record_key, StreamClass.RECORD)
    setpoint_in = bus.inbox([KEYS.setpoint(Axis.A)])
    reference = TrajectoryStreamer(streamer)
    gate = DriveFaultGate(reference)
    want: dict[int, Setpoint] = {}

    def expect(frame: DriveFeedback) -> None:
        gate.observe(frame.state, frame.error_code, frame.seq)
        setpoints = reference.step(frame.position_counts * 1e-6, frame.seq)
        want.update({f.sample: f for f in setpoints if isinstance(f, Setpoint)})

    try:
        deadline = time.monotonic() + WAIT_S
        while "trajectory" not in bus.alive_services():
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(0.05)
        for k in range(400):
            state = DriveState.ERROR if 130 <= k < 140 else DriveState.OPERATION_ENABLED
            frame = feedback(k, 0.01 + 1e-5 * k, state)
            source.put(frame.encode())
            expect(frame)
        source.flush()
        raw.put(b"\x92\x01\x7f not a record")
        batch = [feedback(k, 0.01) for k in range(400, 430)]
        raw.put(FrameBatch(tuple(f.encode() for f in batch)).encode())
        for frame in batch:
            expect(frame)
        got: dict[int, Setpoint] = {}
        while len(got) < len(want):
            message = setpoint_in.recv(WAIT_S)
            assert message is not None, (len(got), len(want))
            got.update({f.sample: f for f in decode_frames(Setpoint, message.payload)})
        assert got == want
        health = Peer(bus).wait_health(lambda h: h.counters["frames_in"] >= 430)
        assert health.counters["drive_faults"] == 1 and health.counters["rejected_frames"] == 1
    finally:
        stop.set("test")
        thread.join(WAIT_S)
    assert not thread.is_alive()


@pytest.mark.parametrize(
    ("ts_s", "lookahead_s", "record_input"),
    [
        (0.0005, 0.15, True),  # 300 samples ahead of 100-row batches
        (0.00025, 0.1, True),  # 400 samples ahead of 100-row batches (25 ms)
        (0.001, 0.15, True),  # 50-row batches (50 ms), 150 samples ahead
        (0.002, 0.1, False),  # 50 samples: under RECORD_INPUT_MIN_LOOKAHEAD, answered per frame
        (0.0005, 0.1, False),  # 200 samples: only two 100-row batches
    ],
)
def test_record_input_needs_a_lookahead_of_several_feedback_batches(
    ts_s: float, lookahead_s: float, record_input: bool
) -> None:
    streamer = StreamerConfig(via_points_m=default_via_points(), ts_s=ts_s, knot_span_s=0.1)
    streamer = dataclasses.replace(streamer, lookahead_samples=round(lookahead_s / ts_s))
    config = TrajectoryNodeConfig(streamer=streamer)
    batch = record_batch_rows(KeyKind.FEEDBACK, ts_s)
    assert batch == min(100, math.ceil(0.05 / ts_s))
    assert config.uses_record_input is record_input
    if record_input:
        assert streamer.lookahead_samples >= 3 * batch


def test_via_point_files(tmp_path: Path) -> None:
    csv = tmp_path / "via.csv"
    csv.write_text("position_m\n0.01\n0.05\n0.09\n0.05\n")
    assert load_via_points(csv) == (0.01, 0.05, 0.09, 0.05)
    row = tmp_path / "row.csv"
    row.write_text("0.01, 0.02, 0.03\n")
    assert load_via_points(row) == (0.01, 0.02, 0.03)
    toml = tmp_path / "via.toml"
    toml.write_text("[trajectory]\nvia_points_m = [0.02, 0.04, 0.06]\n")
    assert load_via_points(toml) == (0.02, 0.04, 0.06)
    bad = tmp_path / "bad.csv"
    bad.write_text("0.01\nabc\n")
    with pytest.raises(ValueError, match="line 2"):
        load_via_points(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_via_points(tmp_path / "none.csv")


def rc_hil(*args: str) -> Result:
    """``rc-hil trajectory ARGS`` in-process (the console command itself is tested in test_package)."""
    return CliRunner().invoke(build_app(), ["trajectory", *args])


def test_check_config_prints_the_effective_configuration(tmp_path: Path) -> None:
    via = tmp_path / "via.toml"
    via.write_text("via_points_m = [0.02, 0.04, 0.08, 0.06, 0.03, 0.05, 0.07, 0.01]\n")
    response = tmp_path / "g.csv"
    omega = np.linspace(0.0, 200.0, 50)
    g = 1.0 / (1.0 + 1j * omega / 63.0)
    np.savetxt(
        response,
        np.column_stack([omega, g.real, g.imag]),
        delimiter=",",
        header="omega_rad_s,re,im",
        comments="",
    )
    result = rc_hil(
        "--via-points", str(via), "--degree", "5", "--r", "3", "--knot-span", "0.25",
        "--frequency-response", str(response), "--check-config",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    config = json.loads(result.stdout)
    assert config["streamer"]["via_points_m"] == [0.02, 0.04, 0.08, 0.06, 0.03, 0.05, 0.07, 0.01]
    assert config["streamer"]["samples_per_knot"] == 500
    assert config["eq9_prediction"]["stable"] is True
    assert config["eq9_prediction"]["omega0_rad_s"] == pytest.approx(2 * np.pi / 0.25)


def test_bad_options_are_rejected_naming_the_parameter() -> None:
    result = rc_hil("--degree", "4", "--check-config")
    assert result.exit_code != 0 and "degree" in result.output
    result = rc_hil("--fir-half-length", "30", "--check-config")
    assert result.exit_code != 0 and "r + m" in result.output
    result = rc_hil("--rc-start", "2", "--r", "3", "--check-config")  # the launcher's spellings
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["streamer"]["rc_start_cycle"] == 2
    assert "--rc-start-cycle" in rc_hil("--help").stdout


@pytest.mark.multiprocess
def test_node_as_a_process_over_zenoh_streams_and_exits_on_sigterm() -> None:
    from protocols import router as zenoh_router
    from protocols.session import resolve_settings
    from protocols.zenoh_bus import ZenohBus

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh_router.open_router(zenoh_router.RouterSettings.from_cli([endpoint]))
    proc = None
    bus = None
    try:
        options = ["--zenoh-mode", "client", "--connect", endpoint, "--knot-span", "0.01"]
        options += ["--rc-start-cycle", "1", "--initial-position", "0", "--lookahead-samples", "0"]
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "trajectory", *options],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        bus = ZenohBus.open(resolve_settings(connect=[endpoint], mode="client", env={}))
        frames = bus.inbox([KEYS.setpoint(Axis.A), KEYS.knot(Axis.A), KEYS.cycle(Axis.A)])
        publisher = bus.publisher(KEYS.feedback(Axis.A), StreamClass.CONTROL)
        deadline = time.monotonic() + 30.0
        while "trajectory" not in bus.alive_services(timeout_s=1.0):
            assert time.monotonic() < deadline and proc.poll() is None, "the service never went alive"
        reference = TrajectoryStreamer(
            StreamerConfig(via_points_m=default_via_points(20), knot_span_s=0.01, rc_start_cycle=1)
        )
        want = reference.step(0.0, 0)
        got: list[Frame] = []
        while not got:  # it subscribes just after going alive: repeat sample 0 until answered
            publisher.put(feedback(0, 0.0).encode())
            message = frames.recv(0.05)
            if message is not None:
                got.extend(expand(message.payload))
            assert time.monotonic() < deadline, "the service never answered"
        while not (isinstance(got[-1], Setpoint) and got[-1].sample == 1):
            message = frames.recv(WAIT_S)
            assert message is not None
            got.extend(expand(message.payload))
        for k in range(1, 120):
            sp = got[-1].position_m
            publisher.put(feedback(k, sp).encode())
            want.extend(reference.step(round(sp * 1e6) * 1e-6, k))
            while True:
                message = frames.recv(WAIT_S)
                assert message is not None, f"no answer to feedback {k}"
                got.extend(expand(message.payload))
                if isinstance(got[-1], Setpoint) and got[-1].sample == k + 1:
                    break
        # Set-points and monitor frames travel on different keys and priorities: compare per kind.
        want_knots = [f for f in want if isinstance(f, KnotFrame)]
        while sum(isinstance(f, KnotFrame) for f in got) < len(want_knots):
            message = frames.recv(WAIT_S)
            assert message is not None, "knot frames missing"
            got.extend(expand(message.payload))
        assert [f for f in got if isinstance(f, Setpoint)] == [f for f in want if isinstance(f, Setpoint)]
        assert [f for f in got if isinstance(f, KnotFrame)] == want_knots and len(want_knots) == 4
        signalled = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=5.0)
        assert proc.returncode == 0, stderr
        assert time.monotonic() - signalled < 2.0
    finally:
        if proc is not None:
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=5.0)
        if bus is not None:
            bus.close()
        router.close()
