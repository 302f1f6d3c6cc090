"""Two hosts on one machine: two network namespaces joined by a veth pair, for the split-rig tests.

:class:`TwoHosts` makes a *drive* and a *control* namespace (names unique per run, so two suites on one
machine never collide), each with its loopback up and one end of a veth pair addressed
:data:`DRIVE_IP` / :data:`CONTROL_IP` (a /30 that exists only inside the two namespaces: no traffic leaves
the box and the root namespace is untouched). Processes run with ``ip netns exec <ns>`` (which execs, so
the pid returned is the process itself, stopped by that pid). :func:`two_hosts_or_skip` skips with the
reason when namespaces cannot be made (not root, no ``ip``, no ``CAP_NET_ADMIN``).

The test process itself stays in the root namespace and cannot reach either host's router, so what a
test watches comes from :mod:`netns_probe`, a Zenoh client run inside a namespace that writes JSON lines.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

DRIVE_IP = "10.21.0.1"
CONTROL_IP = "10.21.0.2"
ROUTER_PORT = 7447
DRIVE_ROUTER = f"tcp/{DRIVE_IP}:{ROUTER_PORT}"
"""The drive host's router, as the control host's router reaches it over the veth link."""
LOCAL_ROUTER = f"tcp/127.0.0.1:{ROUTER_PORT}"
"""Each host's own router on its loopback (each namespace has its own loopback)."""
TESTS_DIR = Path(__file__).resolve().parent


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if result.returncode != 0:
        raise OSError(f"ip {' '.join(args)}: {result.stderr.strip()}")


@dataclass
class Host:
    """One namespace and the processes started in it (by name, each with its log)."""

    namespace: str
    interface: str
    address: str
    log_dir: Path
    processes: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def argv(self, command: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.namespace, *command]

    def start(self, name: str, command: Sequence[str], env: dict[str, str] | None = None) -> int:
        """Start ``command`` in this namespace as ``name`` (log ``<log_dir>/<name>.log``); its pid."""
        previous = self.processes.get(name)
        if previous is not None and previous.poll() is None:
            raise RuntimeError(f"{name} already runs in {self.namespace} (pid {previous.pid})")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with (self.log_dir / f"{name}.log").open("ab") as log:
            popen = subprocess.Popen(
                self.argv(command),
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**os.environ, **(env or {})},
                cwd=TESTS_DIR.parent,
            )
        self.processes[name] = popen
        return popen.pid

    def rc_hil(self, name: str, args: Sequence[str], env: dict[str, str] | None = None) -> int:
        """``rc-hil <args>`` (this interpreter's, so the venv's) in this namespace as ``name``."""
        return self.start(name, [sys.executable, "-m", "services.cli", *args], env)

    def run(self, command: Sequence[str], timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
        """Run ``command`` in this namespace to its end (stopped by pid at ``timeout_s``)."""
        return subprocess.run(
            self.argv(command), capture_output=True, text=True, timeout=timeout_s, cwd=TESTS_DIR.parent
        )

    def log(self, name: str, lines: int = 40) -> str:
        try:
            text = (self.log_dir / f"{name}.log").read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def router(
        self, name: str, args: Sequence[str], env: dict[str, str] | None = None, timeout_s: float = 30.0
    ) -> int:
        """``rc-hil router <args>`` as ``name``, returned once it prints that it listens."""
        pid = self.rc_hil(name, ["router", *args], env)
        self.wait_log(name, "rc-hil router ready", timeout_s)
        return pid

    def wait_log(self, name: str, text: str, timeout_s: float) -> None:
        """Wait until process ``name`` has written ``text`` to its log; fail at once if it exits."""
        deadline = time.monotonic() + timeout_s
        path = self.log_dir / f"{name}.log"
        while text not in path.read_text(errors="replace"):
            if not self.alive(name):
                raise AssertionError(f"{name} exited in {self.namespace}:\n{self.log(name)}")
            if time.monotonic() > deadline:
                raise AssertionError(f"{name} wrote no {text!r} within {timeout_s} s:\n{self.log(name)}")
            time.sleep(0.05)  # poll interval of the log file

    def alive(self, name: str) -> bool:
        popen = self.processes.get(name)
        return popen is not None and popen.poll() is None

    def stop(self, names: Sequence[str] | None = None, timeout_s: float = 10.0) -> dict[str, int]:
        """SIGTERM the named processes (all by default) by pid, SIGKILL after ``timeout_s``."""
        selected = {n: p for n, p in self.processes.items() if names is None or n in names}
        for popen in selected.values():
            if popen.poll() is None:
                popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int] = {}
        for name, popen in selected.items():
            try:
                popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                popen.kill()
                popen.wait(timeout=5.0)
            codes[name] = popen.returncode
        return codes


@dataclass
class TwoHosts:
    """The drive host and the control host, joined by one veth pair (the "network cable")."""

    drive: Host
    control: Host

    def link_down(self) -> None:
        """Pull the cable: the drive end of the veth goes down (the control end loses its carrier)."""
        _ip("-n", self.drive.namespace, "link", "set", self.drive.interface, "down")

    def link_up(self) -> None:
        _ip("-n", self.drive.namespace, "link", "set", self.drive.interface, "up")

    def stop_all(self) -> None:
        """Stop every process of both hosts by pid: the control side first, the routers last."""
        for host in (self.control, self.drive):
            host.stop([n for n in host.processes if not n.startswith("router")])
        for host in (self.control, self.drive):
            host.stop()


