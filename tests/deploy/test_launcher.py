"""The development launcher's supervision on real child processes: restart with growing backoff after a crash,
restart when an sd_notify heartbeat goes stale, clean SIGINT stop."""

from __future__ import annotations

import io

from deploy.launcher import Launcher
from deploy.process_table import Process, ProcessRow

CRASH = "import sys, time; time.sleep(0.1); sys.exit(3)"
STALL = ("from common.sd_notify import Notifier; import time; n = Notifier(); n.ready(); "
         "[time.sleep(0.05) for _ in range(4) if n.watchdog()]; time.sleep(60)")
STEADY = ("from common.sd_notify import Notifier; import time; n = Notifier(); n.ready(); "
          "[(n.watchdog(), time.sleep(0.05)) for _ in range(10**6)]")


def proc(name: str, code: str, watchdog_s: float | None = None) -> Process:
    row = ProcessRow(name, ("python", "-c", code), role="test", notify=watchdog_s is not None,
                     watchdog_s=watchdog_s)
    return Process(name, row, row.argv, None, (), watchdog_s, row.notify, ())


def test_crash_restart_backoff_and_stale_watchdog() -> None:
    out = io.StringIO()
    la = Launcher([proc("crasher", CRASH), proc("staller", STALL, 0.3), proc("steady", STEADY, 0.3)], out=out)
    for c in la.children:
        c.backoff_s = 0.2  # fast backoff for the test; it still doubles
    assert la.run(duration_s=4.0) == 0
    text = out.getvalue()
    by = {c.proc.name: c for c in la.children}
    assert by["crasher"].restarts >= 3
    assert "crasher exited with 3; restart 1 in 0 s" in text  # 0.2 s, printed rounded
    assert by["crasher"].backoff_s > 0.2 * 2 ** 2  # doubled at each crash
    assert "staller: watchdog stale" in text and by["staller"].restarts >= 1
    assert by["steady"].restarts == 0 and "steady ready" in text  # heartbeats keep a child alive
    assert "stopping steady (SIGINT)" in text and text.rstrip().endswith("all stopped")
