"""In-process loop throughput (issue 7, target 3: ``--transport inproc`` at >= 50,000 samples/s).

Run: ``.venv/bin/python -m benchmarks.bench_inproc [--samples 100000] [--repeat 3] [--profile]``.
Prints one JSON object: samples/s of the whole loop (emulator + trajectory + controller + disturbance, the
default bench and trajectory, RC on from cycle 1) without and with the per-sample recording, the CPU time
per sample, and the box's load average (the machine is shared: wall-clock rates move with it).
``--profile`` also prints a pyinstrument profile of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from pyinstrument import Profiler

from services.launcher.inproc import load_setup, simulate
from services.launcher.run_config import RunConfig, Transport

TARGET_SAMPLES_PER_S = 50_000.0


def measure(samples: int, record: bool) -> dict[str, float]:
    """One run: wall-clock samples/s and CPU microseconds per sample."""
    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(out_dir=Path(tmp), transport=Transport.INPROC, rc_start_cycle=1)
    setup = load_setup(config)
    cpu = time.process_time()
    result = simulate(setup, samples, record=record)
    cpu_us = (time.process_time() - cpu) / samples * 1e6
    return {"samples_per_s": result.samples_per_s, "cpu_us_per_sample": cpu_us}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    report: dict[str, Any] = {"samples": args.samples, "target_samples_per_s": TARGET_SAMPLES_PER_S}
    for record in (False, True):
        runs = [measure(args.samples, record) for _ in range(args.repeat)]
        best = max(runs, key=lambda r: r["samples_per_s"])
        name = "with_recording" if record else "loop_only"
        report[name] = {
            "samples_per_s_best": round(best["samples_per_s"]),
            "samples_per_s_all": [round(r["samples_per_s"]) for r in runs],
            "cpu_us_per_sample_best": round(min(r["cpu_us_per_sample"] for r in runs), 2),
        }
    report["pass"] = report["loop_only"]["samples_per_s_best"] >= TARGET_SAMPLES_PER_S
    report["load_average_1min"] = os.getloadavg()[0]
    report["cpus"] = os.cpu_count()
    print(json.dumps(report, indent=2))
    if args.profile:
        profiler = Profiler()
        with profiler:
            measure(args.samples, record=False)
        print(profiler.output_text(unicode=True, color=False))


if __name__ == "__main__":
    main()
