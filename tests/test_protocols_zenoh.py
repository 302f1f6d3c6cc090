"""Real Zenoh on loopback: two-process pub/sub through an embedded router, liveliness, SIGTERM shutdown."""

import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from protocols import Axis, DriveFeedback, DriveState, HealthFrame, HealthStatus
from protocols.bus import StreamClass
from protocols.router import RouterSettings, open_router
from protocols.session import MALLOC_ARENAS, resolve_settings
from protocols.zenoh_bus import ZenohBus
from tests.helpers import rc_hil

pytestmark = pytest.mark.multiprocess

ROOT = Path(__file__).resolve().parents[1]
N_FRAMES = 200

PUBLISHER = textwrap.dedent(
    """
    import sys
    import time
    from protocols import Axis, DriveFeedback, DriveState
    from protocols.bus import StreamClass
    from protocols.session import resolve_settings
    from protocols.zenoh_bus import ZenohBus

    PROBE = 0xFFFF_FFFF

    with ZenohBus.open(resolve_settings([sys.argv[1]], None, sys.argv[3], env={})) as bus:
        publisher = bus.publisher(bus.keys.feedback(Axis.A), StreamClass.CONTROL)
        if not publisher.wait_matched(20.0):
            sys.exit(3)
        # Probe until the listener confirms one arrived: the route is settled end to end (in peer mode
        # frames sent while the direct peer link comes up can be lost, matching status or not).
        while "listener" not in bus.alive_services(0.2):
            publisher.put(DriveFeedback(PROBE, 0, 0, 0, 0, 0, 0, 0, 0).encode())
        for k in range(int(sys.argv[2])):
            frame = DriveFeedback(k, 1000 * k, 1, DriveState.OPERATION_ENABLED, 0, 0, -k, k, k)
            publisher.put(frame.encode())
        deadline = time.monotonic() + 20  # stay up until the listener has all: closing drops frames in flight
        while "done" not in bus.alive_services(0.5):
            if time.monotonic() > deadline:
                sys.exit(4)
    """
)

NODE = textwrap.dedent(
    """
    import sys
    from protocols import Axis
    from protocols.node import NodeOptions, run_node

    def main() -> int:
        options = NodeOptions.from_cli("bench", [sys.argv[1]], None, "peer")
        with run_node("demo", options, health_period_s=0.1) as node:
            inbox = node.bus.inbox([node.keys.feedback(Axis.A)])
            print("ready", flush=True)
            while not node.stop:
                inbox.recv(0.1)
        return 0

    sys.exit(main())
    """
)


