"""A child process never outlives the launcher that started it.

``rc-hil up`` (and the experiment sweep) starts its children with :data:`PARENT_PID_ENV` set to its own
pid; every child calls :func:`bind_to_parent` first thing. On Linux that asks the kernel to send the child
``SIGTERM`` when its parent dies (``prctl(PR_SET_PDEATHSIG)``), whatever ends the parent: a normal exit,
Ctrl-C, ``SIGTERM``, ``SIGKILL`` or a crash. ``SIGTERM`` is the signal every node already answers with
its orderly stop (the controller and the disturbance service quick-stop their drive first).

Why the kernel and not a process group: a group signal needs a living sender, and a ``SIGKILL`` of the
launcher leaves none; a watchdog thread polling the parent costs every process a wake-up a few times a
second and still lags. ``PR_SET_PDEATHSIG`` has two traps, both closed here:

* it fires when the *thread* that forked the child ends, not the process: the launcher forks from its main
  thread only (``ProcessGroup.start`` and the sweep's pool are called from it);
* a parent that died before the child set it has already gone: after setting it the child compares
  ``os.getppid()`` with the pid it was given and stops itself at once if they differ.

Where ``prctl`` is missing (not Linux) a daemon thread polls ``os.getppid()`` instead.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from collections.abc import MutableMapping

__all__ = ["PARENT_PID_ENV", "ServiceRunningError", "bind_to_parent", "bound_parent", "child_environment"]

PARENT_PID_ENV = "RC_HIL_PARENT_PID"
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_POLL_PERIOD_S = 0.2
_bound_parent: int | None = None  # a fact about this process, set once by bind_to_parent


class ServiceRunningError(RuntimeError):
    """A service started by hand whose name already holds a liveliness token on its rig
    (raised by :func:`protocols.node.refuse_if_running`)."""


def child_environment(parent_pid: int | None = None) -> dict[str, str]:
    """The environment entry that binds a child to ``parent_pid`` (this process by default)."""
    return {PARENT_PID_ENV: str(os.getpid() if parent_pid is None else parent_pid)}


def bound_parent() -> int | None:
    """The launcher this process is bound to (:func:`bind_to_parent`), or None for a service started by hand.

    A launcher checks its rig before it starts anything; a service started by hand checks for itself.
    """
    return _bound_parent


def bind_to_parent(parent_pid: int | None = None, env: MutableMapping[str, str] | None = None) -> str | None:
    """Make this process receive ``SIGTERM`` when its parent dies; how it is watched, or None if unbound.

    Parameters
    ----------
    parent_pid
        The launcher's pid; ``None`` reads :data:`PARENT_PID_ENV` from ``env`` (a service started by hand
        has none and stays unbound).
    env
        Environment to read and to remove :data:`PARENT_PID_ENV` from, so that this process's own
        children (a viewer) do not inherit a binding to their grandparent (``os.environ`` by default).

    Returns
    -------
    str or None
        ``"pdeathsig"`` (the kernel watches), ``"poll"`` (a thread watches) or ``None``.
    """
    environ = os.environ if env is None else env
    text = environ.pop(PARENT_PID_ENV, None)
    if parent_pid is None:
        if text is None or not text.strip().isdigit():
            return None
        parent_pid = int(text)
    global _bound_parent
    _bound_parent = parent_pid
    how = "pdeathsig" if _set_pdeathsig(signal.SIGTERM) else "poll"
    if how == "poll":
        threading.Thread(target=_poll_parent, args=(parent_pid,), name="parent-watch", daemon=True).start()
    if os.getppid() != parent_pid:  # the parent died before the kernel was told: stop now
        os.kill(os.getpid(), signal.SIGTERM)
    return how


def _set_pdeathsig(signum: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _poll_parent(parent_pid: int) -> None:
    stopped = threading.Event()
    while not stopped.wait(_POLL_PERIOD_S):
        if os.getppid() != parent_pid:
            os.kill(os.getpid(), signal.SIGTERM)
            return
