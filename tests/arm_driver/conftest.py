"""Fixtures for the arm-driver tests: a real `biact arm-driver` process (sim backend, real MuJoCo) on a free
loopback port, and a Zenoh session in the test process connected to it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.transport import TransportConfig, open_session
from tests.conftest import die_with_test

REPO = Path(__file__).resolve().parents[2]


def driver_toml(
    path: Path, *, pace: str = "realtime", timeout_s: float = 0.2, task: str = "pick_place"
) -> Path:
    """A one-rig sim deployment like deploy/sim.toml, with settings a test wants."""
    path.write_text(f"""
[deployment]
name = "test"
clock = "sim"
[hosts.local]
roles = ["arm"]
[rigs.omx]
host = "local"
robot = "omx"
backend = "sim"
task = "{task}"
pace = "{pace}"
operator = "scripted"
world_rate_hz = 50
[rigs.omx.chunks]
timeout_s = {timeout_s}
blend_s = 0.02
[rigs.omx.arms.main]
""")
    return path


class DriverProcess:
    def __init__(self, config: Path, port: int, *extra: str) -> None:
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        argv = [
            sys.executable,
            "-m",
            "biact",
            "arm-driver",
            "--config",
            str(config),
            "--rig",
            "omx",
            "--listen",
            self.endpoint,
            *extra,
        ]
        self.log = open(config.with_suffix(".log"), "w+b")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            argv,
            cwd=REPO,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            preexec_fn=die_with_test,
        )

    def output(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read().decode(errors="replace")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def driver_proc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DriverProcess]:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = driver_toml(tmp_path_factory.mktemp("driver") / "deploy.toml")
    d = DriverProcess(cfg, port)
    yield d
    code = d.stop()
    assert code == 0, d.output()[-3000:]


@pytest.fixture(scope="module")
def session(driver_proc: DriverProcess) -> Iterator[object]:
    s = open_session(TransportConfig(connect=[driver_proc.endpoint]))
    time.sleep(0.2)
    yield s
    s.close()
