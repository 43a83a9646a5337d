"""Zenoh security as a deployment runs it: certificates from deploy/make_certs.sh, the router of
deploy/router.py with mTLS and its default-deny ACL, and every role joining exactly as the services join
(common.deployment.transport_for_host), never as a hand-made client.

Two layers:
- the router's ACL on its own: each role may put only on its own keys (test_acl_*);
- a running deployment (`biact up`: router + sim arm driver), attacked the ways issue 12 found (findings 8
  and 9): a client with no certificate on whatever the driver listens on, a wrong-role service joined the
  project's way, and spoofed presence and status. Nothing of theirs may reach the driver or a reader, and the
  right roles still get through (so the checks can see a delivery when there is one).
"""

from __future__ import annotations

import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import keys
from common.deployment import transport_for_host
from common.errors import ConfigError
from common.messages import ActionChunk, Command, EpisodeEvent, Status, encode
from common.transport import (
    TransportConfig,
    alive_now,
    declare_status,
    declare_token,
    open_session,
    query_status,
    watch_liveliness,
)
from deploy.deployment import load_deployment
from deploy.router import open_router, router_config

RIG, ARM = "omx", "main"
OMX_JOINTS = ["j1", "j2", "j3", "j4", "gripper"]


def secure_toml(cert_dir: Path, port: int, roles: list[str]) -> str:
    return f"""
[deployment]
name = "secure"
clock = "sim"
[hosts.local]
address = "127.0.0.1"
roles = {roles!r}
[zenoh.routers]
local = "tls/localhost:{port}"
[zenoh.tls]
enabled = true
mutual = true
ca = "{cert_dir}/ca.pem"
cert_dir = "{cert_dir}"
[zenoh.acl]
enabled = true
[rigs.{RIG}]
host = "local"
robot = "omx"
backend = "sim"
task = ""
operator = "none"
[rigs.{RIG}.arms.{ARM}]
""".replace("'", '"')


def join(cfg: Path, service: str, host: str = "local"):  # noqa: ANN201
    """A session opened the way service `service` opens its own: from the deployment file."""
    raw = tomllib.loads(cfg.read_text())
    return open_session(transport_for_host(raw, host, str(cfg), service))


def chunk_msg() -> ActionChunk:
    now = time.time_ns()
    return ActionChunk(rig=RIG, arm=ARM, joints=OMX_JOINTS, model="probe", obs_t_ns=now, t0_ns=now,
                       ref=np.zeros((10, 3, 5)))


# ------------------------------------------------------------------------------------------------ the ACL


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def router_only(cert_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A router with mTLS and the ACL for a host that runs every role; the deployment file's path."""
    cfg = tmp_path_factory.mktemp("acl") / "dep.toml"
    cfg.write_text(secure_toml(cert_dir, _free_port(),
                               ["router", "arm", "camera", "recorder", "policy", "operator"]))
    router = open_router(router_config(load_deployment(cfg), "local"))
    yield cfg
    router.close()


def test_acl_lets_only_the_right_role_put_on_each_key(router_only: Path) -> None:
    cfg = router_only
    sessions = {s: join(cfg, s) for s in ("recorder", "policy", "operator", "arm_driver", "camera")}
    got: list[bytes] = []
    sub = sessions["recorder"].declare_subscriber("biact/**", lambda s: got.append(s.payload.to_bytes()))
    try:
        time.sleep(1.0)
        attempts = (
            ("operator", "biact/r/arm/a/chunk", b"operator-chunk"),
            ("policy", "biact/r/arm/a/chunk", b"policy-chunk"),
            ("camera", "biact/r/arm/a/chunk", b"camera-chunk"),
            ("policy", "biact/r/cmd", b"policy-cmd"),
            ("operator", "biact/r/cmd", b"operator-cmd"),
            ("camera", "biact/r/episode", b"camera-episode"),
            ("operator", "biact/r/episode", b"operator-episode"),
            ("arm_driver", "biact/r/arm/a/state", b"driver-state"),
            ("arm_driver", "biact/r/arm/a/chunk", b"driver-chunk"),
            ("policy", "biact/r/arm/a/state", b"policy-state"),
            ("camera", "biact/r/camera/c", b"camera-frame"),
            ("operator", "biact/r/camera/c", b"operator-frame"),
            ("camera", "biact/r/**", b"camera-wildcard"),
        )
        for service, key, tag in attempts:
            sessions[service].put(key, tag)
        want = sorted([b"policy-chunk", b"operator-cmd", b"operator-episode", b"driver-state",
                       b"camera-frame"])
        end = time.monotonic() + 5
        while len(got) < len(want) and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.3)
        assert sorted(got) == want
    finally:
        sub.undeclare()
        for s in sessions.values():
            s.close()


