"""Every process a biact deployment runs, in one table (openpilot's process_config.py shape).

Both `biact up` (deploy/launcher.py) and `biact deploy units` (deploy/units.py) read PROCESSES and nothing
else to decide what runs on a host. A row names the process, the command it runs (a `biact` subcommand or a
python module), the host role that runs it, how it multiplies (once per host, per rig, per camera), a tiny
predicate for when it runs, its realtime priority and its watchdog, and a command to run after it exits
(however it exited: torque off after a hardware arm driver). `expand()` turns rows into concrete processes
for one host.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from deploy.deployment import Deployment, Host

# ---- when a row runs: tiny named predicates over (deployment, host, instance table) ----
Predicate = Callable[[Deployment, Host, dict], bool]


def always(dep: Deployment, host: Host, item: dict) -> bool:
    return True


def has_checkpoint(dep: Deployment, host: Host, item: dict) -> bool:
    return bool(dep.policy.get("checkpoint"))


def has_recorder_dir(dep: Deployment, host: Host, item: dict) -> bool:
    return bool(dep.recorder.get("dir"))


def is_hardware(dep: Deployment, host: Host, item: dict) -> bool:
    return item.get("backend", "sim") == "dynamixel"


def has_router(dep: Deployment, host: Host, item: dict) -> bool:
    return dep.router_endpoint(host.name) is not None


def has_pedal(dep: Deployment, host: Host, item: dict) -> bool:
    """An operator console runs as a service only for a rig with a foot pedal: keys need a terminal, which
    neither `biact up` nor systemd gives a service (run `biact operator` by hand in one). The host's
    'operator' role still grants operator rights (commands, episode events) to sessions of that host."""
    return bool(item.get("pedal"))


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
    start_timeout_s: float = 30.0  # systemd TimeoutStartSec=: how long READY may take
    after: tuple[str, ...] = ()  # row names (un-templated) it starts after
    # run after the process exits, however it exited (systemd ExecStopPost=, the launcher likewise)
    post_exit: tuple[str, ...] = ()
    post_exit_when: Predicate = always


PROCESSES: tuple[ProcessRow, ...] = (
    ProcessRow(
        "router",
        ("python", "-m", "deploy.router", "--config", "{config}", "--host", "{host}"),
        role="router",
        when=has_router,
        watchdog_s=2.0,
        notify=True,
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
        # a SIGKILLed or crashed driver runs no code of its own: its motors' torque goes off from outside
        post_exit=("python", "-m", "services.arm_driver.torque_off", "--config", "{config}",
                   "--rig", "{rig}"),
        post_exit_when=is_hardware,
    ),
    ProcessRow(
        "camera_{camera}",
        ("biact", "camera", "--config", "{config}", "--camera", "{camera}"),
        role="camera",
        per="camera",
        watchdog_s=5.0,
        notify=True,
        after=("router",),
    ),
    ProcessRow(
        "recorder",
        ("biact", "record", "--config", "{config}"),
        role="recorder",
        when=has_recorder_dir,
        watchdog_s=5.0,
        notify=True,
        after=("router",),
    ),
    ProcessRow(
        # From the deployment file like every service: [policy] names checkpoint, device and rigs, and the
        # file says how its host joins (with TLS, as a client presenting the `policy` certificate).
        "policy_server",
        ("biact", "serve", "--config", "{config}"),
        role="policy",
        when=has_checkpoint,
        watchdog_s=10.0,
        notify=True,
        start_timeout_s=300.0,  # READY comes once the model is loaded and warm (minutes on a CPU)
        after=("router",),
    ),
    ProcessRow(
        "operator_{rig}",
        ("biact", "operator", "--config", "{config}", "--rig", "{rig}", "--pedal", "{pedal}"),
        role="operator",
        per="rig",
        when=has_pedal,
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
    post_exit: tuple[str, ...] = ()  # templated like argv; empty: nothing to run after it exits


def _instances(row: ProcessRow, dep: Deployment, host: Host) -> list[tuple[dict, dict[str, str]]]:
    if row.per == "rig":
        return [(t, {"rig": n, "pedal": str(t.get("pedal", ""))}) for n, t in dep.rigs.items()
                if t.get("host") == host.name]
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


def _argv(template: tuple[str, ...], fill: dict[str, str]) -> tuple[str, ...]:
    return tuple(a.format(**fill) for a in template)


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
                **names,
            }
            name = row.name.format(**fill)
            argv = _argv(row.argv, fill)
            rt = host.arm_priority if row.rt_priority is not None and row.role == "arm" else row.rt_priority
            cores = host.arm_cores if row.role == "arm" else ()
            post = _argv(row.post_exit, fill) if row.post_exit and row.post_exit_when(dep, host, item) else ()
            out.append(Process(name, row, argv, rt, cores, row.watchdog_s, row.notify, row.after, post))
    return out
