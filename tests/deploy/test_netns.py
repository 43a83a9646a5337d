"""`biact up netns`: two hosts in their own network namespaces joined by a veth pair, each host's router and
services inside its namespace, the link impaired from the command line, and the namespaces removed on every
way out. These need root and iproute2 (CI's container has both); elsewhere they skip and say why."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from deploy.netns import NS_PREFIX, HostNetwork, NetnsUnavailable, check_available, exec_prefix, reap_stale
from deploy.toml_write import dumps

REPO = Path(__file__).resolve().parents[2]
TWO_HOSTS = REPO / "deploy" / "sim-two-hosts.toml"


def _why_not() -> str | None:
    try:
        check_available()
    except NetnsUnavailable as exc:
        return str(exc)
    return None


WHY_NOT = _why_not()
needs_netns = pytest.mark.skipif(WHY_NOT is not None, reason=f"no network namespaces here: {WHY_NOT}")

PROBE = """
import sys, time, tomllib, json
from common.deployment import transport_for_host
from common.transport import open_session, alive_now
cfg, host, service = sys.argv[1:4]
raw = tomllib.loads(open(cfg).read())
try:
    s = open_session(transport_for_host(raw, host, cfg, service))
except Exception as exc:
    print(json.dumps({"opened": False, "error": str(exc)[:200]})); raise SystemExit(0)
got = []
sub = s.declare_subscriber("biact/omx/arm/main/state", lambda x: got.append(1))
time.sleep(3.0)
print(json.dumps({"opened": True, "blocks": len(got), "alive": alive_now(s, "biact/omx/alive/**")}))
s.close()
"""


def our_namespaces() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {ln.split()[0] for ln in out.splitlines() if ln.startswith(NS_PREFIX)}


def probe(ns: str, cfg: Path, host: str, service: str) -> dict:
    import json

    r = subprocess.run([*exec_prefix(ns), sys.executable, "-c", PROBE, str(cfg), host, service], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.fixture
def two_hosts(tmp_path: Path) -> Path:
    """deploy/sim-two-hosts.toml with this test's certificates and episodes folder."""
    raw = tomllib.loads(TWO_HOSTS.read_text())
    raw["zenoh"]["tls"]["cert_dir"] = str(tmp_path / "certs")
    raw["zenoh"]["tls"]["ca"] = str(tmp_path / "certs" / "ca.pem")
    raw["recorder"]["dir"] = str(tmp_path / "episodes")
    raw["rigs"]["omx"]["task"] = ""  # a bare world starts faster
    cfg = tmp_path / "two.toml"
    cfg.write_text(dumps(raw))
    return cfg


def test_without_ip_it_says_so_in_one_line_and_exits_nonzero(two_hosts: Path, tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "biact", "up", "netns", "--config", str(two_hosts)], cwd=REPO,
                       capture_output=True, text=True, timeout=60, env=dict(os.environ, PATH=str(tmp_path)))
    assert r.returncode != 0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "`ip`" in lines[0], r.stderr


