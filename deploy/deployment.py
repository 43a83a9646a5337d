"""The deployment file as deploy/ sees it: hosts, which rigs, cameras and servers live on which host, and the
Zenoh topology (DESIGN.md 9). Services read their own sections of the same file themselves; this module
checks only what deploy needs to decide which processes run where, and names file, field and allowed values
when something is wrong.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.deployment import host_wake_latency_us
from common.errors import ConfigError
from common.names import NAME_PATTERN, is_name

ROLES = ("router", "arm", "camera", "recorder", "policy", "operator")
BACKENDS = ("sim", "dynamixel")

# The loopback sim deployment shipped with the repository (`biact up sim`).
SIM_DEPLOYMENT = Path(__file__).with_name("sim.toml")


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    roles: tuple[str, ...]
    arm_cores: tuple[int, ...] = ()
    arm_priority: int = 80
    wake_latency_us: int | None = 0  # PM QoS hold of its real-time services; None: the kernel's default


@dataclass(frozen=True)
class Deployment:
    path: Path
    name: str
    clock: str
    hosts: dict[str, Host]
    rigs: dict[str, dict[str, Any]]  # rig name -> its raw table (host, backend, arms ...)
    cameras: dict[str, dict[str, Any]]
    policy: dict[str, Any] = field(default_factory=dict)
    recorder: dict[str, Any] = field(default_factory=dict)
    zenoh: dict[str, Any] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict)

    def host(self, name: str) -> Host:
        if name not in self.hosts:
            raise ConfigError(str(self.path), "hosts", f"no host named {name!r}", ", ".join(self.hosts))
        return self.hosts[name]

    def router_endpoint(self, host: str) -> str | None:
        return self.zenoh.get("routers", {}).get(host)


def _table(raw: dict[str, Any], name: str, path: Path, required: bool = False) -> dict[str, Any]:
    value = raw.get(name, {})
    if required and name not in raw:
        raise ConfigError(str(path), name, "missing section")
    if not isinstance(value, dict):
        raise ConfigError(str(path), name, f"must be a table, got {type(value).__name__}")
    return value


def _named(tables: dict[str, Any], section: str, path: Path) -> None:
    for key, value in tables.items():
        if not is_name(key):
            raise ConfigError(str(path), f"{section}.{key}", "illegal name", NAME_PATTERN)
        if not isinstance(value, dict):
            raise ConfigError(str(path), f"{section}.{key}", "must be a table")


def _host_ref(table: dict[str, Any], where: str, hosts: dict[str, Host], path: Path) -> None:
    h = table.get("host")
    if h not in hosts:
        raise ConfigError(str(path), f"{where}.host", f"unknown host {h!r}", ", ".join(hosts) or "(no hosts)")


def load_deployment(path: str | Path) -> Deployment:
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(str(path), "(file)", "not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "(syntax)", str(exc)) from exc
    dep = _table(raw, "deployment", path)
    clock = dep.get("clock", "realtime")
    if clock not in ("sim", "realtime"):
        raise ConfigError(str(path), "deployment.clock", f"got {clock!r}", "sim, realtime")
    hosts_raw = _table(raw, "hosts", path, required=True)
    _named(hosts_raw, "hosts", path)
    hosts: dict[str, Host] = {}
    for name, h in hosts_raw.items():
        roles = tuple(h.get("roles", ()))
        bad = [r for r in roles if r not in ROLES]
        if bad:
            raise ConfigError(str(path), f"hosts.{name}.roles", f"unknown role(s) {bad}", ", ".join(ROLES))
        cores = h.get("arm_cores", [])
        if not all(isinstance(c, int) and c >= 0 for c in cores):
            raise ConfigError(str(path), f"hosts.{name}.arm_cores", f"got {cores!r}", "list of CPU numbers")
        prio = h.get("arm_priority", 80)
        if not isinstance(prio, int) or not 1 <= prio <= 99:
            raise ConfigError(str(path), f"hosts.{name}.arm_priority", f"got {prio!r}", "1..99")
        wake = host_wake_latency_us(raw, name, str(path))
        hosts[name] = Host(name, str(h.get("address", "127.0.0.1")), roles, tuple(cores), prio, wake)
    rigs = _table(raw, "rigs", path)
    _named(rigs, "rigs", path)
    for name, r in rigs.items():
        _host_ref(r, f"rigs.{name}", hosts, path)
        if r.get("backend", "sim") not in BACKENDS:
            raise ConfigError(
                str(path), f"rigs.{name}.backend", f"got {r.get('backend')!r}", ", ".join(BACKENDS)
            )
    cameras = _table(raw, "cameras", path)
    _named(cameras, "cameras", path)
    for name, c in cameras.items():
        _host_ref(c, f"cameras.{name}", hosts, path)
        if c.get("rig") not in rigs:
            raise ConfigError(
                str(path), f"cameras.{name}.rig", f"unknown rig {c.get('rig')!r}", ", ".join(rigs)
            )
    policy = _table(raw, "policy", path)
    recorder = _table(raw, "recorder", path)
    for section, table in (("policy", policy), ("recorder", recorder)):
        if table:
            _host_ref(table, section, hosts, path)
    zenoh = _table(raw, "zenoh", path)
    for host in zenoh.get("routers", {}):
        if host not in hosts:
            raise ConfigError(str(path), f"zenoh.routers.{host}", "not a host", ", ".join(hosts))
    return Deployment(
        path, str(dep.get("name", path.stem)), clock, hosts, rigs, cameras, policy, recorder, zenoh, raw
    )
