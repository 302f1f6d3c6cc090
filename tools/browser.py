"""Headless Chromium for the Rerun web viewer: pictures of a page and the viewer's own time cursor.

Used by ``tools/screenshots.py`` (the README's pictures) and ``benchmarks/bench_viewer.py`` (how far a
live view trails the loop). Chromium is driven over the DevTools protocol on a pipe, so no library is
needed; :func:`viewer_latest` reads the viewer's state from the page itself.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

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

    def evaluate(self, expression: str) -> object:
        """The value of a JavaScript expression evaluated in the page."""
        answer = self._browser.call(
            "Runtime.evaluate", {"expression": expression, "returnByValue": True}, self._session
        )
        return answer["result"].get("value")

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


# The viewer's state, as the page's ``WebHandle.viewer_state()`` gives it: an encoded protobuf message
# (Rerun's viewer-control GetStateResponse). Only the wire format is read here: each timeline's current
# time is a message holding the timeline's name and, in a nested message, its value as a varint.
_STATE_JS = "window._handle ? btoa(String.fromCharCode(...window._handle.viewer_state())) : ''"


def _varint(data: bytes, at: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[at]
        at += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, at


def _fields(data: bytes) -> list[tuple[int, int, int | bytes]]:
    """The (field number, wire type, value) of one protobuf message; raises ValueError if it is not one."""
    out: list[tuple[int, int, int | bytes]] = []
    at = 0
    while at < len(data):
        key, at = _varint(data, at)
        wire = key & 7
        if wire == 0:
            value, at = _varint(data, at)
        elif wire == 2:
            size, at = _varint(data, at)
            value = data[at : at + size]
            if len(value) != size:
                raise ValueError("truncated field")
            at += size
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            value = data[at : at + size]
            at += size
        else:
            raise ValueError(f"wire type {wire}")
        out.append((key >> 3, wire, value))
    return out


def timeline_value(state: bytes, timeline: str) -> int | None:
    """The current time of ``timeline`` in an encoded viewer state (a sequence number or nanoseconds),
    or ``None`` while the viewer has none: in follow mode that is the newest time the viewer has taken in.
    """
    name = len(timeline).to_bytes(1, "little") + timeline.encode()
    try:
        fields = _fields(state)
    except (ValueError, IndexError):
        return None
    for _, wire, value in fields:
        if wire != 2 or not isinstance(value, bytes) or len(value) < 3:
            continue
        if name in value[:40]:
            try:
                for number, inner_wire, inner in _fields(value):
                    if number == 3 and inner_wire == 2 and isinstance(inner, bytes):
                        for _, leaf_wire, leaf in _fields(inner):
                            if leaf_wire == 0 and isinstance(leaf, int):
                                return leaf
            except (ValueError, IndexError):
                pass
        found = timeline_value(value, timeline)
        if found is not None:
            return found
    return None


def viewer_latest(page: Page, timeline: str = "sample") -> int | None:
    """The newest ``timeline`` value the page's viewer shows (``None`` before it has any)."""
    result = page.evaluate(_STATE_JS)
    if not result:
        return None
    return timeline_value(base64.b64decode(result), timeline)
