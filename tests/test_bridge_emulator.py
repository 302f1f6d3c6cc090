"""The emulator's LinUDP face, alone and end to end: emulator (LinUDP) <- bridge -> Zenoh <- controller."""

from __future__ import annotations

import faulthandler
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from plant_emulator.config import DriveConfig, EmulatorConfig
from plant_emulator.emulator import PlantEmulator
from plant_emulator.linudp_face import (
    AxisFace,
    LinUdpFace,
    LinUdpFaceConfig,
    PositionStreamDemand,
    run_realtime,
)
from protocols import (
    Axis,
    ControlWord,
    DriveCommand,
    DriveFeedback,
    DriveState,
    EncoderScale,
    HealthFrame,
    HealthStatus,
    StatusWord,
)
from protocols.bus import StreamClass
from protocols.linudp import (
    FEEDBACK_RESPONSE,
    PositionScale,
    Request,
    Response,
    current_command,
    position_stream,
)
from protocols.node import NodeOptions, StopFlag
from protocols.router import RouterSettings, open_router
from protocols.zenoh_bus import ZenohBus
from services.bridge.core import BridgeConfig
from services.bridge.endpoint import DriveControl, LinUdpEndpointConfig, LinUdpLinkConfig
from services.bridge.node import BridgeNodeConfig, run
from services.drive.sequencer import DriveSequencer

RUN_LINMOT = int(
    ControlWord.SWITCH_ON
    | ControlWord.VOLTAGE_ENABLE
    | ControlWord.QUICK_STOP_N
    | ControlWord.ENABLE_OPERATION
    | ControlWord.ABORT_N
)


def enabled_feedback(seq: int = 7) -> DriveFeedback:
    return DriveFeedback(
        seq=seq,
        timestamp_ns=0,
        status_word=int(StatusWord.OPERATION_ENABLED | StatusWord.SWITCH_ON_ACTIVE),
        state=int(DriveState.OPERATION_ENABLED),
        warn_word=0,
        error_code=0,
        position_counts=-250,
        current_ma=40_000,  # beyond i16: the reply saturates it
        demand_current_ma=123,
    )


# --- the face alone -------------------------------------------------------------------------------


def test_face_ignores_a_motion_command_whose_count_does_not_change() -> None:
    face = AxisFace(PositionScale(EncoderScale(1e-6)))
    fb = enabled_feedback()
    sent = [
        current_command(1, 100),
        current_command(1, 500),  # same count: a repeat, must be ignored
        current_command(2, 500),
    ]
    currents = []
    for motion in sent:
        reply, command = face.handle(Request(FEEDBACK_RESPONSE, RUN_LINMOT, motion).encode(), fb)
        assert reply is not None and command is not None
        assert command.seq == fb.seq and command.demand_position_counts is None
        currents.append(command.demand_current_ma)
    assert currents == [100, 100, 500]
    assert face.counters["repeats"] == 1 and face.counters["new_commands"] == 2


def test_face_reply_carries_the_feedback() -> None:
    face = AxisFace(PositionScale(EncoderScale(1e-6)))
    request = Request(FEEDBACK_RESPONSE, RUN_LINMOT, position_stream(3, 20_000))
    reply, command = face.handle(request.encode(), enabled_feedback())
    response = Response.decode(reply, expect=request)
    assert response.main_state is DriveState.OPERATION_ENABLED and response.echoed_count == 3
    assert response.actual_position_0p1um == -2500  # -250 counts x 1 um
    assert response.demand_position_0p1um == 20_000
    assert response.current_ma == 2**15 - 1
    assert response.monitoring == (123, 0, 0, 0)
    assert command.demand_position_counts == 2000


def test_face_gives_no_reply_to_malformed_requests() -> None:
    face = AxisFace(PositionScale(EncoderScale(1e-6)))
    good = Request(FEEDBACK_RESPONSE, RUN_LINMOT).encode()
    for bad in (good[:5], b"\x03" + good[1:], good + b"\x00"):  # short; mask announces an MC; odd length
        assert face.handle(bad, enabled_feedback()) == (None, None)
    assert face.counters["malformed"] == 3
    assert face.handle(good, None) == (None, None)  # no feedback yet: the drive is still booting
    assert face.counters["not_ready"] == 1