def test_acl_without_mtls_is_refused(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("""
[hosts.local]
roles = ["router"]
[zenoh.routers]
local = "tcp/127.0.0.1:7447"
[zenoh.acl]
enabled = true
""")
    with pytest.raises(ConfigError, match="zenoh.acl.enabled"):
        router_config(load_deployment(cfg), "local")


# ------------------------------------------------------------------------- a running secure deployment


@pytest.fixture(scope="module")
def secure_up(cert_dir: Path, tmp_path_factory: pytest.TempPathFactory,
              up_module: Callable[..., Any]) -> Iterator[dict[str, Any]]:
    """`biact up` of a secure one-host deployment (router + sim arm driver), ready, and a reader joined as
    the recorder joins."""
    port = _free_port()
    cfg = tmp_path_factory.mktemp("secure") / "dep.toml"
    # every role lives on this host (so each may join it), but only the router and the driver run
    cfg.write_text(secure_toml(cert_dir, port, ["router", "arm", "camera", "recorder", "policy", "operator"]))
    up = up_module(cfg, "--only", "router,arm_driver_omx")
    up.wait_for("arm_driver_omx ready")
    reader = join(cfg, "recorder")
    try:
        yield {"config": cfg, "port": port, "reader": reader, "driver_pid": up.pid_of("arm_driver_omx"),
               "up": up}
    finally:
        reader.close()


def driver_counters(reader: Any) -> dict[str, int]:
    """The arm driver's status counters, queried by a reader (the recorder's role)."""
    for _ in range(10):
        found = query_status(reader, keys.status(RIG, "arm_driver"), timeout=3.0)
        if found:
            return dict(found[0].counters)
        time.sleep(0.5)
    raise AssertionError("the arm driver answers no status query")


def delivered(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    """Samples that reached the driver's chunk, command and episode subscribers between two status reads."""
    names = (f"chunk.{ARM}.received", "cmd.received", "episode.received")
    return {n: after.get(n, 0) - before.get(n, 0) for n in names if after.get(n, 0) != before.get(n, 0)}


def test_no_certificate_client_gets_nothing_to_the_driver(secure_up: dict[str, Any],
                                                         listening: Callable[[int], list]) -> None:
    """Finding 8: the driver listened on plaintext tcp/[::]:<port>, and a client with no certificate put a
    chunk the driver received. Try every port the driver listens on, and the router's TLS port, in plain
    TCP."""
    reader = secure_up["reader"]
    before = driver_counters(reader)
    ports = [p for _, p in listening(secure_up["driver_pid"])] + [secure_up["port"]]
    opened = []
    for port in ports:
        try:
            s = open_session(TransportConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
        except Exception:  # noqa: BLE001 - a refused connection is the expected outcome
            continue
        opened.append(s)
        s.put(keys.chunk(RIG, ARM), encode(chunk_msg()))
        s.put(keys.cmd(RIG), encode(Command(rig=RIG, mode="hold", reason="no certificate")))
    time.sleep(1.5)
    got = delivered(before, driver_counters(reader))
    for s in opened:
        s.close()
    assert got == {}, f"a client without a certificate reached the driver through ports {ports}: {got}"
    # and nothing is there to try: with TLS on a service listens on no port at all
    assert listening(secure_up["driver_pid"]) == []


def test_wrong_role_service_gets_nothing_through_and_the_right_roles_do(secure_up: dict[str, Any]) -> None:
    """Finding 8: a camera-role service joined the project's way got a direct link to the arm driver by
    gossip and its chunk was received. Here it puts a chunk, a command and an episode event; none may reach
    the driver. Then the policy and the operator put the same: theirs must."""
    cfg, reader = secure_up["config"], secure_up["reader"]
    camera = join(cfg, "camera")
    try:
        time.sleep(2.0)  # time for any gossip link to form
        before = driver_counters(reader)
        camera.put(keys.chunk(RIG, ARM), encode(chunk_msg()))
        camera.put(keys.cmd(RIG), encode(Command(rig=RIG, mode="hold", reason="camera")))
        camera.put(keys.episode(RIG), encode(EpisodeEvent(rig=RIG, event="mark", episode="x", task="t")))
        time.sleep(1.5)
        assert delivered(before, driver_counters(reader)) == {}, "a camera-role service reached the driver"
    finally:
        camera.close()
    policy, operator = join(cfg, "policy"), join(cfg, "operator")
    try:
        time.sleep(1.0)
        before = driver_counters(reader)
        policy.put(keys.chunk(RIG, ARM), encode(chunk_msg()))
        operator.put(keys.cmd(RIG), encode(Command(rig=RIG, mode="hold", reason="operator")))
        end = time.monotonic() + 5
        while len(got := delivered(before, driver_counters(reader))) < 2 and time.monotonic() < end:
            time.sleep(0.3)
        assert got == {f"chunk.{ARM}.received": 1, "cmd.received": 1}
    finally:
        policy.close()
        operator.close()


def test_spoofed_presence_and_status_are_not_seen(secure_up: dict[str, Any]) -> None:
    """Finding 9: any role could declare biact/<rig>/alive/<service> (and the wildcard alive/*) and a status
    queryable for another service, and readers took them for real. A camera-role service spoofs the policy
    server's token, a wildcard token and its status; a reader sees none of it, and sees the real ones."""
    cfg, reader = secure_up["config"], secure_up["reader"]
    events: list[tuple[str, bool]] = []
    watcher = watch_liveliness(reader, keys.alive(RIG, "policy"), lambda k, a: events.append((k, a)))
    camera = join(cfg, "camera")
    fake = Status(service="policy", rig=RIG, state="serving")
    try:
        tokens = [declare_token(camera, keys.alive(RIG, "policy")),
                  declare_token(camera, f"biact/{RIG}/alive/*")]
        spoof = declare_status(camera, keys.status(RIG, "policy"), lambda: fake)
        time.sleep(2.0)
        assert alive_now(reader, keys.alive(RIG, "policy")) == []
        assert sorted(alive_now(reader, f"biact/{RIG}/alive/**")) == [keys.alive(RIG, "arm_driver")]
        assert query_status(reader, keys.status(RIG, "policy"), timeout=2.0) == []
        assert events == []
        spoof.undeclare()
        for t in tokens:
            t.undeclare()
    finally:
        camera.close()
    policy = join(cfg, "policy")
    try:
        real_token = declare_token(policy, keys.alive(RIG, "policy"))
        real = declare_status(policy, keys.status(RIG, "policy"), lambda: fake)
        end = time.monotonic() + 10
        while not (seen := alive_now(reader, keys.alive(RIG, "policy"))) and time.monotonic() < end:
            time.sleep(0.2)
        assert seen == [keys.alive(RIG, "policy")]
        while not (answered := query_status(reader, keys.status(RIG, "policy"))) and time.monotonic() < end:
            time.sleep(0.2)
        assert [s.service for s in answered] == ["policy"]
        assert (keys.alive(RIG, "policy"), True) in events
        real.undeclare()
        real_token.undeclare()
    finally:
        policy.close()
        watcher.undeclare()
