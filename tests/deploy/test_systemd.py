"""systemd for real: the units `biact deploy units` writes for both hosts of deploy/alpha-two-hosts.toml pass
`systemd-analyze verify`, and every service that its unit declares Type=notify sends READY=1 and then
WATCHDOG=1 pings to the socket systemd would give it (a socket of the test's, as NOTIFY_SOCKET)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from deploy.deployment import load_deployment
from deploy.process_table import expand
from deploy.units import write_units

REPO = Path(__file__).resolve().parents[2]
ALPHA = REPO / "deploy" / "alpha-two-hosts.toml"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="needs systemd-analyze (make setup installs systemd where it is missing)")
@pytest.mark.parametrize("host", ["robot_pc", "gpu_host"])
def test_units_of_both_hosts_pass_systemd_analyze_verify(tmp_path: Path, host: str) -> None:
    written = write_units(ALPHA, host, tmp_path, workdir=str(REPO))
    units = sorted(str(p) for p in written)
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", *units], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not r.stderr.strip(), r.stderr  # verify prints every problem it finds, warnings included
    text = {p.name: p.read_text() for p in written}
    if host == "robot_pc":
        arm = text["biact-arm-driver-alpha.service"]
        assert "ExecStopPost=" in arm and "services.arm_driver.torque_off" in arm  # torque off after a kill
        assert all("Type=notify" in t for n, t in text.items() if n.endswith(".service"))
    else:
        assert "TimeoutStartSec=300" in text["biact-policy-server.service"]  # READY after the model is warm


def test_a_broken_unit_fails_verify(tmp_path: Path) -> None:
    """The check above can fail: a unit with an unknown Type and a missing program does."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("needs systemd-analyze (make setup installs systemd where it is missing)")
    bad = tmp_path / "biact-bad.service"
    bad.write_text("[Service]\nType=bogus\nExecStart=/nonexistent/python -m biact\n")
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode != 0 or r.stderr.strip()


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny Bi-ACT checkpoint for the omx rig's two sim cameras (synthetic episodes: only to serve)."""
    import torch

    from policy_server.synthetic import make_episodes
    from policy_server.train import TrainConfig, train

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("ckpt") / "tiny"
    return train(TrainConfig(data=make_episodes(2, steps=40, image_size=(32, 56)), out=out, preset="tiny",
                             steps=2, image_size=(32, 56), progress=False, val_fraction=0.0,
                             overrides={"chunk_size": 10}))


def test_every_notify_service_sends_ready_then_watchdog_pings(tmp_path: Path, tiny_checkpoint: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim = (REPO / "deploy" / "sim.toml").read_text()
    sim = sim.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    sim = sim.replace('task = "pick_place"', 'task = ""')
    sim = sim.replace('checkpoint = ""', f'checkpoint = "{tiny_checkpoint}"')
    sim = sim.replace('dir = "runs/episodes"', f'dir = "{tmp_path / "episodes"}"')
    cfg = tmp_path / "sim.toml"
    cfg.write_text(sim)
    procs = [p for p in expand(load_deployment(cfg), "local", str(cfg)) if p.notify]
    names = {p.name for p in procs}
    assert {"router", "arm_driver_omx", "camera_overhead", "recorder", "policy_server"} <= names
    from deploy.launcher import command_line

    socks: dict[str, socket.socket] = {}
    children: dict[str, subprocess.Popen] = {}
    got: dict[str, list[str]] = {}
    try:
        for p in procs:
            path = str(tmp_path / f"{p.name}.sock")
            sk = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            sk.bind(path)
            sk.setblocking(False)
            socks[p.name], got[p.name] = sk, []
            env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="1000000", PYTHONUNBUFFERED="1",
                       OMP_NUM_THREADS="1")
            children[p.name] = subprocess.Popen(command_line(p), cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                                                stderr=subprocess.PIPE, start_new_session=True)

        def done(name: str) -> bool:
            items = got[name]
            return "READY=1" in items and items[items.index("READY=1"):].count("WATCHDOG=1") >= 2

        end = time.monotonic() + 240
        while time.monotonic() < end and not all(done(n) for n in got):
            for name, sk in socks.items():
                while True:
                    try:
                        got[name] += sk.recv(4096).decode().split("\n")
                    except BlockingIOError:
                        break
            dead = [n for n, c in children.items() if c.poll() is not None]
            assert not dead, {n: children[n].stderr.read().decode()[-2000:] for n in dead}
            time.sleep(0.1)
        missing = {n: sorted(set(v)) for n, v in got.items() if not done(n)}
        assert not missing, f"no READY=1 then two WATCHDOG=1 from: {missing}"
    finally:
        for c in children.values():
            if c.poll() is None:
                c.send_signal(2)
        for c in children.values():
            try:
                c.wait(timeout=20)
            except subprocess.TimeoutExpired:
                c.kill()
        for sk in socks.values():
            sk.close()