def test_face_answers_only_its_master_port() -> None:
    master = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    master.bind(("127.0.0.1", 0))
    other.bind(("127.0.0.1", 0))
    for sock in (master, other):
        sock.settimeout(0.3)
    face = LinUdpFace(LinUdpFaceConfig(ports={Axis.A: 0}, master_port=master.getsockname()[1]))
    try:
        face.open()
        face.update({Axis.A: enabled_feedback()})
        request = Request(FEEDBACK_RESPONSE, RUN_LINMOT).encode()
        other.sendto(request, face.address(Axis.A))
        with pytest.raises(TimeoutError):
            other.recvfrom(2048)
        master.sendto(request, face.address(Axis.A))
        reply, _ = master.recvfrom(2048)
        assert Response.decode(reply).status_word & 1
        assert face.counters()["foreign"] == 1
        assert [c.seq for c in face.take_commands(Axis.A)] == [7]
    finally:
        face.close()
        master.close()
        other.close()


def test_position_stream_law_against_closed_form_gains() -> None:
    law = PositionStreamDemand(15_000.0, 250.0, 17.0, 1e-6, 0.0005)
    command = DriveCommand(seq=0, control_word=0, demand_current_ma=0, demand_position_counts=1000)
    # First sample: no velocity yet. 15 000 N/m x 1e-3 m / 17 N/A = 0.882 A.
    assert law.demand_current_ma(command, 0) == round(15.0 / 17.0 * 1e3)
    # 10 counts in 0.5 ms = 0.02 m/s: damping 5 N; stiffness 15 000 x 0.99e-3 = 14.85 N.
    assert law.demand_current_ma(command, 10) == round((14.85 - 5.0) / 17.0 * 1e3)


# --- end to end over loopback ---------------------------------------------------------------------

PERIOD_S = 0.002
TARGET_COUNTS = 5000


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Rig:
    mode: DriveControl
    router: str
    face: LinUdpFace
    emulator_stop: threading.Event
    bridge_stop: StopFlag  # lost_after_samples=100 (0.2 s): this shared 2-core box stalls threads for ~50 ms
    threads: list[threading.Thread]


@pytest.fixture
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    mode: DriveControl = request.param
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = open_router(RouterSettings((endpoint,)))
    # Drive watchdog 0.2 s: this shared 2-core box stalls threads for tens of ms now and then.
    config = EmulatorConfig(period_ns=round(PERIOD_S * 1e9), drive_a=DriveConfig(watchdog_samples=100))
    laws = {Axis.A: PositionStreamDemand(period_s=PERIOD_S)} if mode is DriveControl.POSITION_STREAM else None
    emulator = PlantEmulator(config, laws)
    face = LinUdpFace(LinUdpFaceConfig(ports={Axis.A: 0}))
    face.open()
    emulator_stop = threading.Event()
    bridge_stop = StopFlag()
    host, port = face.address(Axis.A)
    bridge_config = BridgeNodeConfig(
        endpoint=LinUdpEndpointConfig(
            LinUdpLinkConfig(
                host, drive_port=port, master_host="127.0.0.1", master_port=0, timeout_s=PERIOD_S
            ),
            mode=mode,
        ),
        node=NodeOptions(connect=(endpoint,), listen=("tcp/127.0.0.1:0",), zenoh_mode="peer"),
        bridge=BridgeConfig(mode=mode, command_timeout_samples=2000, lost_after_samples=100),
        period_s=PERIOD_S,
    )
    threads = [
        threading.Thread(target=run_realtime, args=(emulator, face, emulator_stop), daemon=True),
        threading.Thread(
            target=run,
            args=(bridge_config,),
            kwargs={"stop": bridge_stop, "install_signals": False, "health_period_s": 0.1},
            daemon=True,
        ),
    ]
    for thread in threads:
        thread.start()
    try:
        yield Rig(mode, endpoint, face, emulator_stop, bridge_stop, threads)
    finally:
        emulator_stop.set()
        bridge_stop.set()
        for thread in threads:
            thread.join(timeout=5)
        if any(t.is_alive() for t in threads):
            faulthandler.dump_traceback(all_threads=True)  # which thread hung, for the report
        face.close()
        router.close()
    assert not any(thread.is_alive() for thread in threads)


