"""``rc-hil up``: the whole loop, every service its own OS process over Zenoh (or in one process).

Order of events (``--transport zenoh``):

0. checks before anything starts (:mod:`services.launcher.preflight`): no live service of this rig on the
   router, and a router port that is free (``--router-listen auto`` picks one) or a clear error;
1. the embedded router (unless ``--connect`` names an existing one);
2. monitor, disturbance, controller and trajectory, then a wait until each has declared its liveliness
   token (a child that exits early is an error with the tail of its log);
3. the emulator last, so the first feedback frame already finds every subscriber; it runs the requested
   samples and exits. ``--no-emulator``: a drive endpoint (``rc-hil bridge linudp``, one per axis) serves
   the drive keys instead and must already run: before starting any service ``rc-hil up`` waits at most
   ``drive_wait_s`` for feedback of drives A and B and fails with a clear error otherwise, and starts the
   trajectory only once the controller has drive A in operation (bounded the same way); the run ends
   once the cycles are done, or with an error when no cycle frame came for two cycles plus
   ``drive_wait_s`` (the drive stopped answering);
   A split rig (issue 21: one router per host, linked router to router) runs these steps in two
   launchers: ``--only emulator`` on the drive host waits (bounded, ``peer_wait_s``) until the control
   host's monitor, disturbance, controller and trajectory hold their liveliness tokens, seen through the
   linked routers, and then starts the emulator; ``--only monitor,disturbance,controller,trajectory`` on
   the control host starts those and follows the cycles until its monitor has the last sample;
4. shutdown in the reverse order of data flow: producers first, the monitor last so it records
   everything and writes ``summary.json``; then the router. Ctrl-C and SIGTERM take the same path; should
   the launcher die without it (SIGKILL, a crash), each child gets SIGTERM from the kernel
   (:mod:`protocols.lifetime`) and stops by itself.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from protocols.bus import Bus
from protocols.control import send_command
from protocols.frames import CycleFrame, DriveFeedback, DriveState, ProtocolError
from protocols.keys import Axis
from protocols.realtime import CAPABILITY_HINT, RtPriority, realtime_permitted
from services.launcher.errors import LaunchError as LaunchError
from services.launcher.preflight import (
    AUTO,
    check_connect,
    check_drive_exposure,
    open_launcher_bus,
    open_operator_bus,
    prepare_router_endpoint,
)
from services.launcher.processes import ProcessGroup
from services.launcher.progress import cycle_progress, cycle_status
from services.launcher.run_config import DriveControl, RunConfig, RunOutcome, TimingMode
from services.launcher.script import CYCLE_ARGUMENT_SERVICES, ScriptCommand
from services.launcher.summary import finish_run
from services.monitor.layout import LIVE_NAME

#: Services started before the emulator, in start order; stopped in the reverse order.
PEER_SERVICES = ("monitor", "disturbance", "controller", "trajectory")
ALIVE_TIMEOUT_S = 60.0
MONITOR_DRAIN_TIMEOUT_S = 20.0
RUN_CONFIG_FILE = "run_config.json"


def service_arguments(config: RunConfig) -> dict[str, list[str]]:
    """The ``rc-hil`` subcommand and options of every service of a run, by service name.

    One place builds these so that ``rc-hil up``, docker compose and its test agree on what each
    service is told.
    """
    connect = list(config.connect) or [config.router_listen]
    common = ["--rig", config.rig, "--rt-priority", config.rt_priority.cli_value()]
    for endpoint in connect:
        common += ["--connect", endpoint]
    if config.service_zenoh_mode is not None:
        common += ["--zenoh-mode", config.service_zenoh_mode]
    ts = repr(config.ts_s)
    config_file = ["--config", str(config.config_file)] if config.config_file is not None else []
    via_points = ["--via-points", str(config.via_points_file)] if config.via_points_file is not None else []
    position_stream = config.drive_control is DriveControl.POSITION_STREAM
    law = ["--law", "position-stream"] if position_stream else []
    command_mode = ["--command-mode", "position-stream"] if position_stream else []
    # A drive endpoint numbers its feedback from its own start: the monitor cannot stop at a sample count.
    monitor_samples = [] if config.no_emulator else ["--samples", str(config.total_samples)]
    return {
        "monitor": [
            "monitor",
            *common,
            "--out",
            str(config.out_dir),
            "--viewer",
            config.viewer.value,
            "--grpc-port",
            str(config.grpc_port),
            "--web-port",
            str(config.web_port),
            "--web-host",
            config.web_host,
            "--live-rate",
            repr(config.live_rate_hz),
            *monitor_samples,
            "--ts",
            ts,
            "--knots-per-cycle",
            str(config.n_via_points),
            "--run-config",
            str(config.out_dir / RUN_CONFIG_FILE),
        ],
        "disturbance": ["disturbance", *common, "--ts", ts, *config_file],
        "controller": ["controller", *common, "--mode", config.mode.value, "--ts", ts, *config_file, *law],
        "trajectory": [
            "trajectory",
            *common,
            "--degree",
            str(config.degree),
            "--knot-span",
            repr(config.knot_span_s),
            "--ts",
            ts,
            "--gain",
            repr(config.gain),
            "--rc-start",
            str(config.rc_start_cycle),
            "--fir-half-length",
            str(config.fir_half_length),
            *via_points,
        ],
        "emulator": [
            "emulator",
            *common,
            "--mode",
            config.mode.value,
            "--ts",
            ts,
            "--samples",
            str(config.total_samples),
            *config_file,
            *command_mode,
        ],
    }


def write_run_config(config: RunConfig) -> Path:
    """Create the run directory and write ``run_config.json`` (the monitor copies it into the summary)."""
    config.out_dir.mkdir(parents=True, exist_ok=True)
    path = config.out_dir / RUN_CONFIG_FILE
    path.write_text(json.dumps(config.as_dict(), indent=2, sort_keys=True))
    return path


def print_live_view(out_dir: Path) -> None:
    """Where to watch the run, on the terminal: the web viewer's page (``--viewer web``) or the live
    stream, and the command that opens the recording (the monitor's ``live.json``, written before it
    went alive)."""
    try:
        live = json.loads((out_dir / LIVE_NAME).read_text())
    except (OSError, ValueError):
        return
    rerun = Path(sys.executable).with_name("rerun")
    command = str(rerun) if rerun.exists() else "rerun"
    if live.get("web_viewer"):
        print(f"rc-hil up: live view     {live['web_viewer']}", file=sys.stderr)
    elif live.get("live_stream"):
        print(f"rc-hil up: live stream   {command} {live['live_stream']}", file=sys.stderr)
    print(f"rc-hil up: recording     {command} {live['recording']}", file=sys.stderr)


def wait_for_port(endpoint: str, timeout_s: float, alive: Callable[[], bool]) -> None:
    """Block until a TCP endpoint ``tcp/host:port`` accepts connections (the router is up)."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive():
            raise LaunchError(f"router exited before listening on {endpoint}")
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise LaunchError(f"router did not listen on {endpoint} within {timeout_s} s")


