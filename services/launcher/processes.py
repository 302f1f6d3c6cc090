"""Child-process management for ``rc-hil up``: start services as separate OS processes, stop them cleanly.

Every child runs ``python -m services.cli <subcommand> ...`` with its output in ``<out>/logs/<name>.log``.
Stopping sends SIGTERM, waits for the node to close its Zenoh session, and only then escalates to SIGKILL,
so a run never leaves a process behind, also on Ctrl-C. Every child is also bound to this process
(:mod:`protocols.lifetime`): should the launcher die without stopping them (SIGKILL, a crash), the kernel
sends each one SIGTERM.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from protocols.lifetime import child_environment


@dataclass
class ServiceProcess:
    """One running child process and where its output goes."""

    name: str
    argv: list[str]
    popen: subprocess.Popen[bytes]
    log_path: Path
    _log_file: IO[bytes] = field(repr=False)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def returncode(self) -> int | None:
        return self.popen.poll()

    def tail(self, lines: int = 20) -> str:
        """Last lines of the child's log, for error messages."""
        if not self._log_file.closed:
            self._log_file.flush()
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


_DEFERRED_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def _interrupts_deferred() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM until the block ends, then deliver them to the handlers they had.

    ``Popen`` forks, then waits for the child's exec: a KeyboardInterrupt raised in that wait left a
    running child that the group did not know, so the orderly shutdown passed it by (the launcher exited
    while the emulator still ran, once, under load). Handlers caught here are reset to the default by
    the child's exec, as any caught signal is. Main thread only: elsewhere no signal handler runs.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = {}
    for signum in _DEFERRED_SIGNALS:
        handler = signal.getsignal(signum)
        # An ignored signal stays ignored, in the child too; one set outside Python cannot be restored.
        if handler is not signal.SIG_IGN and handler is not None:
            previous[signum] = signal.signal(signum, lambda signum, _frame: caught.append(signum))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in dict.fromkeys(caught):
            signal.raise_signal(signum)


class ProcessGroup:
    """Starts named ``rc-hil`` subcommands and guarantees they end.

    Parameters
    ----------
    log_dir
        Folder for one log file per child.
    env
        Extra environment for every child (merged over ``os.environ``).
    """

    def __init__(self, log_dir: Path, env: dict[str, str] | None = None) -> None:
        self._log_dir = log_dir
        self._env = {**os.environ, **(env or {})}
        self._processes: dict[str, ServiceProcess] = {}

    @property
    def processes(self) -> dict[str, ServiceProcess]:
        return dict(self._processes)

    def start(self, name: str, subcommand_args: Sequence[str]) -> ServiceProcess:
        """Start ``rc-hil <subcommand_args>`` as child ``name``."""
        previous = self._processes.get(name)
        if previous is not None:
            if previous.returncode() is None:
                raise RuntimeError(f"service {name!r} is already running (pid {previous.pid})")
            previous._log_file.close()  # a restart (after a crash or a kill) reuses the name and the log
        self._log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self._log_dir / f"{name}.log"
        log_file = log_path.open("ab")
        argv = [sys.executable, "-m", "services.cli", *subcommand_args]
        # Forked from the calling thread: call start() from the main thread only, since the kernel's
        # parent-death signal follows the thread that forked, not the process (protocols.lifetime).
        env = {**self._env, **child_environment()}
        # A new session keeps Ctrl-C in the terminal from reaching children directly: the launcher
        # decides the shutdown order (producers last) and escalates only if a child ignores SIGTERM.
        with _interrupts_deferred():
            popen = subprocess.Popen(
                argv, stdout=log_file, stderr=subprocess.STDOUT, env=env, start_new_session=True
            )
            process = ServiceProcess(name=name, argv=argv, popen=popen, log_path=log_path, _log_file=log_file)
            self._processes[name] = process
        return process

    def dead(self) -> dict[str, int]:
        """Children that have exited, with their return codes."""
        return {
            name: code for name, proc in self._processes.items() if (code := proc.returncode()) is not None
        }

    def wait(self, name: str, timeout_s: float) -> int | None:
        """Wait for child ``name`` to exit; its return code, or None on timeout."""
        try:
            return self._processes[name].popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, names: Sequence[str] | None = None, timeout_s: float = 5.0) -> dict[str, int]:
        """SIGTERM the named children (all by default), SIGKILL what is still alive after ``timeout_s``.

        Returns the return code of every stopped child (negative: killed by that signal).
        """
        selected = [self._processes[n] for n in (names or list(self._processes)) if n in self._processes]
        for proc in selected:
            if proc.returncode() is None:
                proc.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for proc in selected:
            remaining = max(0.0, deadline - time.monotonic())
            try:
                proc.popen.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                proc.popen.kill()
                proc.popen.wait(timeout=timeout_s)
        codes = {}
        for proc in selected:
            proc._log_file.close()
            codes[proc.name] = proc.popen.returncode
        return codes

    def kill(self, name: str) -> None:
        """SIGKILL one child at once (fault injection)."""
        proc = self._processes[name]
        if proc.returncode() is None:
            proc.popen.kill()
            proc.popen.wait(timeout=5.0)
        proc._log_file.close()

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
