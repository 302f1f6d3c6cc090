"""Remake the README's two pictures of the Rerun view with a real headless browser.

    .venv/bin/python tools/screenshots.py --out docs/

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
import base64
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rerun_cli

# The flags this box needs for a headless Chromium (no sandbox as root, no GPU, nothing phoning home).
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
    "--enable-unsafe-swiftshader",
)
LIVE_NAME = "live.json"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.1)


def port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


class Browser:
    """Headless Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``:
    JSON messages ended by a NUL byte on the child's fds 3 and 4), so a page gets real seconds to load
    and draw before its picture; no library needed."""

    def __init__(self, chromium: str, size: tuple[int, int], profile: str) -> None:
        to_browser, self._out = os.pipe()
        self._in, from_browser = os.pipe()

        def fds() -> None:  # in the child: its fd 3 reads our commands, its fd 4 writes the answers
            os.dup2(to_browser, 3)
            os.dup2(from_browser, 4)

        argv = [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}"]
        self._process = subprocess.Popen(
            [*argv, "--remote-debugging-pipe", "about:blank"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            preexec_fn=fds,
            pass_fds=(3, 4),
        )
        os.close(to_browser)
        os.close(from_browser)
        self._next_id = 0
        self._buffer = b""
        self.events: list[dict] = []  # what the browser reported while we waited for answers

    def call(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        """Send one command and return its result (events in between are skipped)."""
        self._next_id += 1
        message: dict = {"id": self._next_id, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        os.write(self._out, json.dumps(message).encode() + b"\0")
        while True:
            while b"\0" not in self._buffer:
                chunk = os.read(self._in, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"Chromium closed its pipe during {method}")
                self._buffer += chunk
            raw, self._buffer = self._buffer.split(b"\0", 1)
            answer = json.loads(raw)
            if "method" in answer:
                self.events.append(answer)
            if answer.get("id") == self._next_id:
                if "error" in answer:
                    raise RuntimeError(f"{method}: {answer['error']}")
                return answer["result"]

    def close(self) -> None:
        with contextlib.suppress(OSError, RuntimeError):
            self.call("Browser.close")
        try:
            self._process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        os.close(self._in)
        os.close(self._out)


class Page:
    """One page of a fresh headless Chromium, opened now and pictured later (a live view that has been
    open since the stream started, as an engineer's would be)."""

    def __init__(self, chromium: str, url: str, size: tuple[int, int]) -> None:
        self.url = url
        self._profile = tempfile.TemporaryDirectory(prefix="chromium-profile-")
        self._browser = Browser(chromium, size, self._profile.name)
        call = self._browser.call
        target = call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self._session = call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        metrics = {"width": size[0], "height": size[1], "deviceScaleFactor": 1, "mobile": False}
        call("Emulation.setDeviceMetricsOverride", metrics, self._session)
        call("Page.navigate", {"url": url}, self._session)

    def picture(self) -> bytes:
        data = self._browser.call("Page.captureScreenshot", {"format": "png"}, self._session)["data"]
        return base64.b64decode(data)

    def capture(self, png: Path, image: bytes | None = None) -> None:
        png.write_bytes(image if image is not None else self.picture())
        print(f"wrote {png} ({png.stat().st_size // 1024} KiB) of {self.url}")

    def capture_settled(self, png: Path, min_s: float, max_s: float, every_s: float = 5.0) -> float:
        """Picture the page once two pictures ``every_s`` apart are the same (a recording that has
        finished loading and drawing), after ``min_s`` and at most ``max_s``; returns the seconds taken."""
        started = time.monotonic()
        time.sleep(min_s)
        last = self.picture()
        while time.monotonic() - started < max_s:
            time.sleep(every_s)
            image = self.picture()
            if image == last and len(image) > 100_000:  # same, and not the empty panels of a page loading
                break
            last = image
        self.capture(png, last)
        return time.monotonic() - started

    def close(self) -> None:
        self._browser.close()
        self._profile.cleanup()


def stop(process: subprocess.Popen, timeout_s: float = 30) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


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
