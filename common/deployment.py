"""What every service reads from a deployment file (deploy/sim.toml format, DESIGN.md 9): whether a file is
one, how a service on host H joins the network, and a rig's table.

`biact up` starts every service with `--config DEPLOYMENT`: the same file for all. A deployment file is
recognised by its [deployment] table; anything else is a service's own TOML. Every service joins the network
by one rule, `transport_for_host`, and always through its own host's router on the loopback interface:

- TLS on: a Zenoh *client* of that router, presenting its own service certificate. A client listens on
  nothing, gossips nothing and links to nothing but its router, so every message to or from a service
  crosses a router and its ACL, and nothing off the host can reach a service directly (issue 12, finding
  8). Peers with no listener and no gossip would give the same links on paper, but a Zenoh 1.x router does
  not forward between two peers attached to it (it takes peers to be meshed), so they would not hear each
  other at all; clients are the role Zenoh routes through a router by design. The cost is one router hop
  between two services on one host (`biact bench zenoh` prints it side by side with a direct link).
- TLS off: nothing is authenticated, so there is nothing for a router to enforce; services stay peers
  that listen on loopback only (`tcp/127.0.0.1:0`) and link directly to the other services of their host by
  gossip (the shortest path for state blocks), while everything between hosts goes router to router,
  because a loopback listener cannot be reached from another host.

Connecting over loopback is also what lets a router's ACL tell a service of its own host from anything
else: deploy/router.py grants a role's rights only on the `lo` interface.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from common.transport import TransportConfig


def read_deployment(path: Path | str | None) -> dict[str, Any] | None:
    """The parsed deployment file, or None when path is not one (or is None)."""
    if path is None:
        return None
    try:
        raw = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(str(path), "<file>", f"cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "<toml>", f"invalid TOML: {exc}") from None
    return raw if isinstance(raw.get("deployment"), dict) else None


# How long a client waits for its router when it starts (the router may start after it, under systemd or
# `biact up`); past it the service exits with the reason and its supervisor restarts it.
CLIENT_CONNECT_TIMEOUT_MS = 60_000
LOOPBACK_V4 = "127.0.0.1"


def split_endpoint(endpoint: str, file: str, where: str) -> tuple[str, str, int]:
    """'tls/10.0.0.2:7447' -> ('tls', '10.0.0.2', 7447); IPv6 in brackets; names the field when malformed."""
    proto, sep, rest = endpoint.partition("/")
    addr, colon, port = rest.rpartition(":")
    if not sep or not colon or not port.isdigit() or not addr or proto not in ("tcp", "tls"):
        raise ConfigError(file, where, f"got {endpoint!r}", "tcp/<address>:<port> or tls/<address>:<port>")
    return proto, addr.strip("[]"), int(port)


def is_loopback(addr: str) -> bool:
    return addr == "localhost" or addr == "::1" or addr.startswith("127.")


def local_router_endpoint(endpoint: str, file: str, where: str) -> str:
    """The endpoint a host's own services use to reach its router: the same port on loopback. deploy/router.py
    listens there too (besides the host address the other hosts' routers connect to)."""
    proto, addr, port = split_endpoint(endpoint, file, where)
    if is_loopback(addr):
        return endpoint
    return f"{proto}/{LOOPBACK_V4}:{port}"


def tls_enabled(raw: dict[str, Any]) -> bool:
    return bool(raw.get("zenoh", {}).get("tls", {}).get("enabled", False))


def transport_for_host(raw: dict[str, Any], host: str, file: str, service: str) -> TransportConfig:
    """How service `service` on host `host` joins: see the module docstring (client of the host's router with
    its own certificate when TLS is on; a loopback-only peer otherwise)."""
    if host not in raw.get("hosts", {}):
        raise ConfigError(file, "host", f"unknown host {host!r}", ", ".join(raw.get("hosts", {})) or "none")
    z = raw.get("zenoh", {})
    endpoint = z.get("routers", {}).get(host)
    local = local_router_endpoint(endpoint, file, f"zenoh.routers.{host}") if endpoint else None
    scouting = bool(z.get("multicast_scouting", False))
    t = z.get("tls", {})
    if not t.get("enabled", False):
        return TransportConfig(
            mode="peer",
            listen=[f"tcp/{LOOPBACK_V4}:0"],
            connect=[local] if local else [],
            multicast_scouting=scouting,
        )
    if local is None:
        raise ConfigError(file, f"zenoh.routers.{host}", "missing: with TLS on every service is a client of "
                          "its host's router, so each host that runs services needs one")
    if not local.startswith("tls/"):
        raise ConfigError(file, f"zenoh.routers.{host}", f"got {endpoint!r}: TLS is enabled",
                          "a tls/<address>:<port> endpoint")
    cert_dir = Path(t.get("cert_dir", "deploy/certs"))
    tls = {
        "root_ca_certificate": str(t.get("ca", cert_dir / "ca.pem")),
        "enable_mtls": bool(t.get("mutual", False)),
        "connect_certificate": str(cert_dir / f"{service}.pem"),
        "connect_private_key": str(cert_dir / f"{service}.key"),
    }
    return TransportConfig(
        mode="client",
        connect=[local],
        multicast_scouting=False,
        tls=tls,
        extra={"connect/timeout_ms": CLIENT_CONNECT_TIMEOUT_MS},
    )


def rig_table(raw: dict[str, Any], rig: str, file: str) -> dict[str, Any]:
    rigs = raw.get("rigs", {})
    if rig not in rigs:
        raise ConfigError(file, f"rigs.{rig}", "no such rig", ", ".join(rigs) or "none")
    return rigs[rig]


WAKE_LATENCY_DEFAULT_US = 0  # a host that says nothing gets the real-time setting (common/realtime.py)


def host_wake_latency_us(raw: dict[str, Any], host: str, file: str) -> int | None:
    """hosts.<host>.wake_latency_us: the PM QoS wake-up latency its real-time services hold (arm driver,
    policy server), or None for -1 (leave the kernel's idle policy alone, e.g. on a battery-powered host)."""
    v = raw.get("hosts", {}).get(host, {}).get("wake_latency_us", WAKE_LATENCY_DEFAULT_US)
    if isinstance(v, bool) or not isinstance(v, int) or v < -1 or v > 1_000_000:
        raise ConfigError(file, f"hosts.{host}.wake_latency_us", f"got {v!r}",
                          "an integer 0..1000000 (µs), or -1 to leave the kernel's default")
    return None if v == -1 else v