def wait_for_drives(bus: Bus, timeout_s: float) -> None:
    """``--no-emulator``: wait until feedback of drives A and B arrived; a clear error after ``timeout_s``."""
    keys = {bus.keys.feedback(axis): axis for axis in (Axis.A, Axis.B)}
    inbox = bus.inbox(list(keys))
    missing = set(keys)
    try:
        deadline = time.monotonic() + timeout_s
        while missing and (remaining := deadline - time.monotonic()) > 0:
            message = inbox.recv(min(remaining, 0.2))
            if message is not None:
                missing.discard(message.key)
    finally:
        inbox.close()
    if missing:
        raise LaunchError(
            f"--no-emulator: no drive feedback on {', '.join(sorted(missing))} within {timeout_s} s. "
            "Start a drive endpoint for each axis first (rc-hil bridge linudp --axis A|B "
            "--drive-address HOST, connected to the same router) and check that the drive answers."
        )


def wait_for_operation(bus: Bus, group: ProcessGroup, timeout_s: float) -> None:
    """``--no-emulator``: wait until drive A reports ``OPERATION_ENABLED`` (the controller enabled it)."""
    inbox = bus.inbox([bus.keys.feedback(Axis.A)])
    try:
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            if "controller" in group.dead():
                raise LaunchError(
                    f"controller exited during start-up:\n{group.processes['controller'].tail()}"
                )
            message = inbox.recv(min(remaining, 0.2))
            if message is None:
                continue
            try:
                feedback = DriveFeedback.decode(message.payload)
            except ProtocolError:
                continue
            if feedback.state == DriveState.OPERATION_ENABLED:
                return
    finally:
        inbox.close()
    raise LaunchError(
        f"--no-emulator: drive A did not reach OPERATION_ENABLED within {timeout_s} s of the controller "
        "starting: see the controller's log and the drive's error code (a latched fault needs "
        "rc-hil controller --acknowledge-fault or an acknowledgement at the drive)."
    )