def close_the_loop(rig: Rig, mode: DriveControl) -> tuple[list[int], ZenohBus]:
    """A minimal controller on Zenoh: enable the drive, then drive axis A to TARGET_COUNTS."""
    bus = ZenohBus.open(NodeOptions(connect=(rig.router,)).session_settings(env={}))
    keys = bus.keys
    inbox = bus.inbox([keys.feedback(Axis.A)])
    command_out = bus.publisher(keys.command(Axis.A), StreamClass.CONTROL)
    sequencer = DriveSequencer()
    # PD at ~20 Hz on the 1 kg axis: 15 000 N/m and 250 N s/m through 17 N/A, in counts and samples.
    kp_ma, kd_ma = 15_000 * 1e-6 / 17 * 1e3, 250 * 1e-6 / PERIOD_S / 17 * 1e3
    positions: list[int] = []
    previous = None
    deadline = time.monotonic() + 20.0
    settle_until = None
    acknowledged = 0
    was_enabled = False
    while time.monotonic() < deadline:
        message = inbox.recv(0.5)
        if message is None:
            continue
        fb = DriveFeedback.decode(message.payload)
        positions.append(fb.position_counts)
        if fb.state == DriveState.ERROR and acknowledged < 3:
            sequencer.acknowledge_fault()  # a stall of the loaded test box may trip a watchdog
            acknowledged += 1
        word = sequencer.control_word(fb.state)
        enabled = fb.state == DriveState.OPERATION_ENABLED
        velocity = 0 if previous is None else fb.position_counts - previous
        previous = fb.position_counts
        if mode is DriveControl.CURRENT:
            current = round(kp_ma * (TARGET_COUNTS - fb.position_counts) - kd_ma * velocity) if enabled else 0
            current = min(max(current, -8000), 8000)  # the drive's peak current
            command = DriveCommand(seq=fb.seq, control_word=word, demand_current_ma=current)
        else:
            command = DriveCommand(fb.seq, word, 0, TARGET_COUNTS if enabled else fb.position_counts)
        command_out.put(command.encode())
        if enabled and not was_enabled:
            settle_until = time.monotonic() + 1.5  # (re)enabled: give it 1.5 s to settle
        was_enabled = enabled
        if settle_until is not None and time.monotonic() > settle_until:
            break
    inbox.close()
    return positions, bus


def wait_health(bus: ZenohBus, predicate, timeout_s: float = 5.0) -> HealthFrame:
    inbox = bus.inbox([bus.keys.health("bridge-a")])
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            message = inbox.recv(0.2)
            if message is not None:
                frame = HealthFrame.decode(message.payload)
                if predicate(frame):
                    return frame
        raise AssertionError("no matching health frame from bridge-a")
    finally:
        inbox.close()


@pytest.mark.parametrize("rig", [DriveControl.CURRENT, DriveControl.POSITION_STREAM], indirect=True)
def test_closed_loop_through_bridge_then_drive_stops_answering(rig: Rig) -> None:
    positions, bus = close_the_loop(rig, rig.mode)
    try:
        assert len(positions) > 200
        final = sorted(abs(p - TARGET_COUNTS) for p in positions[-50:])
        assert final[40] < 300, final  # 80 % of the last 50 samples within 0.3 mm of the target
        face_counters = rig.face.counters()
        assert face_counters["new_commands_a"] > 50
        running = HealthStatus.RUNNING
        health = wait_health(bus, lambda h: h.counters["frames_out"] > 200 and h.status == running)
        # The achieved cycle is measured and reported: close to the requested 2 ms on loopback.
        assert health.figures["requested_period_us"] == pytest.approx(2000.0)
        assert 1500.0 < health.figures["period_mean_us"] < 4000.0
        assert health.figures["round_trip_p50_us"] > 0
        # The drive stops answering: the bridge latches the loss and reports it on its health key.
        rig.emulator_stop.set()
        rig.face.close()
        lost = wait_health(bus, lambda h: h.status == HealthStatus.FAULTED and h.counters["drive_lost"] >= 1)
        assert lost.counters["drive_lost"] >= 1 and lost.counters["drive_timeouts"] >= 100
    finally:
        bus.close()
