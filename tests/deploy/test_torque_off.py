"""A hardware arm driver killed with SIGKILL (no code of its own runs) still leaves every motor's torque off:
the post-exit command of its process row (the launcher runs it; systemd as ExecStopPost=), checked through
the XM430 emulators' side channel."""

from __future__ import annotations

from pathlib import Path

from services.arm_driver.torque_off import torque_after_sigkill


def test_torque_is_off_after_the_driver_is_sigkilled(tmp_path: Path) -> None:
    res = torque_after_sigkill(tmp_path)
    assert res["ok"], res["measured"] + "\n" + (tmp_path / "launcher.log").read_text()[-3000:]
    log = (tmp_path / "launcher.log").read_text()
    assert "arm_driver_omx exited (-9): running" in log and "off, confirmed by [1, 2, 3, 4, 5]" in log