def test_without_root_it_says_so_in_one_line_and_exits_nonzero(
    two_hosts: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from biact.cli import main

    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    monkeypatch.setattr(shutil, "which", lambda name: f"/usr/sbin/{name}")
    assert main(["up", "netns", "--config", str(two_hosts)]) != 0
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "root" in err[0], err


def test_dry_run_names_every_process_in_its_host_namespace(two_hosts: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "biact", "up", "netns", "--config", str(two_hosts), "--dry-run",
                        "--delay-ms", "5", "--jitter-ms", "2"], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    lines = dict(ln.split(": ", 1) for ln in r.stdout.splitlines())
    assert set(lines) >= {"robot:router", "robot:arm_driver_omx", "robot:recorder", "gpu:router",
                          "gpu:link_relay"}
    robot = [v for k, v in lines.items() if k.startswith("robot:")]
    assert all(v.startswith("ip netns exec biact0-robot ") for v in robot)
    # the delay: the robot's router reaches the GPU's through the relay, the GPU's connects to nobody
    assert "--connect tls/10.77.0.3:7448" in lines["robot:router"]
    assert "--connect none" in lines["gpu:router"]
    assert "--delay-ms 5 --jitter-ms 2" in lines["gpu:link_relay"]


@needs_netns
def test_two_hosts_talk_only_router_to_router_and_every_namespace_goes_at_the_end(two_hosts: Path) -> None:
    before = our_namespaces()
    up = subprocess.Popen([sys.executable, "-m", "biact", "up", "netns", "--config", str(two_hosts),
                           "--make-certs", "--only", "robot:router,robot:arm_driver_omx,gpu:router"],
                          cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          start_new_session=True)
    lines: list[str] = []
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end and not any("robot:arm_driver_omx ready" in ln for ln in lines):
            line = up.stdout.readline()
            if not line:
                break
            lines.append(line)
        text = "".join(lines)
        assert "robot:arm_driver_omx ready" in text, text[-3000:]
        ns = dict(re.findall(r"(\w+) [\d.]+ in (biact\d+-\w+)", lines[0]))
        assert set(ns) == {"robot", "gpu"} and set(ns.values()) <= our_namespaces()
        driver_pid = int(re.search(r"started robot:arm_driver_omx \(pid (\d+)\)", text).group(1))
        # the GPU host, as the policy server joins it, hears the robot's state through both routers
        gpu = probe(ns["gpu"], two_hosts, "gpu", "policy")
        assert gpu["opened"] and gpu["blocks"] > 0 and "biact/omx/alive/arm_driver" in gpu["alive"], gpu
        # an operator certificate used on the GPU host (the wrong host) hears nothing
        wrong = probe(ns["gpu"], two_hosts, "gpu", "operator")
        assert not wrong["opened"] or (wrong["blocks"] == 0 and wrong["alive"] == []), wrong
    finally:
        up.send_signal(signal.SIGTERM)
        out, _ = up.communicate(timeout=60)
    text = "".join(lines) + out
    assert up.returncode == 0, text[-3000:]
    assert re.search(r"netns: removed biact\d+-\w+, biact\d+-\w+", text), text[-2000:]
    assert our_namespaces() == before
    assert not Path(f"/proc/{driver_pid}").exists()


@needs_netns
def test_a_sigkilled_run_leaves_namespaces_the_next_run_removes(two_hosts: Path) -> None:
    up = subprocess.Popen([sys.executable, "-m", "biact", "up", "netns", "--config", str(two_hosts),
                           "--make-certs", "--only", "gpu:router"], cwd=REPO, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    first = up.stdout.readline()
    ours = set(re.findall(r"biact\d+-\w+", first))
    assert len(ours) == 2, first
    router = None
    for line in up.stdout:
        m = re.search(r"started gpu:router \(pid (\d+)\)", line)
        if m:
            router = int(m.group(1))
            break
    up.kill()  # SIGKILL: no code of the launcher runs
    up.wait(timeout=30)
    assert ours <= our_namespaces() and router and Path(f"/proc/{router}").exists()
    removed = reap_stale()  # what the next `biact up netns` does first
    assert ours <= set(removed)
    assert not ours & our_namespaces()
    time.sleep(0.5)
    assert not Path(f"/proc/{router}").exists() or "zombie" in Path(f"/proc/{router}/status").read_text()


@needs_netns
@pytest.mark.skipif(shutil.which("iptables") is None, reason="loss needs iptables (make setup installs it)")
def test_loss_drops_that_fraction_between_the_namespaces(two_hosts: Path) -> None:
    from deploy.deployment import load_deployment

    code_rx = ("import socket, sys, time\ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
               "s.bind((sys.argv[1], 9999)); s.settimeout(3.0); n = 0\nprint('ready', flush=True)\n"
               "try:\n    while True:\n        s.recv(100); n += 1\nexcept OSError:\n    pass\nprint(n)\n")
    code_tx = ("import socket, sys, time\ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
               "[(s.sendto(b'x', (sys.argv[1], 9999)), time.sleep(0.002)) for _ in range(400)]\n")
    with HostNetwork(load_deployment(two_hosts)) as net:
        net.set_loss(0.5)
        rules = subprocess.run([*exec_prefix(net.ns["gpu"]), "iptables", "-S", "INPUT"], capture_output=True,
                               text=True).stdout
        assert "--probability 0.5" in rules and "-j DROP" in rules
        rx = subprocess.Popen([*exec_prefix(net.ns["gpu"]), sys.executable, "-c", code_rx,
                               net.addresses["gpu"]], stdout=subprocess.PIPE, text=True)
        assert rx.stdout.readline().strip() == "ready"
        subprocess.run([*exec_prefix(net.ns["robot"]), sys.executable, "-c", code_tx, net.addresses["gpu"]],
                       check=True, timeout=60)
        got = int(rx.communicate(timeout=30)[0].strip())
        net.set_loss(0.0)
        rules = subprocess.run([*exec_prefix(net.ns["gpu"]), "iptables", "-S", "INPUT"], capture_output=True,
                               text=True).stdout
        assert "statistic" not in rules
    assert 120 <= got <= 280, f"{got} of 400 datagrams arrived through a 50 % loss"
