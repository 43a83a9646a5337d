"""Shared fixtures: free ports and real Zenoh sessions on loopback (multicast scouting off, a port per test).

- free_port() -> int                a TCP port on 127.0.0.1 that was free a moment ago
- zenoh_cfg_factory                 ZenohCfgFactory for one fresh port per test:
                                      .port, .endpoint, (listen: bool = False) -> TransportConfig
                                    the first process listens, every other one connects to it
- zenoh_pair -> (a, b)              two connected sessions, a listens and b connects; closed after the test
- wait_for(pred, timeout=5.0)       poll pred() until true; returns the last value (falsy on timeout)
- die_with_test                     preexec_fn for a service process a test starts (SIGTERM when it dies)
"""

from __future__ import annotations

import ctypes
import signal
import socket
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from common import keys
from common.transport import TransportConfig, open_session, query_status


def die_with_test() -> None:
    """preexec_fn for a service process a test starts: the kernel sends it SIGTERM (a clean stop, torque off)
    when the test process dies. A killed or timed-out pytest otherwise leaves 1 kHz arm drivers running for
    good, each keeping a fifth of a core busy and every later timing on the host off."""
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for(pred: Callable[[], Any], timeout: float = 5.0, interval: float = 0.01) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(interval)


def wait_until(pred: Callable[[], Any], timeout: float, what: str) -> Any:
    """Poll pred() until it is truthy and return it; AssertionError naming `what` after timeout seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def service_status(client: Any, rig: str, service: str) -> dict[str, float]:
    """A running service's status counters and stats in one dict ({} while it does not answer), asked over
    a biact.demo.RigClient's session."""
    st = query_status(client.session, keys.status(rig, service))
    return {**st[0].counters, **st[0].stats} if st else {}


@pytest.fixture
def free_port() -> Callable[[], int]:
    """A function returning a free TCP port on 127.0.0.1 (call it once per port needed)."""
    return _free_port


@pytest.fixture
def wait_for() -> Callable[..., Any]:
    """wait_for(pred, timeout=5.0): poll until pred() is truthy; never asserts by itself."""
    return _wait_for


class ZenohCfgFactory:
    """Loopback TransportConfigs around one free port: one listener, any number of connectors."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"

    def __call__(self, listen: bool = False, **kw: Any) -> TransportConfig:
        return TransportConfig.loopback(self.port, listen, **kw)


@pytest.fixture
def zenoh_cfg_factory() -> ZenohCfgFactory:
    return ZenohCfgFactory(_free_port())


@pytest.fixture
def zenoh_pair(zenoh_cfg_factory: ZenohCfgFactory) -> Iterator[tuple[Any, Any]]:
    """Two real sessions connected over loopback TCP; a listens, b connects. Both closed afterwards."""
    a = open_session(zenoh_cfg_factory(listen=True))
    b = None
    try:
        b = open_session(zenoh_cfg_factory(listen=False))
        # The connect is asynchronous; wait until b sees a as a peer so the test's first put is not lost.
        if not _wait_for(lambda: list(b.info.peers_zid()), timeout=10.0):
            raise RuntimeError(f"zenoh sessions did not connect on {zenoh_cfg_factory.endpoint}")
        yield a, b
    finally:
        if b is not None:
            b.close()
        a.close()
