"""What every service reads from a deployment file (deploy/sim.toml format, DESIGN.md 9): whether a file is
one, how a service on host H joins the network, and a rig's table.

`biact up` starts every service with `--config DEPLOYMENT`: the same file for all. A deployment file is
recognised by its [deployment] table; anything else is a service's own TOML. Every service joins the network
by one rule, `transport_for_host`: a peer that connects to its host's router and, with TLS on, presents its
own service certificate (so the ACL can tell the policy server from an operator).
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


def transport_for_host(raw: dict[str, Any], host: str, file: str, service: str) -> TransportConfig:
    """A peer that connects to its host's router (and, with TLS, presents the service's certificate)."""
    if host not in raw.get("hosts", {}):
        raise ConfigError(file, "host", f"unknown host {host!r}", ", ".join(raw.get("hosts", {})) or "none")
    z = raw.get("zenoh", {})
    endpoint = z.get("routers", {}).get(host)
    tls = None
    t = z.get("tls", {})
    if t.get("enabled", False):
        cert_dir = Path(t.get("cert_dir", "deploy/certs"))
        tls = {
            "root_ca_certificate": str(t.get("ca", cert_dir / "ca.pem")),
            "enable_mtls": bool(t.get("mutual", False)),
            "connect_certificate": str(cert_dir / f"{service}.pem"),
            "connect_private_key": str(cert_dir / f"{service}.key"),
        }
    return TransportConfig(
        mode="peer",
        connect=[endpoint] if endpoint else [],
        multicast_scouting=bool(z.get("multicast_scouting", False)),
        tls=tls,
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