def wait_alive(bus: Bus, group: ProcessGroup, names: tuple[str, ...], timeout_s: float) -> None:
    """Block until every service in ``names`` has a liveliness token; fail fast if one exits."""
    deadline = time.monotonic() + timeout_s
    missing = set(names)
    while time.monotonic() < deadline:
        dead = {n: c for n, c in group.dead().items() if n in names}
        if dead:
            name, code = next(iter(dead.items()))
            raise LaunchError(
                f"{name} exited with status {code} during start-up:\n{group.processes[name].tail()}"
            )
        missing = set(names) - bus.alive_services()
        if not missing:
            return
        time.sleep(0.05)
    raise LaunchError(f"services not alive after {timeout_s} s: {sorted(missing)}")


def wait_for_control_side(bus: Bus, group: ProcessGroup, config: RunConfig) -> None:
    """Split rig, drive side: wait until the control host's services are alive (through the router link).

    The emulator starts last, as on one host, so its first feedback finds every subscriber; the wait is
    bounded by ``config.peer_wait_s`` and its error names what is missing and the command to run there.
    """
    wanted = set(PEER_SERVICES)
    deadline = time.monotonic() + config.peer_wait_s
    missing = wanted
    while time.monotonic() < deadline:
        if "router" in group.dead():
            raise LaunchError(
                f"router exited while waiting for the control side:\n{group.processes['router'].tail()}"
            )
        missing = wanted - bus.alive_services()
        if not missing:
            return
        time.sleep(0.1)  # poll interval of the liveliness query
    links = " ".join(config.router_connect) or "(none)"
    raise LaunchError(
        f"--only emulator: no {', '.join(sorted(missing))} of rig {config.rig!r} alive within "
        f"{config.peer_wait_s} s. Start the control side on the other host (rc-hil up --only "
        f"{','.join(PEER_SERVICES)} --rig {config.rig} --router-connect <this host's router>, with the same "
        f"run options) and check the router link (this router connects to: {links})."
    )


def resolve_rt_priority(config: RunConfig) -> RtPriority:
    """The scheduling the services get: ``auto`` is SCHED_FIFO in real time where permitted.

    Lockstep has no deadline and runs as fast as the loop answers: under SCHED_FIFO its processes would
    keep both cores from every normal-priority job (the launcher, a shell), so ``auto`` runs it at normal
    priority; an explicit priority applies to both modes. Where SCHED_FIFO is not permitted, ``auto``
    prints one warning and runs at normal priority, an explicit priority is refused before anything starts.
    """
    setting = config.rt_priority
    if not setting.enabled or (setting.auto and config.mode is TimingMode.LOCKSTEP):
        return RtPriority()
    if realtime_permitted(setting.for_service("emulator")):
        return RtPriority(setting.base)  # checked: the children are told a plain priority
    if setting.auto:
        print(
            f"rc-hil up: --rt-priority auto: the loop runs at normal priority. {CAPABILITY_HINT}",
            file=sys.stderr,
        )
        return RtPriority()
    raise LaunchError(f"--rt-priority {setting.base}: {CAPABILITY_HINT}")


