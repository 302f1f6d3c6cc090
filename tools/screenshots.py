"""Remake the README's two pictures of the Rerun view with a real headless browser.

    .venv/bin/python -m tools.screenshots --out docs/

1. ``viewer_live.png``: ``rc-hil up --viewer web`` runs the loop in real time (Ts = 2 ms by default); once
   RC has run a few periods, headless Chromium opens the page the launcher printed and takes a picture of
   the live view.
2. ``viewer_recording.png``: after the run, ``rerun --serve-web`` serves the finished ``recording.rrd``
   and Chromium takes a picture of it.

Needs Chromium from the system packages (Debian: ``apt-get install -y chromium``); the test suite does not.
The web viewer draws with WebGL, which headless Chromium renders in software (SwiftShader): a picture
takes some seconds of CPU.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rerun_cli

from services.monitor.layout import LIVE_NAME
from services.monitor.rerun_sink import free_port
from tools.browser import Page, port_open, stop, wait_for


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs"), help="Directory of the two PNGs.")
    parser.add_argument("--ts", type=float, default=0.002, help="Sample period of the run (s).")
    parser.add_argument("--knot-span", type=float, default=0.1, help="Knot span T of the run (s).")
    parser.add_argument("--cycles", type=int, default=8, help="Periods of the run.")
    parser.add_argument("--rc-start", type=int, default=2, help="First RC period.")
    parser.add_argument("--live-at", type=float, default=0.8, help="Fraction of the run at the live picture.")
    parser.add_argument(
        "--wait", type=float, default=20.0, help="Seconds the recording loads before its picture."
    )
    parser.add_argument("--size", default="1600x1100", help="Browser window, WIDTHxHEIGHT.")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "chromium", help="Browser binary.")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    args.out.mkdir(parents=True, exist_ok=True)
    python = Path(sys.executable)
    # The binary itself: the venv's ``rerun`` script is a wrapper that would leave it running when stopped.
    rerun = Path(rerun_cli.__file__).with_name("rerun")
    run_s = (args.cycles * 20 + 2) * args.knot_span
    with tempfile.TemporaryDirectory(prefix="rc-hil-screenshots-") as tmp:
        run_dir = Path(tmp) / "run"
        web_port, grpc_port = free_port(), free_port()
        up_argv = [str(python), "-m", "services.cli", "up", "--mode", "realtime", "--ts", str(args.ts)]
        up_argv += ["--knot-span", str(args.knot_span), "--cycles", str(args.cycles)]
        up_argv += ["--rc-start", str(args.rc_start), "--viewer", "web", "--web-port", str(web_port)]
        up_argv += ["--grpc-port", str(grpc_port), "--router-listen", "auto", "--out", str(run_dir)]
        log = (Path(tmp) / "up.log").open("wb")
        up = subprocess.Popen(up_argv, stdout=log, stderr=subprocess.STDOUT)
        page = None
        try:
            wait_for(lambda: (run_dir / LIVE_NAME).exists(), 120, "the monitor's live.json")
            # The page is opened at once, as the URL rc-hil up prints would be, and pictured at --live-at
            # of the run (the loop starts once every service is alive: that is the cycle frames' start).
            page = Page(args.chromium, json.loads((run_dir / LIVE_NAME).read_text())["web_viewer"], size)
            opened = time.monotonic()
            wait_for(lambda: list(run_dir.glob("logs/emulator.log")), 120, "the emulator's start")
            time.sleep(args.live_at * run_s)
            page.capture(args.out / "viewer_live.png")
            print(f"live picture {time.monotonic() - opened:.1f} s after the page was opened")
            up.wait(timeout=run_s + 120)
        finally:
            if page is not None:
                page.close()
            stop(up)
            log.close()
        if up.returncode != 0:
            print((Path(tmp) / "up.log").read_text(), file=sys.stderr)
            raise RuntimeError(f"rc-hil up exited with {up.returncode}")
        web_port, grpc_port = free_port(), free_port()
        serve_argv = [str(rerun), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port)]
        serve_argv += ["--port", str(grpc_port), str(run_dir / "recording.rrd")]
        serve = subprocess.Popen(serve_argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_for(lambda: port_open(web_port) and port_open(grpc_port), 30, "rerun --serve-web")
            # The address the server itself prints (a 127.0.0.1 stream address was not always taken up).
            url = f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{grpc_port}%2Fproxy"
            page = Page(args.chromium, url, size)
            try:
                taken = page.capture_settled(args.out / "viewer_recording.png", args.wait, 180.0)
                print(f"the recording's page settled {taken:.0f} s after it was opened")
            finally:
                page.close()
        finally:
            stop(serve)
    return 0


if __name__ == "__main__":
    sys.exit(main())
