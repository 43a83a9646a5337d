"""The example deployment files (deploy/*.toml) as each loader reads them: the deployment loader, every
service's own config loader (arm driver, cameras, recorder, policy server), the router's configuration of
every host, and how each role joins on each host. A file a user copies must load, not only parse."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from common.deployment import transport_for_host
from deploy.deployment import load_deployment
from deploy.process_table import expand
from deploy.router import RIGHTS, router_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
FILES = ["sim.toml", "omx-one-pc.toml", "alpha-two-hosts.toml", "sim-two-hosts.toml"]


@pytest.mark.parametrize("name", FILES)
def test_every_loader_reads_the_example(name: str) -> None:
    from policy_server.server import from_deployment
    from services.arm_driver.config import load_driver_config
    from services.camera.config import config_from_deployment
    from services.recorder.main import _from_deployment

    path = DEPLOY / name
    raw = tomllib.loads(path.read_text())
    dep = load_deployment(path)
    for rig in dep.rigs:
        cfg = load_driver_config(path, rig)
        assert cfg.rig.arms and cfg.rig.backend == dep.rigs[rig].get("backend", "sim")
    for cam in dep.cameras:
        assert config_from_deployment(raw, str(path), cam).rig in dep.rigs
    recorders, _ = _from_deployment(raw, str(path), None)
    assert {r.rig for r in recorders} == set(dep.rigs)
    if dep.policy.get("checkpoint"):
        assert from_deployment(raw, str(path)).rigs
    tls = dep.zenoh.get("tls", {}).get("enabled", False)
    for host in dep.hosts:
        if dep.router_endpoint(host):
            rc = router_config(dep, host)
            assert ("access_control" in rc) == dep.zenoh.get("acl", {}).get("enabled", False)
        for role in dep.hosts[host].roles:
            if role in RIGHTS:
                t = transport_for_host(raw, host, str(path), RIGHTS[role].service)
                # TLS on: a client of its own router over loopback; off: a loopback-only peer
                assert t.mode == ("client" if tls else "peer")
                assert all("127.0.0.1" in e or "localhost" in e for e in t.connect + t.listen)


def test_the_alpha_file_is_two_hosts_with_tls_and_acl_on() -> None:
    dep = load_deployment(DEPLOY / "alpha-two-hosts.toml")
    robot = {p.name for p in expand(dep, "robot_pc")}
    gpu = {p.name for p in expand(dep, "gpu_host")}
    assert robot == {"router", "arm_driver_alpha", "camera_overhead", "camera_front", "camera_left_wrist",
                     "camera_right_wrist", "recorder"}
    assert gpu == {"router", "policy_server"}
    assert list(dep.rigs["alpha"]["arms"]) == ["left", "right"]  # both pairs in one driver, one loop
    assert dep.zenoh["tls"]["enabled"] and dep.zenoh["tls"]["mutual"] and dep.zenoh["acl"]["enabled"]
    arm = next(p for p in expand(dep, "robot_pc") if p.name == "arm_driver_alpha")
    assert "services.arm_driver.torque_off" in arm.post_exit  # hardware: torque off after any exit


def test_the_one_pc_file_keeps_everything_on_loopback() -> None:
    dep = load_deployment(DEPLOY / "omx-one-pc.toml")
    assert [h.address for h in dep.hosts.values()] == ["127.0.0.1"]
    assert dep.router_endpoint("robot_pc") == "tcp/127.0.0.1:7447"
    names = {p.name for p in expand(dep, "robot_pc")}
    assert names == {"router", "arm_driver_omx", "camera_overhead", "camera_gripper", "recorder"}
