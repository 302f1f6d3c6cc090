"""A Zenoh client that writes what it sees of a rig as JSON lines, for tests whose rig is in a namespace.

Run inside a namespace (``ip netns exec``) by :func:`netns_harness.start_probe`. One line per event,
flushed at once: ``ready`` once subscribed; ``state`` when a drive's state or error code changes (``axis``,
``seq``, ``state``, ``error_code``); ``health`` per health frame (``service``, ``status``, ``counters``,
``figures``). Ends on SIGTERM/SIGINT, closing its session. Credentials come from the environment as for
every node (``RC_HIL_ZENOH_CREDENTIALS``).
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from pathlib import Path
from typing import IO, Any

from protocols.frames import DriveFeedback, HealthFrame, ProtocolError
from protocols.keys import Axis, KeyKind, parse_key
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus


def _write(out: IO[str], event: dict[str, Any]) -> None:
    out.write(json.dumps(event) + "\n")
    out.flush()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--rig", required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    bus = ZenohBus.open(resolve_settings([args.connect], None, "client"), args.rig)
    last: dict[str, tuple[int, int]] = {}
    with bus, args.out.open("a") as out:
        keys = bus.keys
        inbox = bus.inbox([*(keys.feedback(axis) for axis in Axis), keys.all_health()])
        _write(out, {"type": "ready"})
        while not stop.is_set():
            message = inbox.recv(0.1)
            if message is None:
                continue
            parsed = parse_key(message.key)
            try:
                if parsed.kind is KeyKind.FEEDBACK:
                    feedback = DriveFeedback.decode(message.payload)
                    now = (int(feedback.state), int(feedback.error_code))
                    if last.get(str(parsed.axis)) != now:
                        last[str(parsed.axis)] = now
                        _write(
                            out,
                            {
                                "type": "state",
                                "axis": str(parsed.axis),
                                "seq": feedback.seq,
                                "state": now[0],
                                "error_code": now[1],
                                "current_ma": feedback.current_ma,
                                "demand_current_ma": feedback.demand_current_ma,
                            },
                        )
                elif parsed.kind is KeyKind.HEALTH:
                    health = HealthFrame.decode(message.payload)
                    _write(
                        out,
                        {
                            "type": "health",
                            "service": health.service,
                            "status": health.status,
                            "counters": dict(health.counters),
                            "figures": dict(health.figures),
                        },
                    )
            except ProtocolError:
                continue
        inbox.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