def free_endpoint() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def start(code: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", code, *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(proc: subprocess.Popen[str], timeout_s: float) -> tuple[int, str]:
    """Wait for ``proc`` (killing it after ``timeout_s``), close its pipes; return status and stderr."""
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err


@pytest.fixture
def endpoint() -> Iterator[str]:
    endpoint = free_endpoint()
    router = open_router(RouterSettings((endpoint,)))
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture
def bus(endpoint: str) -> Iterator[ZenohBus]:
    with ZenohBus.open(resolve_settings([endpoint], None, "peer", env={})) as bus:
        yield bus


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_two_process_pub_sub_delivers_every_frame_in_order(endpoint: str, bus: ZenohBus, mode: str) -> None:
    inbox = bus.inbox([bus.keys.feedback(Axis.A)])
    child = start(PUBLISHER, endpoint, str(N_FRAMES), mode)
    try:
        received = []
        listening = False
        deadline = time.monotonic() + 30
        while len(received) < N_FRAMES and time.monotonic() < deadline:
            message = inbox.recv(0.5)
            if message is None:
                continue
            assert message.key == "hil/bench/drive/A/feedback"
            frame = DriveFeedback.decode(message.payload)
            if frame.seq == 0xFFFF_FFFF:
                if not listening:
                    bus.declare_alive("listener")
                    listening = True
                continue
            received.append(frame)
        bus.declare_alive("done")
    finally:
        status, err = finish(child, 20)
    assert status == 0, err
    assert [f.seq for f in received] == list(range(N_FRAMES))
    assert received[7] == DriveFeedback(7, 7000, 1, DriveState.OPERATION_ENABLED, 0, 0, -7, 7, 7)


def test_local_publisher_reaches_local_inbox_and_close_is_idempotent(endpoint: str) -> None:
    bus = ZenohBus.open(resolve_settings([endpoint], None, "peer", env={}))
    inbox = bus.inbox([bus.keys.everything()])
    publisher = bus.publisher(bus.keys.knot(Axis.B), StreamClass.MONITOR)
    assert publisher.wait_matched(5.0)
    publisher.put(b"\x01")
    message = inbox.recv(5.0)
    assert message is not None and message.key == "hil/bench/trajectory/B/knot"
    bus.close()
    bus.close()
    assert inbox.recv(0.5) is None


def test_timed_waits_end_on_time_after_many_answered_in_time(endpoint: str) -> None:
    """The control-path pattern: each wait is answered before its deadline (the waker then puts no token),
    and a wait that is not answered still ends at its deadline, never later than a little slack."""
    bus = ZenohBus.open(resolve_settings([endpoint], None, "peer", env={}))
    try:
        key = bus.keys.command(Axis.A)
        inbox = bus.inbox([key])
        publisher = bus.publisher(key, StreamClass.CONTROL)
        assert publisher.wait_matched(5.0)
        for i in range(300):
            publisher.put(i.to_bytes(2, "little"))
            message = inbox.recv(0.002 if i % 2 else 0.2)
            assert message is not None and message.payload == i.to_bytes(2, "little")
        time.sleep(0.25)  # every armed deadline has passed with no wait blocked
        for timeout_s in (0.01, 0.05):
            start = time.monotonic()
            assert inbox.recv(timeout_s) is None
            assert timeout_s <= time.monotonic() - start < timeout_s + 0.5
        publisher.put(b"after")
        assert (message := inbox.recv(1.0)) is not None and message.payload == b"after"
    finally:
        bus.close()


def test_wildcard_inbox_names_each_key_keeps_order_and_ends_timed_and_closed_waits(endpoint: str) -> None:
    """The monitor's shape: wildcards (a FIFO each, polled) beside a concrete key, in one inbox."""
    bus = ZenohBus.open(resolve_settings([endpoint], None, "peer", env={}))
    try:
        keys = bus.keys
        inbox = bus.inbox([keys.all_records(), keys.all_health(), keys.knot(Axis.A)])
        sources = [
            bus.publisher(keys.record(keys.feedback(Axis.A)), StreamClass.RECORD),
            bus.publisher(keys.record(keys.command(Axis.B)), StreamClass.RECORD),
            bus.publisher(keys.health("emulator"), StreamClass.MONITOR),
            bus.publisher(keys.knot(Axis.A), StreamClass.MONITOR),
        ]
        assert all(publisher.wait_matched(5.0) for publisher in sources)
        for i in range(200):
            sources[i % 4].put(i.to_bytes(2, "little"))
        got: dict[str, list[int]] = {}
        while sum(map(len, got.values())) < 200 and (message := inbox.recv(5.0)) is not None:
            got.setdefault(message.key, []).append(int.from_bytes(message.payload, "little"))
        assert {key: got.get(key) for key in (p.key for p in sources)} == {
            p.key: list(range(j, 200, 4)) for j, p in enumerate(sources)
        }
        start = time.monotonic()
        assert inbox.recv(0.05) is None
        assert 0.05 <= time.monotonic() - start < 0.5

        ended = threading.Event()

        def wait_forever() -> None:
            inbox.recv(None)
            ended.set()

        waiter = threading.Thread(target=wait_forever, daemon=True)
        waiter.start()
        time.sleep(0.05)
        inbox.close()
        assert ended.wait(1.0)
    finally:
        bus.close()


def test_node_exits_zero_within_2_s_of_sigterm_and_leaves_cleanly(endpoint: str, bus: ZenohBus) -> None:
    health = bus.inbox([bus.keys.health("demo")])
    node = start(NODE, endpoint)
    try:
        assert node.stdout is not None
        assert node.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 10
        while "demo" not in bus.alive_services(0.5):
            assert time.monotonic() < deadline, "node's liveliness token never appeared"
        node.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        node.wait(timeout=5)
        elapsed_s = time.monotonic() - t0
    finally:
        status, err = finish(node, 5)
    assert status == 0, err
    assert elapsed_s < 2.0
    statuses = []
    while (message := health.recv(0.5)) is not None:
        statuses.append(HealthFrame.decode(message.payload).status)
    assert statuses[0] == HealthStatus.RUNNING and statuses[-1] == HealthStatus.STOPPING
    deadline = time.monotonic() + 5
    while "demo" in bus.alive_services(0.5):
        assert time.monotonic() < deadline, "node's liveliness token outlived it"


def test_router_command_exits_zero_on_sigint_and_sigterm() -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        endpoint = free_endpoint()
        router = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert router.stdout is not None
            assert router.stdout.readline().strip() == f"rc-hil router ready: {endpoint}"
            with ZenohBus.open(resolve_settings([endpoint], None, "client", env={})) as client:
                # a client session only opens when the router answers
                assert client.alive_services(0.5) == set()
            router.send_signal(sig)
            router.wait(timeout=5)
        finally:
            status, err = finish(router, 5)
        assert status == 0, err


def test_secure_router_from_config_file_authenticates_and_enforces_the_acl(tmp_path: Path) -> None:
    init = rc_hil("security", "init", "--out", str(tmp_path), cwd=ROOT, check=False)
    assert init.returncode == 0, init.stderr
    endpoint = free_endpoint()
    config = str(tmp_path / "router.json5")
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--config", config, "--listen", endpoint],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def session_as(service: str) -> ZenohBus:
        env = {"RC_HIL_ZENOH_CREDENTIALS": str(tmp_path / f"{service}.credentials.toml")}
        return ZenohBus.open(resolve_settings([endpoint], env=env))

    try:
        assert router.stdout is not None
        assert router.stdout.readline().strip() == f"rc-hil router ready: {endpoint}"
        with session_as("monitor") as monitor, session_as("controller") as controller:
            keys_ = monitor.keys
            inbox = monitor.inbox([keys_.all_records()])
            allowed = controller.publisher(keys_.record(keys_.command(Axis.A)), StreamClass.RECORD)
            denied = controller.publisher(keys_.record(keys_.command(Axis.B)), StreamClass.RECORD)
            first = None
            deadline = time.monotonic() + 10
            while first is None and time.monotonic() < deadline:
                denied.put(b"B")
                allowed.put(b"A")
                first = inbox.recv(0.05)
            keys = {first.key} if first is not None else set()
            while (message := inbox.recv(0.3)) is not None:
                keys.add(message.key)
        assert keys == {"hil/bench/record/drive/A/command"}
        wrong = {"RC_HIL_ZENOH_USER": "controller", "RC_HIL_ZENOH_PASSWORD": "not-the-password-0123456789"}
        with pytest.raises(zenoh.ZError):
            ZenohBus.open(resolve_settings([endpoint], env=wrong)).close()
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=5)
    finally:
        status, err = finish(router, 5)
    assert status == 0, err


