"""Frame codec cost side by side: the hand-written codec (from git) against protocols.frames (msgspec).

Run ``.venv/bin/python -m benchmarks.bench_frames`` (``--quick`` for a short run). For every frame type it
prints the time per call (best of 5 repeats of timeit, in µs) of

* ``build``: constructing the frame from its field values (the old codec validated here);
* ``encode``: ``frame.encode()`` of a built frame (msgspec checks here);
* ``build+enc``: both, the path of every frame a node sends;
* ``decode``: ``cls.decode(data)`` including every check, and ``decode_any(data)``;

each as ``old / new``; then a record batch of ``--rows`` drive feedback frames as a publisher sends it
and the monitor reads it: old, a :class:`~protocols.frames.FrameBatch` of encoded frames (encode each,
batch; decode the batch and every frame in it), new, :class:`~protocols.frames.RecordColumns` (columns
from the held frames; decode and check every column: ``decode_record_table``).

The old codec is ``protocols/frames.py`` at ``--old-rev`` (default: the last commit of the hand-written
codec), read with ``git show`` and imported under another name, so the repository keeps one codec. Before
timing, both encode every sample frame to the same bytes and decode each other's bytes to equal values,
and both record batches carry the same frames; the run stops if they do not.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import subprocess
import sys
import tempfile
import timeit
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from msgspec.structs import astuple

from protocols import frames as new

ROOT = Path(__file__).resolve().parents[1]

OLD_CODEC_REV = "7bca92758af71d7d778b74e3c768f50e56293b0f"
"""The last commit whose ``protocols/frames.py`` is the hand-written msgpack codec."""


def load_old_codec(rev: str, directory: Path) -> ModuleType:
    """``protocols/frames.py`` of commit ``rev`` as the module ``rc_hil_old_frames``."""
    source = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:protocols/frames.py"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    path = directory / "rc_hil_old_frames.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("rc_hil_old_frames", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


def sample_values() -> dict[str, tuple[Any, ...]]:
    """Field values of one typical frame of each type (the same for both codecs)."""
    return {
        "DriveFeedback": (123456, 1_700_000_000_000_000_000, 0x1013, 8, 0, 0, -123456, 1500, 1520),
        "DriveCommand": (123456, 0x3F, -1500, None),
        "Setpoint": (123457, 0.0123456789, -0.25, 12, True),
        "KnotFrame": (12, 3, 123456, 0.01, 0.0099, 1e-4, 5, 0.0101, 0.0102, True),
        "CycleFrame": (12, 1e-4, 5e-5, 2e-4, True, True, ""),
        "HealthFrame": (
            "controller",
            4242,
            1_700_000_000_000_000_000,
            "running",
            {"frames_in": 123456, "frames_out": 123455, "rejected_frames": 0, "late_inputs": 3},
            {"latency_p50_us": 120.5, "latency_p99_us": 410.0},
        ),
    }


def check_same_wire(old: ModuleType) -> None:
    """Both codecs encode every sample to the same bytes and read each other's bytes to equal values."""
    for name, values in sample_values().items():
        old_frame, new_frame = getattr(old, name)(*values), getattr(new, name)(*values)
        old_bytes, new_bytes = old_frame.encode(), new_frame.encode()
        if old_bytes != new_bytes:
            raise SystemExit(f"{name}: the codecs disagree on the wire: {old_bytes!r} != {new_bytes!r}")
        if astuple(getattr(new, name).decode(old_bytes)) != dataclasses.astuple(
            getattr(old, name).decode(new_bytes)
        ):
            raise SystemExit(f"{name}: the codecs read each other's bytes differently")


def best_us(fn: Callable[[], object], number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def bench_frames(old: ModuleType, number: int) -> None:
    print(f"per frame (best of 5 x {number} calls, CPython {sys.version.split()[0]}), us: old / new")
    header = f"  {'frame':<14}{'bytes':>6}"
    for column in ("build", "encode", "build+enc", "decode", "decode_any"):
        header += f"{column:>16}"
    print(header)
    for name, values in sample_values().items():
        row = f"  {name:<14}"
        cells = []
        data = b""
        for codec in (old, new):
            cls = getattr(codec, name)
            frame = cls(*values)
            data = frame.encode()
            decode_any = codec.decode_any
            cells.append(
                (
                    best_us(lambda cls=cls, values=values: cls(*values), number),
                    best_us(frame.encode, number),
                    best_us(lambda cls=cls, values=values: cls(*values).encode(), number),
                    best_us(lambda cls=cls, data=data: cls.decode(data), number),
                    best_us(lambda data=data, decode_any=decode_any: decode_any(data), number),
                )
            )
        row += f"{len(data):>6}"
        for before, after in zip(*cells, strict=True):
            row += f"{before:>8.2f} /{after:>6.2f}"
        print(row)


def bench_records(old: ModuleType, rows: int, number: int) -> None:
    values = sample_values()["DriveFeedback"]
    held_old = [old.DriveFeedback(values[0] + k, *values[1:]) for k in range(rows)]
    held_new = [new.DriveFeedback(values[0] + k, *values[1:]) for k in range(rows)]

    def old_send() -> bytes:
        return old.FrameBatch(tuple(frame.encode() for frame in held_old)).encode()

    def old_read(data: bytes) -> object:
        return [old.decode_any(inner) for inner in old.FrameBatch.decode(data).frames]

    def new_send() -> bytes:
        return new.record_payloads(held_new)[0]

    old_data, new_data = old_send(), new_send()
    if [astuple(f) for f in new.decode_record(new.DriveFeedback, new_data)] != [
        dataclasses.astuple(f)
        for f in old_read(old_data)  # type: ignore[attr-defined]
    ]:
        raise SystemExit("the record batches do not carry the same frames")
    print(f"\nrecord batch of {rows} DriveFeedback rows (best of 5 x {number}), us per batch: old / new")
    print(f"  {'bytes':>14}{'send':>18}{'read':>18}")
    send = (best_us(old_send, number), best_us(new_send, number))
    read = (
        best_us(lambda: old_read(old_data), number),
        best_us(lambda: new.decode_record_table(new_data), number),
    )
    sizes = f"{len(old_data):>7} /{len(new_data):>5}"
    print(f"  {sizes}{send[0]:>10.1f} /{send[1]:>6.1f}{read[0]:>10.1f} /{read[1]:>6.1f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer iterations")
    parser.add_argument("--number", type=int, default=None, help="calls per timeit repeat")
    parser.add_argument("--old-rev", default=OLD_CODEC_REV, help="commit of the hand-written codec")
    parser.add_argument("--rows", type=int, default=20, help="frames per record batch (1..256)")
    args = parser.parse_args()
    number = args.number or (2_000 if args.quick else 20_000)
    with tempfile.TemporaryDirectory() as tmp:
        old = load_old_codec(args.old_rev, Path(tmp))
        check_same_wire(old)
        bench_frames(old, number)
        bench_records(old, args.rows, max(1, number // args.rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
