"""Deployment layer: the process table expanded per host, systemd units, and `biact up` starting and stopping
a real router + arm driver (sd_notify READY seen by the launcher, state blocks routed through the router)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from common import keys
from common.errors import ConfigError
from common.messages import JointStateBlock
from common.transport import TransportConfig, TypedSubscriber, open_session
from deploy.deployment import SIM_DEPLOYMENT, load_deployment
from deploy.process_table import expand
from deploy.units import write_units

REPO = Path(__file__).resolve().parents[2]

TWO_HOSTS = """
[deployment]
name = "lab"
clock = "realtime"
[hosts.robot]
address = "10.0.0.2"
roles = ["router", "arm", "camera", "recorder", "operator"]
arm_cores = [2, 3]
arm_priority = 90
[hosts.gpu]
address = "10.0.0.3"
roles = ["router", "policy"]
[zenoh.routers]
robot = "tcp/10.0.0.2:7447"
gpu = "tcp/10.0.0.3:7447"
[rigs.left]
host = "robot"
backend = "dynamixel"
pedal = "/dev/input/event3"
[rigs.left.arms.main]
leader_port = "/dev/ttyUSB0"
follower_port = "/dev/ttyUSB1"
leader_ids = [11, 12, 13, 14, 15]
follower_ids = [1, 2, 3, 4, 5]
[rigs.right]
host = "robot"
backend = "dynamixel"
[rigs.right.arms.main]
leader_ids = [11, 12, 13, 14, 15]
follower_ids = [1, 2, 3, 4, 5]
[cameras.overhead]
rig = "left"
host = "robot"
device = "/dev/video0"
[policy]
host = "gpu"
checkpoint = "runs/ckpt/best"
device = "cuda"
[recorder]
host = "robot"
dir = "/data/episodes"
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_process_table_expands_per_host(tmp_path: Path) -> None:
    cfg = tmp_path / "lab.toml"
    cfg.write_text(TWO_HOSTS)
    dep = load_deployment(cfg)
    robot = {p.name: p for p in expand(dep, "robot")}
    assert set(robot) == {
        "router",
        "arm_driver_left",
        "arm_driver_right",
        "camera_overhead",
        "recorder",
        "operator_left",  # the rig with a pedal gets a console service; the other one does not
    }
    assert robot["operator_left"].argv[-2:] == ("--pedal", "/dev/input/event3")
    assert robot["arm_driver_left"].argv[-2:] == ("--rig", "left")
    assert robot["arm_driver_left"].rt_priority == 90 and robot["arm_driver_left"].cores == (2, 3)
    assert robot["camera_overhead"].rt_priority is None
    gpu = {p.name: p for p in expand(dep, "gpu")}
    assert set(gpu) == {"router", "policy_server"}
    # the policy server reads the deployment file like every service ([policy], its host's transport)
    assert gpu["policy_server"].argv == ("biact", "serve", "--config", str(cfg))
    with pytest.raises(ConfigError, match="hosts"):
        expand(dep, "nosuchhost")
    # a host that opts out of the PM QoS wake-latency hold passes that on to the server it runs
    from policy_server.server import from_deployment

    gpu_roles = 'roles = ["router", "policy"]'
    text = TWO_HOSTS.replace(gpu_roles, gpu_roles + "\nwake_latency_us = -1")
    serve = from_deployment(tomllib.loads(text), "lab.toml")
    assert serve.wake_latency_us is None and serve.rigs == ["left", "right"]
    assert serve.transport.connect == ["tcp/127.0.0.1:7447"]  # its own host's router, on loopback


@pytest.mark.parametrize("bad", ["-2", "true", '"0"', "2000000"])
def test_bad_wake_latency_names_file_field_and_allowed_values(tmp_path: Path, bad: str) -> None:
    cfg = tmp_path / "lab.toml"
    cfg.write_text(TWO_HOSTS.replace("arm_priority = 90", f"arm_priority = 90\nwake_latency_us = {bad}"))
    with pytest.raises(ConfigError) as err:
        load_deployment(cfg)
    msg = str(err.value)
    assert "lab.toml" in msg and "hosts.robot.wake_latency_us" in msg and "-1" in msg


