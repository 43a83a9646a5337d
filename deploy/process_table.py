"""Every process a biact deployment runs, in one table (openpilot's process_config.py shape).

Both `biact up` (deploy/launcher.py) and `biact deploy units` (deploy/units.py) read PROCESSES and nothing
else to decide what runs on a host. A row names the process, the command it runs (a `biact` subcommand or a
python module), the host role that runs it, how it multiplies (once per host, per rig, per camera), a tiny
predicate for when it runs, its realtime priority and its watchdog. `expand()` turns rows into concrete
processes for one host.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from common.deployment import WAKE_LATENCY_DEFAULT_US
from deploy.deployment import Deployment, Host

# ---- when a row runs: tiny named predicates over (deployment, host, instance table) ----
Predicate = Callable[[Deployment, Host, dict], bool]


def always(dep: Deployment, host: Host, item: dict) -> bool:
    return True


def has_checkpoint(dep: Deployment, host: Host, item: dict) -> bool:
    return bool(dep.policy.get("checkpoint"))


def has_recorder_dir(dep: Deployment, host: Host, item: dict) -> bool:
    return bool(dep.recorder.get("dir"))


def has_router(dep: Deployment, host: Host, item: dict) -> bool:
    return dep.router_endpoint(host.name) is not None


def interactive(dep: Deployment, host: Host, item: dict) -> bool:
    """Operator consoles read keys or a pedal: only when the host asks for them (role 'operator')."""
    return "operator" in host.roles


@dataclass(frozen=True)
class ProcessRow:
    name: str  # template: {rig} / {camera} are filled in per instance
    argv: tuple[str, ...]  # after the launcher prefix; "biact" means the biact CLI of this install
    role: str  # host role that runs it
    per: str = "host"  # "host" | "rig" | "camera"
    when: Predicate = always
    rt_priority: int | None = None  # None: normal scheduling; "host" priority for arm rows (see expand)
    watchdog_s: float | None = None  # systemd WatchdogSec and the launcher's stale-heartbeat restart
    notify: bool = False  # the service sends sd_notify READY/WATCHDOG (Type=notify)
    after: tuple[str, ...] = ()  # row names (un-templated) it starts after


PROCESSES: tuple[ProcessRow, ...] = (
    ProcessRow(
        "router",
        ("python", "-m", "deploy.router", "--config", "{config}", "--host", "{host}"),
        role="router",
        when=has_router,
    ),
    ProcessRow(
        "arm_driver_{rig}",
        ("biact", "arm-driver", "--config", "{config}", "--rig", "{rig}"),
        role="arm",
        per="rig",
        rt_priority=80,
        watchdog_s=2.0,
        notify=True,
        after=("router",),
    ),
    ProcessRow(
        "camera_{camera}",
        ("biact", "camera", "--config", "{config}", "--camera", "{camera}"),
        role="camera",
        per="camera",
        after=("router",),
    ),
    ProcessRow(
        "recorder",
        ("biact", "record", "--config", "{config}"),
        role="recorder",
        when=has_recorder_dir,
        after=("router",),
    ),
    ProcessRow(
        # The policy server takes its own serve.toml or flags, not the deployment file: filled from [policy].
        "policy_server",
        (
            "biact",
            "serve",
            "--checkpoint",
            "{checkpoint}",
            "--device",
            "{device}",
            "{rig_args}",
            "{connect_args}",
            "{wake_args}",
        ),
        role="policy",
        when=has_checkpoint,
        after=("router",),
    ),
    ProcessRow(
        "operator_{rig}",
        ("biact", "operator", "--config", "{config}", "--rig", "{rig}"),
        role="operator",
        per="rig",
        when=interactive,
        after=("router",),
    ),
)


@dataclass(frozen=True)
class Process:
    """One concrete process of one host."""

    name: str
    row: ProcessRow
    argv: tuple[str, ...]  # templated, still starting with "biact" or "python"
    rt_priority: int | None
    cores: tuple[int, ...]
    watchdog_s: float | None
    notify: bool
    after: tuple[str, ...]


def _instances(row: ProcessRow, dep: Deployment, host: Host) -> list[tuple[dict, dict[str, str]]]:
    if row.per == "rig":
        return [(t, {"rig": n}) for n, t in dep.rigs.items() if t.get("host") == host.name]
    if row.per == "camera":
        return [
            (t, {"camera": n, "rig": t.get("rig", "")})
            for n, t in dep.cameras.items()
            if t.get("host") == host.name
        ]
    section = {"policy": dep.policy, "recorder": dep.recorder}.get(row.role)
    if section is not None and section.get("host") != host.name:
        return []
    return [({}, {})]


def _argv(template: tuple[str, ...], fill: dict[str, str], dep: Deployment, host: Host) -> tuple[str, ...]:
    """Fill a row's argv; "{rig_args}" becomes --rig R per rig the policy serves, "{connect_args}"
    --connect to this host's router (nothing without one), "{wake_args}" the host's wake-latency hold when it
    is not the default (the server's flags, unlike the arm driver, do not come from the deployment file)."""
    out: list[str] = []
    for a in template:
        if a == "{rig_args}":
            for r in dep.policy.get("rigs", list(dep.rigs)):
                out += ["--rig", str(r)]
        elif a == "{connect_args}":
            ep = dep.router_endpoint(host.name)
            out += ["--connect", ep] if ep else []
        elif a == "{wake_args}":
            if host.wake_latency_us != WAKE_LATENCY_DEFAULT_US:
                us = -1 if host.wake_latency_us is None else host.wake_latency_us
                out += ["--wake-latency-us", str(us)]
        else:
            out.append(a.format(**fill))
    return tuple(out)


def expand(dep: Deployment, host_name: str, config_path: str | None = None) -> list[Process]:
    """The processes of one host, in table order (which is start order)."""
    host = dep.host(host_name)
    config = config_path or str(dep.path)
    out: list[Process] = []
    for row in PROCESSES:
        if row.role not in host.roles:
            continue
        for item, names in _instances(row, dep, host):
            if not row.when(dep, host, item):
                continue
            fill = {
                "config": config,
                "host": host.name,
                "checkpoint": str(dep.policy.get("checkpoint", "")),
                "device": str(dep.policy.get("device", "cpu")),
                **names,
            }
            name = row.name.format(**fill)
            argv = _argv(row.argv, fill, dep, host)
            rt = host.arm_priority if row.rt_priority is not None and row.role == "arm" else row.rt_priority
            cores = host.arm_cores if row.role == "arm" else ()
            out.append(Process(name, row, argv, rt, cores, row.watchdog_s, row.notify, row.after))
    return out
