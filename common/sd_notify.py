"""sd_notify without a dependency: READY=1, WATCHDOG=1, STATUS=..., STOPPING=1 to $NOTIFY_SOCKET (systemd's
Type=notify, or the `biact up` launcher, which hands each child a socket of its own).

A no-op when NOTIFY_SOCKET is unset, so services call it unconditionally. Never raises: a lost heartbeat is
the watchdog's business, not a reason to stop a 1 kHz loop.

`Heartbeat` is for services whose work runs on threads of their own (recorder writer, camera workers, the
policy server's loop): a small thread sends WATCHDOG=1 every half watchdog period for as long as `healthy()`
says the work is still alive, so a service whose worker died or hangs stops pinging and its supervisor
(systemd WatchdogSec=, `biact up`) restarts it.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Callable


class Notifier:
    def __init__(self, path: str | None = None) -> None:
        path = path if path is not None else os.environ.get("NOTIFY_SOCKET", "")
        self.path = "\0" + path[1:] if path.startswith("@") else path  # '@' is the abstract namespace
        self._sock: socket.socket | None = None
        if self.path:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)
            except OSError:
                self._sock = None
        usec = os.environ.get("WATCHDOG_USEC", "")
        # systemd's advice: ping at half the watchdog period
        self.watchdog_s = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 else None

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, state: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(state.encode(), self.path)
            return True
        except OSError:
            return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class Heartbeat:
    """WATCHDOG=1 every half watchdog period while healthy() is true (a no-op without a watchdog)."""

    def __init__(self, notifier: Notifier, healthy: Callable[[], bool] = lambda: True) -> None:
        self.notifier, self.healthy = notifier, healthy
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Heartbeat:
        period = self.notifier.watchdog_s
        if self.notifier.enabled and period:
            self._thread = threading.Thread(target=self._run, args=(period,), name="sd-watchdog", daemon=True)
            self._thread.start()
        return self

    def _run(self, period: float) -> None:
        while not self._stop.wait(period):
            try:
                ok = bool(self.healthy())
            except Exception:  # noqa: BLE001 - a failing health check is an unhealthy service
                ok = False
            if ok:
                self.notifier.watchdog()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self) -> Heartbeat:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