ARENA_COUNTER = textwrap.dedent(
    """
    import ctypes, os, sys, tempfile, threading
    from protocols.bus import StreamClass
    from protocols.router import RouterSettings, open_router
    from protocols.session import resolve_settings
    from protocols.zenoh_bus import ZenohBus

    def heaps() -> int:
        libc = ctypes.CDLL(None)
        libc.fopen.restype = ctypes.c_void_p
        with tempfile.NamedTemporaryFile("r", suffix=".xml") as out:
            handle = libc.fopen(out.name.encode(), b"w")
            libc.malloc_info(0, ctypes.c_void_p(handle))
            libc.fclose(ctypes.c_void_p(handle))
            return out.read().count("<heap nr=")

    router = open_router(RouterSettings((sys.argv[1],)))
    with ZenohBus.open(resolve_settings([sys.argv[1]], None, "peer", env={})) as bus:
        key = sys.argv[2]
        inbox = bus.inbox([key])
        publisher = bus.publisher(key, StreamClass.CONTROL)

        def churn() -> None:  # Python threads allocating beside Zenoh's, as a node's do
            for _ in range(2000):
                publisher.put(os.urandom(256))
                bytearray(4096)

        threads = [threading.Thread(target=churn) for _ in range(6)]
        for thread in threads:
            thread.start()
        for _ in range(12000):
            if inbox.recv(1.0) is None:
                break
        for thread in threads:
            thread.join()
        print(heaps())
    router.close()
    """
)


@pytest.mark.parametrize("env_limit", [None, "3"])
def test_a_process_with_a_session_keeps_to_the_malloc_arena_limit(env_limit: str | None) -> None:
    # Unlimited, glibc gave this process 15-16 arenas and nodes' memory grew in steps over a 10-min soak.
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    if env_limit is not None:
        env["MALLOC_ARENA_MAX"] = env_limit
    key = "hil/bench/drive/A/feedback"
    proc = subprocess.run(
        [sys.executable, "-c", ARENA_COUNTER, free_endpoint(), key],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    arenas = int(proc.stdout.split()[-1])
    assert 1 <= arenas <= (int(env_limit) if env_limit else MALLOC_ARENAS)