def test_units_carry_services_and_realtime_settings(tmp_path: Path) -> None:
    cfg = tmp_path / "lab.toml"
    cfg.write_text(TWO_HOSTS)
    out = tmp_path / "units"
    written = {p.name for p in write_units(cfg, "robot", out, python="/opt/biact/bin/python", workdir="/opt")}
    assert "biact.target" in written and "biact-arm-driver-left.service" in written
    assert not any("policy" in n for n in written)
    arm = (out / "biact-arm-driver-left.service").read_text()
    for line in (
        "Type=notify",
        "WatchdogSec=2",
        "Restart=on-failure",
        "CPUSchedulingPolicy=fifo",
        "CPUSchedulingPriority=90",
        "CPUAffinity=2 3",
        "KillSignal=SIGINT",
        f"ExecStart=/opt/biact/bin/python -m biact arm-driver --config {cfg.resolve()} --rig left",
    ):
        assert line in arm.splitlines(), line
    cam = (out / "biact-camera-overhead.service").read_text()
    assert "Type=notify" in cam and "WatchdogSec=5" in cam and "CPUSchedulingPolicy" not in cam
    assert "Restart=on-failure" in cam
    router = (out / "biact-router.service").read_text()
    assert "-m deploy.router" in router
    assert "After=network-online.target biact-router.service" in arm
    target = (out / "biact.target").read_text()
    assert "biact-arm-driver-right.service" in target and "biact-recorder.service" in target
    gpu = {p.name for p in write_units(cfg, "gpu", tmp_path / "gpu")}
    assert gpu == {"biact-router.service", "biact-policy-server.service", "biact.target"}


def test_bad_deployment_names_file_field_and_allowed(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(TWO_HOSTS.replace('roles = ["router", "policy"]', 'roles = ["router", "gpu_stuff"]'))
    with pytest.raises(ConfigError) as e:
        load_deployment(cfg)
    assert "hosts.gpu.roles" in str(e.value) and "policy" in str(e.value) and str(cfg) in str(e.value)


def test_up_sim_dry_run_lists_the_loopback_deployment() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "biact", "up", "sim", "--dry-run"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    names = [line.split(":")[0] for line in r.stdout.splitlines()]
    assert names[:2] == ["router", "arm_driver_omx"]
    assert str(SIM_DEPLOYMENT) in r.stdout


def test_up_starts_router_and_driver_and_stops_cleanly(tmp_path: Path, listening) -> None:  # noqa: ANN001
    port = _free_port()
    text = SIM_DEPLOYMENT.read_text().replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    text = text.replace('task = "pick_place"', 'task = ""')  # a bare world starts faster
    cfg = tmp_path / "sim.toml"
    cfg.write_text(text)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "biact",
            "up",
            "--config",
            str(cfg),
            "--host",
            "local",
            "--only",
            "router,arm_driver_omx",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    lines: list[str] = []
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            line = proc.stdout.readline().decode()
            lines.append(line)
            if "arm_driver_omx ready" in line:  # READY=1 over the launcher's NOTIFY_SOCKET
                break
        assert any("arm_driver_omx ready" in x for x in lines), "".join(lines)
        # TLS off: the driver is a peer that listens on loopback only (never Zenoh's default tcp/[::]:0)
        pid = int(re.search(r"started arm_driver_omx \(pid (\d+)\)", "".join(lines)).group(1))
        assert listening(pid) and all(addr == "127.0.0.1" for addr, _ in listening(pid)), listening(pid)
        # the driver is a peer of the router: a client of the router sees its state blocks
        s = open_session(TransportConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            sub = TypedSubscriber(s, keys.state("omx", "main"), JointStateBlock)
            assert sub.recv(timeout=10.0) is not None
        finally:
            s.close()
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        out, _ = proc.communicate(timeout=30)
    text_out = "".join(lines) + out.decode()
    assert proc.returncode == 0, text_out[-3000:]
    assert "all stopped" in text_out
    assert "exited with" not in text_out  # nothing crashed or was restarted
    assert "SIGKILL" not in text_out, text_out[-4000:]  # both children honoured SIGINT
    assert "arm_driver_omx | " in text_out  # prefixed child logs