#: What the control host's ``rc-hil up --only`` runs (everything but the emulator).
CONTROL_SIDE = "monitor,disturbance,controller,trajectory"


def start_split_rig(hosts: TwoHosts, drive_options: Sequence[str], control_options: Sequence[str]) -> None:
    """The split-rig recipe in docs/real-drive.md ("Across machines"): ``rc-hil up --only emulator`` on
    the drive host with its router on the link, ``rc-hil up --only <the rest>`` on the control host with its
    own router on loopback linked to the drive host's; ``*_options`` are each side's further ``rc-hil up``
    options (both named ``up``)."""
    hosts.drive.rc_hil("up", ["up", "--only", "emulator", "--router-listen", DRIVE_ROUTER, *drive_options])
    link = ["--router-listen", LOCAL_ROUTER, "--router-connect", DRIVE_ROUTER]
    hosts.control.rc_hil("up", ["up", "--only", CONTROL_SIDE, *link, *control_options])


def create_two_hosts(run_dir: Path) -> TwoHosts:
    """Make both namespaces and the veth pair between them (``OSError`` naming the failing step)."""
    tag = f"{os.getpid() % 100000}{secrets.token_hex(2)}"
    drive = Host(f"rchil-{tag}-drive", f"rd{tag}", DRIVE_IP, run_dir / "drive")
    control = Host(f"rchil-{tag}-ctrl", f"rc{tag}", CONTROL_IP, run_dir / "control")
    made: list[str] = []
    try:
        for host in (drive, control):
            _ip("netns", "add", host.namespace)
            made.append(host.namespace)
            _ip("-n", host.namespace, "link", "set", "lo", "up")
        _ip("link", "add", drive.interface, "type", "veth", "peer", "name", control.interface)
        for host in (drive, control):
            _ip("link", "set", host.interface, "netns", host.namespace)
            _ip("-n", host.namespace, "addr", "add", f"{host.address}/30", "dev", host.interface)
            _ip("-n", host.namespace, "link", "set", host.interface, "up")
    except OSError:
        for namespace in made:
            with contextlib.suppress(OSError):
                _ip("netns", "del", namespace)
        raise
    return TwoHosts(drive, control)


def remove_two_hosts(hosts: TwoHosts) -> None:
    """Stop every process of both hosts (by pid) and delete both namespaces."""
    hosts.stop_all()
    for host in (hosts.drive, hosts.control):
        with contextlib.suppress(OSError):
            _ip("netns", "del", host.namespace)  # takes its end of the veth pair with it


@contextlib.contextmanager
def two_hosts_or_skip(run_dir: Path) -> Iterator[TwoHosts]:
    """:class:`TwoHosts` for the body of the ``with``; always stopped and removed afterwards.

    Skips the test, saying why, where network namespaces cannot be made.
    """
    if shutil.which("ip") is None:
        pytest.skip("two hosts need network namespaces: the 'ip' command (iproute2) is not installed")
    if os.geteuid() != 0:
        pytest.skip("two hosts need network namespaces: 'ip netns add' needs root (CAP_NET_ADMIN)")
    try:
        hosts = create_two_hosts(run_dir)
    except OSError as exc:
        pytest.skip(f"two hosts need network namespaces, which cannot be made here: {exc}")
    try:
        yield hosts
    finally:
        remove_two_hosts(hosts)


class ProbeLog:
    """The JSON lines a :mod:`netns_probe` writes, read as they grow; waits are bounded, never sleeps."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.events: list[dict[str, Any]] = []
        self._offset = 0

    def poll(self) -> list[dict[str, Any]]:
        try:
            with self.path.open("rb") as handle:
                handle.seek(self._offset)
                data = handle.read()
        except FileNotFoundError:
            return self.events
        complete = data.rfind(b"\n") + 1
        self._offset += complete
        self.events.extend(json.loads(line) for line in data[:complete].splitlines() if line.strip())
        return self.events

    def wait_for(
        self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float, what: str, after: int = 0
    ) -> tuple[int, dict[str, Any]]:
        """The first event from index ``after`` on that satisfies ``predicate``: (index, event)."""
        deadline = time.monotonic() + timeout_s
        while True:
            events = self.poll()
            for index in range(after, len(events)):
                if predicate(events[index]):
                    return index, events[index]
            after = max(after, len(events))
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what} ({self.path})")
            time.sleep(0.05)  # poll interval of the file, not a wait for an event

    def health(self, service: str) -> list[dict[str, Any]]:
        return [e for e in self.poll() if e["type"] == "health" and e["service"] == service]


def start_probe(
    host: Host, name: str, out: Path, rig: str, connect: str, env: dict[str, str] | None = None
) -> ProbeLog:
    """Run :mod:`netns_probe` in ``host`` as ``name``, writing to ``out``."""
    host.start(
        name,
        [
            sys.executable,
            "-m",
            "tests.netns_probe",
            "--connect",
            connect,
            "--rig",
            rig,
            "--out",
            str(out),
        ],
        env,
    )
    return ProbeLog(out)
