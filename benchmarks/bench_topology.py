"""State-block latency on one host for the ways a deployment's services can join (common/deployment.py),
side by side in one run: the part of `biact bench zenoh` that compares topologies.

- direct: two peers linked to each other (TLS off: services are loopback-only peers and link directly);
- router: publisher and subscriber are clients of one router (what TLS on does, here without TLS);
- router + mTLS: the same over TLS with client certificates and the router's ACL, exactly as a secure
  deployment runs (certificates from deploy/make_certs.sh).
Each topology runs in fresh processes (a router process, a subscriber process, the publisher here), in
rounds A B C A B C so a slow minute of the VM does not land on one topology only. The publisher stamps each
typed JointStateBlock with CLOCK_MONOTONIC; the subscriber decodes it and takes receive - send.
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
import socket
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

KEY = "biact/rig1/arm/left/state"  # the rig and arm of bench_codec's sample block: subscribers check them
REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _router_main(cfg: dict[str, Any], conn: Any) -> None:
    from deploy.router import open_router

    r = open_router(cfg)
    conn.send("ready")
    conn.recv()
    r.close()


def _sub_main(tc: dict[str, Any], conn: Any) -> None:
    from common.messages import JointStateBlock
    from common.transport import TransportConfig, TypedSubscriber, open_session

    lat: list[float] = []
    s = open_session(TransportConfig(**tc))
    sub = TypedSubscriber(s, KEY, JointStateBlock,
                          on_message=lambda m, k: lat.append((time.monotonic_ns() - m.t_ns) / 1e3))
    conn.send("ready")
    conn.recv()
    time.sleep(0.3)
    conn.send(lat)
    sub.undeclare()
    s.close()


def _secure_files(tmp: Path) -> Path | None:
    if shutil.which("openssl") is None:
        return None
    certs = tmp / "certs"
    subprocess.run([str(REPO / "deploy" / "make_certs.sh"), str(certs), "router", "arm_driver", "recorder"],
                   check=True, capture_output=True, timeout=120)
    return certs


def _configs(topology: str, certs: Path | None) -> tuple[dict | None, dict, dict]:
    """(router config or None, publisher TransportConfig kwargs, subscriber kwargs)."""
    port = _free_port()
    if topology == "direct":
        ep = f"tcp/127.0.0.1:{port}"
        return None, {"listen": [ep]}, {"connect": [ep]}
    if topology == "router":
        ep = f"tcp/127.0.0.1:{port}"
        router = {"mode": "router", "listen/endpoints": [ep], "scouting/multicast/enabled": False}
        return router, {"mode": "client", "connect": [ep]}, {"mode": "client", "connect": [ep]}
    # router + mTLS + ACL, from a deployment file as a secure deployment has it
    import tomllib

    from common.deployment import transport_for_host
    from deploy.deployment import load_deployment
    from deploy.router import router_config

    assert certs is not None
    cfg = certs.parent / f"dep{port}.toml"
    cfg.write_text(f"""
[hosts.local]
address = "127.0.0.1"
roles = ["router", "arm", "recorder"]
[zenoh.routers]
local = "tls/127.0.0.1:{port}"
[zenoh.tls]
enabled = true
mutual = true
ca = "{certs}/ca.pem"
cert_dir = "{certs}"
[zenoh.acl]
enabled = true
""")
    raw = tomllib.loads(cfg.read_text())

    def kw(service: str) -> dict:
        t = transport_for_host(raw, "local", str(cfg), service)
        return {"mode": t.mode, "connect": t.connect, "tls": t.tls, "extra": t.extra}

    return router_config(load_deployment(cfg), "local"), kw("arm_driver"), kw("recorder")


def measure(topology: str, seconds: float, certs: Path | None, rate_hz: float = 100.0) -> list[float]:
    from benchmarks.bench_codec import sample_messages
    from common.realtime import RateKeeper
    from common.transport import TransportConfig, TypedPublisher, open_session

    ctx = mp.get_context("spawn")
    router_cfg, pub_kw, sub_kw = _configs(topology, certs)
    rp = rconn = None
    if router_cfg is not None:
        rconn, child = ctx.Pipe()
        rp = ctx.Process(target=_router_main, args=(router_cfg, child), daemon=True)
        rp.start()
        if not rconn.poll(60) or rconn.recv() != "ready":
            raise RuntimeError("router did not start")
    session = sp = None
    try:
        if topology == "direct":  # the listener first, the subscriber connects to it
            session = open_session(TransportConfig(**pub_kw))
        sconn, child = ctx.Pipe()
        sp = ctx.Process(target=_sub_main, args=(sub_kw, child), daemon=True)
        sp.start()
        if not sconn.poll(60) or sconn.recv() != "ready":
            raise RuntimeError("subscriber did not start")
        if session is None:
            session = open_session(TransportConfig(**pub_kw))
        pub = TypedPublisher(session, KEY)
        end = time.monotonic() + 30
        while not pub.matching and time.monotonic() < end:
            time.sleep(0.01)
        time.sleep(0.3)
        block = sample_messages(5)["JointStateBlock"]
        rk = RateKeeper(rate_hz)
        for _ in range(int(seconds * rate_hz)):
            rk.keep_time()
            block.t_ns = time.monotonic_ns()
            pub.put(block)
        sconn.send("stop")
        return sconn.recv() if sconn.poll(30) else []
    finally:
        if session is not None:
            session.close()
        if sp is not None:
            sp.join(10)
        if rp is not None and rconn is not None:
            rconn.send("stop")
            rp.join(10)


def compare(seconds: float = 5.0, rounds: int = 2) -> list[tuple[str, float, float, int, int]]:
    """(topology, median µs, p90 µs, received, sent) per topology, pooled over the rounds."""
    with tempfile.TemporaryDirectory(prefix="biact-topo-") as tmp:
        certs = _secure_files(Path(tmp))
        topologies = ["direct", "router"] + (["router + mTLS + ACL"] if certs else [])
        lat: dict[str, list[float]] = {t: [] for t in topologies}
        sent = {t: 0 for t in topologies}
        for _ in range(rounds):
            for t in topologies:
                lat[t] += measure(t if t in ("direct", "router") else "secure", seconds, certs)
                sent[t] += int(seconds * 100)
    out = []
    for t in topologies:
        v = sorted(lat[t])
        nan = float("nan")
        med, p90 = (statistics.median(v), v[int(0.9 * len(v))]) if v else (nan, nan)
        out.append((t, med, p90, len(v), sent[t]))
    return out
