"""protocols.lifetime: a bound child stops when its parent is gone, also if it went before the binding."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from protocols.lifetime import PARENT_PID_ENV, bind_to_parent, child_environment

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")

CHILD = "from protocols.lifetime import bind_to_parent; print(bind_to_parent(), flush=True)"


def _child(parent_pid: int) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, **child_environment(parent_pid)}
    return subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env, timeout=60)


def test_a_child_of_the_named_parent_is_bound_by_the_kernel() -> None:
    result = _child(os.getpid())
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "pdeathsig"


def test_a_child_whose_parent_already_went_stops_at_once() -> None:
    # The pid it was given is not its parent: as if the launcher had died before the binding.
    result = _child(os.getppid())
    assert result.returncode == -signal.SIGTERM, (result.returncode, result.stdout, result.stderr)


def test_a_service_started_by_hand_stays_unbound_and_passes_no_binding_on() -> None:
    assert bind_to_parent(env={}) is None
    env = {PARENT_PID_ENV: "not a pid"}
    assert bind_to_parent(env=env) is None
    assert PARENT_PID_ENV not in env  # a grandchild must not inherit a binding to its grandparent