def _start(group: ProcessGroup, name: str, argv: list[str]) -> int:
    return group.start(name, argv).pid


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """SIGTERM raises ``KeyboardInterrupt`` in the main thread, so it takes Ctrl-C's orderly shutdown."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_zenoh(config: RunConfig, show_progress: bool = True) -> RunOutcome:
    """Run the loop with every service as a separate OS process over Zenoh."""
    with sigterm_interrupts():
        return _run_zenoh(config, show_progress)


def _run_zenoh(config: RunConfig, show_progress: bool) -> RunOutcome:
    # Nothing starts (not even the run directory) until the rig and the router port are known free.
    if config.no_emulator:
        # The drive's commands leave this host over the router link as they would over a remote router.
        exposed = [*(config.connect or [config.router_listen]), *config.router_connect]
        warning = check_drive_exposure(exposed, config.allow_insecure)
        if warning is not None:
            print(f"rc-hil up: {warning}", file=sys.stderr)
    if config.connect:
        check_connect(
            config.connect,
            config.rig,
            drive_endpoints_expected=config.no_emulator,
            started_here=config.services if config.split else None,
        )
    else:
        listen = prepare_router_endpoint(config.router_listen, config.rig)
        if config.router_listen == AUTO:
            print(f"rc-hil up: rig {config.rig!r}, router on {listen}", file=sys.stderr)
        config = dataclasses.replace(config, router_listen=listen)
    out = config.out_dir
    write_run_config(config)
    rt_priority = resolve_rt_priority(config)
    arguments = service_arguments(dataclasses.replace(config, rt_priority=rt_priority))
    interrupted = False
    pids: dict[str, int] = {}
    group = ProcessGroup(out / "logs")
    codes: dict[str, int] = {}
    try:
        if not config.connect:
            links = [arg for endpoint in config.router_connect for arg in ("--connect", endpoint)]
            # Services that are its clients send every feedback and command through it: real time too.
            if config.service_zenoh_mode == "client" and rt_priority.enabled:
                links += ["--rt-priority", rt_priority.cli_value()]
            router = group.start("router", ["router", "--listen", config.router_listen, *links])
            pids["router"] = router.pid
            wait_for_port(config.router_listen, 20.0, lambda: router.returncode() is None)
        with (
            open_launcher_bus(list(config.connect) or [config.router_listen], config.rig) as bus,
            contextlib.ExitStack() as stack,
        ):
            if config.no_emulator:
                wait_for_drives(bus, config.drive_wait_s)
            # A running drive has no sample 0 to start everyone together: the trajectory starts only once
            # the controller has drive A in operation, from where it stands (else it would already be
            # far along when the drive is enabled, a step the loop cannot follow).
            peers = tuple(name for name in PEER_SERVICES if name in config.services)
            first = tuple(name for name in peers if not (config.no_emulator and name == "trajectory"))
            for name in first:
                pids[name] = _start(group, name, arguments[name])
            wait_alive(bus, group, first, ALIVE_TIMEOUT_S)
            print_live_view(out)
            if config.no_emulator:
                wait_for_operation(bus, group, config.drive_wait_s)
                pids["trajectory"] = _start(group, "trajectory", arguments["trajectory"])
                wait_alive(bus, group, ("trajectory",), ALIVE_TIMEOUT_S)
            if config.drive_side:
                wait_for_control_side(bus, group, config)
            # Before the first sample: each scripted trajectory command lands exactly on its cycle.
            operator = open_operator_bus(list(config.connect) or [config.router_listen], config.rig)
            commands = operator if operator is not None else bus
            stack.callback(commands.close)
            later = send_scripted(commands, config.script(), ahead=True)
            if "emulator" in config.services:
                pids["emulator"] = _start(group, "emulator", arguments["emulator"])
            try:
                _follow_cycles(bus, group, config, show_progress, later, commands)
            except KeyboardInterrupt:
                interrupted = True
        # Producers first, the monitor last (it drains and writes summary.json), the router at the end.
        codes.update(group.stop(["emulator", "trajectory", "controller", "disturbance"]))
        # Without the emulator the monitor has no last sample to stop at: SIGTERM ends it at once.
        if (
            not interrupted
            and not config.no_emulator
            and "monitor" in group.processes
            and group.wait("monitor", MONITOR_DRAIN_TIMEOUT_S) is None
        ):
            pass  # it did not reach --samples (frames lost or run cut short): SIGTERM makes it write anyway
        codes.update(group.stop(["monitor"], timeout_s=MONITOR_DRAIN_TIMEOUT_S))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        codes.update(group.stop(timeout_s=5.0))
    finish_run(config, pids)
    return RunOutcome(out_dir=out, exit_codes=codes, interrupted=interrupted)


def send_scripted(bus: Bus, script: list[ScriptCommand], *, ahead: bool) -> list[ScriptCommand]:
    """Send the scripted commands that go out now (``ahead``: those that carry their cycle, before the
    run starts; else all given); returns the ones left for later. A refused one ends the run: the
    experiment would not be the one the script describes."""
    now = [c for c in script if not ahead or c.service in CYCLE_ARGUMENT_SERVICES]
    for command in now:
        try:
            reply = send_command(bus, bus.keys, command.service, command.command, command.request_args())
        except TimeoutError as exc:
            raise LaunchError(f"--script, {command.describe()}: {exc}") from None
        if not reply.taken:
            raise LaunchError(f"--script, {command.describe()}: refused: {reply.message}")
        print(f"rc-hil up: --script, {command.describe()}: {reply.message}", file=sys.stderr)
    return [c for c in script if c not in now]


def _follow_cycles(
    bus: Bus,
    group: ProcessGroup,
    config: RunConfig,
    show_progress: bool,
    scripted: list[ScriptCommand] | None = None,
    commands: Bus | None = None,
) -> None:
    """Show one progress step per cycle until the emulator is done (or the cycles are, without it);
    send the ``scripted`` commands of cycle c when cycle c - 1 ends (through ``commands``)."""
    scripted = list(scripted or [])
    commands = bus if commands is None else commands
    inbox = bus.inbox([bus.keys.cycle(Axis.A)])
    expected = config.total_cycles
    seen = 0
    # --no-emulator: nothing ends by itself if the drive stops answering, so a stall is an error.
    stall_s = 2 * config.samples_per_cycle * config.ts_s + config.drive_wait_s
    if config.no_emulator or config.control_side:
        stall_s += config.knot_delay * config.samples_per_knot * config.ts_s  # before the first cycle
    if config.control_side:
        stall_s += config.peer_wait_s  # the drive side starts its emulator once it sees this side alive
    remote_drive = config.no_emulator or config.control_side
    last_progress = time.monotonic()
    with cycle_progress(show_progress) as progress:
        task = progress.add_task("cycles", total=expected, error="")
        while True:
            message = inbox.recv(0.2)
            if message is not None:
                try:
                    frame = CycleFrame.decode(message.payload)
                except ProtocolError:
                    continue
                if frame.cycle + 1 > seen:
                    last_progress = time.monotonic()
                seen = max(seen, frame.cycle + 1)
                progress.update(task, completed=min(seen, expected), error=cycle_status(frame))
                due = [c for c in scripted if c.cycle <= seen]
                if due:
                    scripted = [c for c in scripted if c.cycle > seen]
                    send_scripted(commands, due, ahead=False)
            dead = group.dead()
            if "emulator" in dead:
                if dead["emulator"] != 0:
                    tail = group.processes["emulator"].tail()
                    raise LaunchError(f"emulator exited with status {dead['emulator']}:\n{tail}")
                return
            # The monitor ends by itself (exit 0) once it has seen the last sample; any other exit is a fault.
            failed = {n: c for n, c in dead.items() if n in PEER_SERVICES and (n != "monitor" or c != 0)}
            if failed:
                name, code = next(iter(failed.items()))
                raise LaunchError(
                    f"{name} exited with status {code} mid-run:\n{group.processes[name].tail()}"
                )
            if config.control_side and dead.get("monitor") == 0:
                return  # it saw the run's last sample
            # A control side with a monitor waits for it: the emulator's last samples are still in flight
            # when the last cycle frame comes.
            if config.control_side and seen >= expected and "monitor" not in group.processes:
                return
            if config.no_emulator and seen >= expected:
                return
            if remote_drive and time.monotonic() - last_progress > stall_s:
                where = (
                    "is the drive side (rc-hil up --only emulator) running, and the router link up?"
                    if config.control_side
                    else "is the drive (bridge) still answering? See the bridge's health key."
                )
                raise LaunchError(f"no cycle frame for {stall_s:.1f} s after cycle {seen}: {where}")
