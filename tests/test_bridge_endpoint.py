"""LinUDP link and endpoint over loopback against a scripted drive socket (random free ports)."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from protocols import Axis, ControlWord, DriveFeedback, DriveState, HealthFrame, HealthStatus, StatusWord
from protocols.bus import InprocBus, InprocNetwork
from protocols.linudp import CURRENT_COMMAND_ID, FEEDBACK_RESPONSE, POSITION_STREAM_ID, Request, Response
from protocols.node import StopFlag
from services.bridge.endpoint import (
    DriveControl,
    DriveDemand,
    LinUdpEndpoint,
    LinUdpEndpointConfig,
    LinUdpLink,
    LinUdpLinkConfig,
)
from services.bridge.node import BridgeNodeConfig, run

Handler = Callable[[Request, tuple[str, int], socket.socket], None]


def feedback_reply(
    request: Request, status_word: int, state_var: int, position: int = 0, current: int = 0
) -> bytes:
    return Response(
        request.request_mask,
        request.response_mask,
        status_word=status_word,
        state_var=state_var,
        actual_position_0p1um=position,
        demand_position_0p1um=position,
        current_ma=current,
        warn_word=0,
        error_code=0,
        monitoring=(0, 0, 0, 0),
    ).encode()


class ScriptedDrive:
    """A UDP socket on a free loopback port that answers each request with ``handler``."""

    def __init__(self, handler: Handler) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.handler = handler
        self.requests: list[Request] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            request = Request.decode(data)
            self.requests.append(request)
            self.handler(request, addr, self.sock)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


@pytest.fixture
def drives() -> Iterator[Callable[[Handler], ScriptedDrive]]:
    made: list[ScriptedDrive] = []

    def make(handler: Handler) -> ScriptedDrive:
        made.append(ScriptedDrive(handler))
        return made[-1]

    yield make
    for drive in made:
        drive.close()


def link_to(port: int, timeout_s: float = 0.5) -> LinUdpLink:
    return LinUdpLink(
        LinUdpLinkConfig(
            "127.0.0.1", drive_port=port, master_host="127.0.0.1", master_port=0, timeout_s=timeout_s
        )
    )


ENABLED = int(StatusWord.OPERATION_ENABLED | StatusWord.SWITCH_ON_ACTIVE | StatusWord.VOLTAGE_ENABLED)


def test_round_trip_and_timing_figures(drives) -> None:
    drive = drives(lambda r, a, s: s.sendto(feedback_reply(r, ENABLED, 0x0800, 1234, -5), a))
    with link_to(drive.port) as link:
        for _ in range(5):
            response = link.exchange(Request(FEEDBACK_RESPONSE, control_word=0x3F))
            assert response is not None
            assert response.actual_position_0p1um == 1234 and response.current_ma == -5
        counters = link.counters()
        figures = link.timer.figures()
    assert counters["requests"] == 5 and counters["replies"] == 5 and counters["timeouts"] == 0
    assert 0 < figures["round_trip_p50_us"] <= figures["round_trip_max_us"] < 500_000
    assert figures["period_mean_us"] > 0


def test_silent_drive_times_out_within_the_cycle(drives) -> None:
    drive = drives(lambda r, a, s: None)
    with link_to(drive.port, timeout_s=0.02) as link:
        t0 = time.monotonic()
        assert link.exchange(Request(FEEDBACK_RESPONSE, control_word=0)) is None
        elapsed = time.monotonic() - t0
        assert link.counters()["timeouts"] == 1
    assert 0.02 <= elapsed < 0.5


def test_reply_from_wrong_port_is_ignored(drives) -> None:
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(("127.0.0.1", 0))

    def handler(request: Request, addr: tuple[str, int], sock: socket.socket) -> None:
        intruder.sendto(feedback_reply(request, ENABLED, 0x0800, position=666), addr)
        time.sleep(0.01)
        sock.sendto(feedback_reply(request, ENABLED, 0x0800, position=42), addr)

    try:
        drive = drives(handler)
        with link_to(drive.port) as link:
            response = link.exchange(Request(FEEDBACK_RESPONSE, control_word=0x3F))
            assert response is not None and response.actual_position_0p1um == 42
            assert link.counters()["foreign"] == 1
    finally:
        intruder.close()


def test_malformed_replies_are_counted_and_skipped(drives) -> None:
    def handler(request: Request, addr: tuple[str, int], sock: socket.socket) -> None:
        sock.sendto(b"\x01\x00\x00", addr)  # short
        wrong_mask = Response(request.request_mask, FEEDBACK_RESPONSE & ~1, **_all_but_status()).encode()
        sock.sendto(wrong_mask, addr)  # does not echo the request's response definition
        sock.sendto(feedback_reply(request, ENABLED, 0x0800, position=7), addr)

    drive = drives(handler)
    with link_to(drive.port) as link:
        response = link.exchange(Request(FEEDBACK_RESPONSE, control_word=0x3F))
        assert response is not None and response.actual_position_0p1um == 7
        assert link.counters()["malformed"] == 2
        assert "echoes masks" in link.last_error


def _all_but_status() -> dict:
    return {
        "state_var": 0,
        "actual_position_0p1um": 0,
        "demand_position_0p1um": 0,
        "current_ma": 0,
        "warn_word": 0,
        "error_code": 0,
        "monitoring": (0, 0, 0, 0),
    }


def test_late_reply_is_not_taken_for_the_next_cycle(drives) -> None:
    calls = []

    def handler(request: Request, addr: tuple[str, int], sock: socket.socket) -> None:
        calls.append(request)
        if len(calls) == 1:
            time.sleep(0.1)  # misses the 30 ms cycle
            sock.sendto(feedback_reply(request, ENABLED, 0x0800, position=1), addr)
        else:
            sock.sendto(feedback_reply(request, ENABLED, 0x0800, position=2), addr)

    drive = drives(handler)
    with link_to(drive.port, timeout_s=0.03) as link:
        assert link.exchange(Request(FEEDBACK_RESPONSE, control_word=0x3F)) is None
        time.sleep(0.15)  # the late reply is now queued on the master socket
        response = link.exchange(Request(FEEDBACK_RESPONSE, control_word=0x3F))
        assert response is not None and response.actual_position_0p1um == 2
        assert link.counters()["stale"] == 1


def test_port_validation() -> None:
    with pytest.raises(ValueError, match="drive_port"):
        LinUdpLinkConfig("127.0.0.1", drive_port=0)
    with pytest.raises(ValueError, match="timeout_s"):
        LinUdpLinkConfig("127.0.0.1", timeout_s=0)


# --- endpoint: command count and mode ------------------------------------------------------------


def echoing_drive(request: Request, addr: tuple[str, int], sock: socket.socket) -> None:
    """Operation enabled; echoes the received motion-command count in the state var like a LinMot."""
    count = request.motion_command.header.count if request.motion_command else 0
    sock.sendto(feedback_reply(request, ENABLED, 0x0800 | count, position=12_345, current=250), addr)


def endpoint(port: int, mode: DriveControl) -> LinUdpEndpoint:
    link = LinUdpLinkConfig(
        "127.0.0.1", drive_port=port, master_host="127.0.0.1", master_port=0, timeout_s=0.5
    )
    return LinUdpEndpoint(LinUdpEndpointConfig(link=link, mode=mode, metres_per_count=1e-6))


RUN = int(
    ControlWord.SWITCH_ON
    | ControlWord.VOLTAGE_ENABLE
    | ControlWord.QUICK_STOP_N
    | ControlWord.ENABLE_OPERATION
)


def test_current_mode_count_changes_only_for_new_demands(drives) -> None:
    drive = drives(echoing_drive)
    ep = endpoint(drive.port, DriveControl.CURRENT)
    ep.open()
    try:
        first = ep.exchange(DriveDemand(RUN, demand_current_ma=100))  # drive not yet known enabled
        assert first is not None
        assert first.state == DriveState.OPERATION_ENABLED
        assert first.status_word & StatusWord.OPERATION_ENABLED
        assert first.position_counts == 1234  # 12 345 x 0.1 um = 1234.5 um -> 1234 (half to even)
        assert first.current_ma == 250
        ep.exchange(DriveDemand(RUN, demand_current_ma=100))
        ep.exchange(DriveDemand(RUN, demand_current_ma=100, new=False))
        ep.exchange(DriveDemand(RUN, demand_current_ma=-200))
    finally:
        ep.close()
    assert drive.requests[0].motion_command is None  # no motion command before operation enabled is seen
    motions = [r.motion_command for r in drive.requests[1:]]
    assert all(m is not None and m.header.command_id == CURRENT_COMMAND_ID for m in motions)
    counts = [m.header.count for m in motions]
    assert counts[0] == counts[1] and counts[2] != counts[1]
    assert [m.int16_parameter(0) for m in motions] == [100, 100, -200]
    assert drive.requests[1].control_word == 0x000F
    assert ep.counters()["unconfirmed"] == 0


def test_position_stream_mode_sends_position_in_tenth_microns(drives) -> None:
    drive = drives(echoing_drive)
    ep = endpoint(drive.port, DriveControl.POSITION_STREAM)
    ep.open()
    try:
        ep.exchange(DriveDemand(RUN, demand_position_counts=0))
        reading = ep.exchange(DriveDemand(RUN, demand_position_counts=-2500))
        assert reading is not None and reading.demand_current_ma == 250  # no monitoring channel: actual
    finally:
        ep.close()
    motion = drive.requests[1].motion_command
    assert motion is not None and motion.header.command_id == POSITION_STREAM_ID
    assert motion.int32_parameter(0) == -25_000  # -2500 counts x 1 um = -25 000 x 0.1 um


def test_demands_beyond_the_linudp_range_are_saturated_not_sent_wrapped(drives) -> None:
    drive = drives(echoing_drive)
    ep = endpoint(drive.port, DriveControl.CURRENT)
    ep.open()
    try:
        ep.exchange(DriveDemand(RUN))
        ep.exchange(DriveDemand(RUN | (1 << 14), demand_current_ma=-51_203))  # bit 14: no LinMot meaning here
    finally:
        ep.close()
    motion = drive.requests[1].motion_command
    assert motion is not None and motion.int16_parameter(0) == -(2**15)
    assert drive.requests[1].control_word == 0x000F
    assert ep.counters()["saturated"] == 1 and ep.counters()["unmapped"] == 1


# --- node: a drive slower than Ts ----------------------------------------------------------------


def test_node_warns_and_reports_when_the_drive_is_slower_than_ts(drives, caplog) -> None:
    def slow(request: Request, addr: tuple[str, int], sock: socket.socket) -> None:
        time.sleep(0.003)  # answers in ~3 ms, the bridge asks for Ts = 1 ms
        echoing_drive(request, addr, sock)

    drive = drives(slow)
    network = InprocNetwork()
    bridge_bus, probe = InprocBus(network=network), InprocBus(network=network)
    link = LinUdpLinkConfig(
        "127.0.0.1", drive_port=drive.port, master_host="127.0.0.1", master_port=0, timeout_s=0.02
    )
    config = BridgeNodeConfig(endpoint=LinUdpEndpointConfig(link), period_s=0.001)
    health_inbox = probe.inbox([probe.keys.health(config.service)])
    feedback_inbox = probe.inbox([probe.keys.feedback(Axis.A)])
    stop = StopFlag()
    thread = threading.Thread(
        target=run,
        args=(config,),
        kwargs={"bus": bridge_bus, "stop": stop, "install_signals": False, "health_period_s": 0.05},
    )
    with caplog.at_level(logging.WARNING, logger="services.bridge.node"):
        thread.start()
        try:
            frame = None
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                message = health_inbox.recv(0.2)
                if message is None:
                    continue
                frame = HealthFrame.decode(message.payload)
                if frame.figures.get("too_slow") == 1.0:
                    break
            assert frame is not None and frame.figures.get("too_slow") == 1.0
            assert frame.status == HealthStatus.UNSTABLE
            assert frame.figures["round_trip_p50_us"] > 1000.0
            assert frame.figures["period_mean_us"] > 2000.0  # the achieved cycle, not the requested one
            assert frame.figures["requested_period_us"] == pytest.approx(1000.0)
            seqs = []
            while (message := feedback_inbox.recv(0)) is not None:
                seqs.append(DriveFeedback.decode(message.payload).seq)
            # seq counts Ts cycles, not answers: a ~3 ms exchange at Ts = 1 ms leaves gaps of >= 2.
            assert seqs == sorted(set(seqs))
            assert seqs[-1] - seqs[0] >= 2 * (len(seqs) - 1), seqs
            assert frame.counters["skipped_cycles"] > 0
        finally:
            stop.set()
            thread.join(timeout=5)
    assert not thread.is_alive()
    assert any("slower than the requested Ts" in record.getMessage() for record in caplog.records)
