"""What every node shell shares: its node opened from its configuration, and its entry point.

A node module keeps only what is its own (its loop, its keys, its shutdown); the scaffolding around it, the
same in the emulator, controller, disturbance, trajectory, monitor and bridge, is here: :func:`open_node`
runs :func:`protocols.node.run_node` with the configuration's session options and ``--check-config``
description, and :func:`node_main` is the ``main(config) -> int`` of a node (logging set up, then its run).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from typing import Any, Protocol, TypedDict, TypeVar, Unpack

from protocols.bus import Bus
from protocols.node import Counters, NodeContext, NodeOptions, StopFlag, run_node

__all__ = ["LOG_FORMAT", "LOG_FORMAT_EPOCH", "NodeShellConfig", "ShellOptions", "node_main", "open_node"]

#: Log lines stamped with the wall-clock date and time.
LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
#: Log lines stamped with epoch seconds (ms resolution): the answering services, whose logs are read
#: beside frame time stamps.
LOG_FORMAT_EPOCH = "%(created).3f %(name)s %(levelname)s %(message)s"


class NodeShellConfig(Protocol):
    """What a node's configuration gives its shell: the session options and the effective configuration."""

    @property
    def node(self) -> NodeOptions: ...

    def to_dict(self) -> Mapping[str, Any]: ...


class ShellOptions(TypedDict, total=False):
    """How a node's ``run(config, *, bus=None, **shell)`` is run, passed on to :func:`open_node` as given.

    The same in every node shell, so declared once. Keys left out keep :func:`open_node`'s defaults.
    """

    stop: StopFlag | None
    """A stop flag a test or runner can set (a fresh one if not given)."""
    install_signals: bool
    """SIGINT/SIGTERM set the stop flag (default True; a test running the node in a thread: False)."""
    health_period_s: float
    """Period of the health frames (default 0.5 s)."""


C = TypeVar("C")


def open_node(
    service: str,
    config: NodeShellConfig,
    *,
    counters: Counters | None = None,
    bus: Bus | None = None,
    **shell: Unpack[ShellOptions],
) -> AbstractContextManager[NodeContext]:
    """:func:`~protocols.node.run_node` of ``service`` with ``config.node`` and ``config.to_dict``."""
    return run_node(
        service,
        config.node,
        bus=bus,
        counters=counters,
        health_period_s=shell.get("health_period_s", 0.5),
        install_signals=shell.get("install_signals", True),
        stop=shell.get("stop"),
        describe=config.to_dict,
    )


def node_main(
    run: Callable[[C], int], config: C, *, log_format: str = LOG_FORMAT, log: logging.Logger | None = None
) -> int:
    """A node's entry point: log at INFO in ``log_format``, ``run(config)``, its exit code.

    With ``log``, the code is also logged there once the session is closed.
    """
    logging.basicConfig(level=logging.INFO, format=log_format)
    code = run(config)
    if log is not None:
        log.info("session closed, exit code %d", code)
    return code
