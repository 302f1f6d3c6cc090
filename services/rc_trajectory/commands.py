"""The trajectory's live commands (:mod:`protocols.control`): RC on / off, gain, reset, via-points.

One table for the Zenoh node and the in-process runner: each handler schedules the change on the step
object for the next period boundary (or a later ``cycle``, as scripted runs ask) and says when it lands.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from protocols.control import Arg, ArgKind, CommandRefusedError, CommandSpec, Outcome
from services.rc_trajectory.frequency_response import load_frequency_response
from services.rc_trajectory.repetitive import stability_from_response
from services.rc_trajectory.streamer import TrajectoryStreamer
from services.rc_trajectory.viapoints import stroke_check

__all__ = ["trajectory_commands"]


def trajectory_commands(
    streamer: TrajectoryStreamer,
    *,
    stroke_m: tuple[float, float] | None = None,
    frequency_response_file: Path | None = None,
) -> list[CommandSpec]:
    """The command specs acting on ``streamer`` (run them on the loop thread that steps it)."""

    def scheduled(command: str, value: Any, what: str, args: dict[str, Any]) -> Outcome:
        try:
            cycle = streamer.schedule(command, value, args.get("cycle"))
        except ValueError as exc:
            raise CommandRefusedError(str(exc)) from None
        sample = streamer.boundary_sample(cycle)
        return Outcome(True, f"{what} from cycle {cycle} (set-point sample {sample})", cycle, sample)

    def rc(args: dict[str, Any]) -> Outcome:
        return scheduled("rc", args["on"], "RC on" if args["on"] else "RC off", args)

    def gain(args: dict[str, Any]) -> Outcome:
        kp = args["kp"]
        outcome = scheduled("gain", kp, f"Kp = {kp:g}", args)
        if frequency_response_file is None:
            return outcome
        omega, response = load_frequency_response(frequency_response_file)
        report = stability_from_response(omega, response, streamer.config.knot_span_s, kp)
        verdict = "stable" if report.stable else "NOT guaranteed stable"
        message = f"{outcome.message}; eq. (9): |Kp G_wc - 1| = {report.margin:.3g} -> {verdict}"
        return dataclasses.replace(outcome, message=message)

    def reset(args: dict[str, Any]) -> Outcome:
        return scheduled("reset", None, "control points back to p*", args)

    def via_points(args: dict[str, Any]) -> Outcome:
        via = tuple(args["via_points_m"])
        if stroke_m is not None:
            try:
                stroke_check(via, stroke_m)
            except ValueError as exc:
                raise CommandRefusedError(str(exc)) from None
        return scheduled("via_points", via, f"{len(via)} new via-points", args)

    boundary = "at the next period boundary (or at cycle=C)"
    at = Arg("cycle", ArgKind.NON_NEGATIVE_INT, required=False, help="the cycle at which it takes effect")
    handlers: list[tuple[str, str, Callable[[dict[str, Any]], Outcome], tuple[Arg, ...]]] = [
        (
            "rc",
            f"repetitive control on or off {boundary} (off: back to p*)",
            rc,
            (Arg("on", ArgKind.BOOL), at),
        ),
        ("gain", f"the RC gain Kp (eq. 8) {boundary}", gain, (Arg("kp", ArgKind.POSITIVE), at)),
        ("reset", f"the learned control points back to p* {boundary}", reset, (at,)),
        (
            "via-points",
            f"new via-points (the same n) {boundary}",
            via_points,
            (Arg("via_points_m", ArgKind.FLOATS, help="n via-points in metres"), at),
        ),
    ]
    return [CommandSpec(name, summary, handler, args) for name, summary, handler, args in handlers]
