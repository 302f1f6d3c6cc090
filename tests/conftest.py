"""Suite-wide set-up."""

from __future__ import annotations

import signal

import pytest


def pytest_configure(config: pytest.Config) -> None:
    # A shell starts a background job (`cmd &`) with SIGINT ignored, and an ignored signal stays
    # ignored across exec: every `rc-hil up` a test starts would then ignore the Ctrl-C the lifetime
    # and live-command tests send it, and hang. A handled signal is reset to the default on exec, so
    # handling it here gives the children Python's usual Ctrl-C.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
