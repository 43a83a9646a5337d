"""The arm driver's configuration: its rig's section of the deployment file (deploy/sim.toml documents the
format) plus the Zenoh settings of the host it runs on. Every error names the file, the field and what is
allowed.

    [rigs.<rig>]        host, robot, backend ("sim" | "dynamixel"), task, pace, operator, world_rate_hz,
                        block, bus_io ("auto" | "sequential" | "multiplexed" | "concurrent")
    [rigs.<rig>.chunks] timeout_s, blend_s, ensemble_m, path_velocity, force_joints, limit_margin,
                        ref_tolerance, replan_s, threshold
    [rigs.<rig>.arms.<arm>]  leader_port, follower_port, leader_ids, follower_ids, baud
    [zenoh]             routers.<host> (the endpoint this driver connects to), multicast_scouting, tls
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.chunk_schedule import ChunkSchedule, parse_schedule
from common.deployment import host_wake_latency_us, transport_for_host
from common.errors import ConfigError
from common.names import NAME_PATTERN, is_name
from common.transport import TransportConfig

BACKENDS = ("sim", "dynamixel")
PACES = ("realtime", "lockstep")
OPERATORS = ("scripted", "none")
BUS_IO = ("auto", "sequential", "multiplexed", "concurrent")  # services.arm_driver.bus_io


@dataclass(frozen=True)
class ChunkConfig:
    timeout_s: float = 0.3  # no chunk covering now for this long -> hold
    blend_s: float = 0.05  # a newer chunk fades in over this window (0: the paper's plain buffer)
    ensemble_m: float = -1.0  # >= 0: ACT temporal ensembling w_i = exp(-m*i); < 0: off
    # full chunks run with the derivative of their angle rows as the velocity reference, not their own
    # velocity rows (ChunkExecutor says why)
    path_velocity: bool = False
    # the joints a full (pos, vel, tau) chunk drives with the 4ch law; the others run the position law on its
    # angles, as a position-only chunk runs every joint (control/pair.py says why). Empty: every joint
    force_joints: tuple[str, ...] = ()
    limit_margin: float = 0.02  # rad beyond the joint limits a chunk may reach before it is rejected
    # velocity and torque references may exceed vel_limit and K_t * current_limit by this fraction (a
    # model's regression noise around a demonstration that ran at the limit) before the chunk is rejected
    ref_tolerance: float = 0.1
    max_future_s: float = 5.0  # t0 further ahead than this is absurd
    max_past_s: float = 10.0  # a chunk that ended longer ago than this is absurd
    # When a new chunk is due (common.chunk_schedule): the policy server asks it, a lockstep world waits on it
    schedule: ChunkSchedule = field(default_factory=ChunkSchedule)


@dataclass(frozen=True)
class ArmConfig:
    name: str
    leader_port: str = "sim"
    follower_port: str = "sim"
    leader_ids: tuple[int, ...] = ()
    follower_ids: tuple[int, ...] = ()
    baud: int = 4_000_000
    calibration: str = ""  # TOML with [calibration.<arm>_leader] / [calibration.<arm>_follower] (hardware)


@dataclass(frozen=True)
class RigConfig:
    name: str
    host: str
    robot: str = "omx"
    backend: str = "sim"
    task: str = ""
    pace: str = "realtime"
    operator: str = "scripted"
    world_rate_hz: float = 100.0
    block: int = 10
    rate_hz: float = 1000.0
    lockstep_wait_s: float = 30.0  # lockstep: a chunk wait gives up (holds, counts) after this wall time
    bus_io: str = "auto"  # reading the buses of a tick: all at once on hardware ("auto"), or as named
    chunks: ChunkConfig = field(default_factory=ChunkConfig)
    arms: tuple[ArmConfig, ...] = ()
    source: str = ""  # the deployment file it came from (for error messages)


@dataclass(frozen=True)
class DriverConfig:
    path: Path
    rig: RigConfig
    transport: TransportConfig
    clock: str = "sim"  # "sim": this driver publishes the sim clock; "realtime": host clock
    cores: tuple[int, ...] = ()
    priority: int | None = None
    wake_latency_us: int | None = 0  # PM QoS hold (common/realtime.hold_wake_latency); None: do not hold


def _num(
    table: dict[str, Any],
    key: str,
    default: float,
    file: str,
    where: str,
    lo: float | None = None,
    hi: float | None = None,
    integer: bool = False,
) -> Any:
    v = table.get(key, default)
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok:
        raise ConfigError(file, f"{where}.{key}", f"got {v!r}", "an integer" if integer else "a number")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ConfigError(file, f"{where}.{key}", f"got {v!r}", f"{lo} .. {hi}")
    return v


def _flag(table: dict[str, Any], key: str, default: bool, file: str, where: str) -> bool:
    v = table.get(key, default)
    if not isinstance(v, bool):
        raise ConfigError(file, f"{where}.{key}", f"got {v!r}", "true or false")
    return v


def _joint_names(table: dict[str, Any], key: str, file: str, where: str) -> tuple[str, ...]:
    # which names the robot has is checked where its config is loaded (rig.make_pair)
    v = table.get(key, [])
    if not isinstance(v, list) or not all(isinstance(j, str) and j for j in v) or len(set(v)) != len(v):
        raise ConfigError(file, f"{where}.{key}", f"got {v!r}",
                          "a list of distinct joint names (empty: every joint)")
    return tuple(v)


def _choice(
    table: dict[str, Any], key: str, default: str, allowed: tuple[str, ...], file: str, where: str
) -> str:
    v = table.get(key, default)
    if v not in allowed:
        raise ConfigError(file, f"{where}.{key}", f"got {v!r}", ", ".join(allowed))
    return v


def _ids(table: dict[str, Any], key: str, file: str, where: str) -> tuple[int, ...]:
    v = table.get(key, [])
    if not isinstance(v, list) or not all(isinstance(i, int) and 0 <= i <= 252 for i in v):
        raise ConfigError(file, f"{where}.{key}", f"got {v!r}", "a list of DYNAMIXEL IDs 0..252")
    return tuple(v)


def parse_rig(raw: dict[str, Any], rig: str, file: str) -> RigConfig:
    rigs = raw.get("rigs", {})
    if rig not in rigs:
        raise ConfigError(file, f"rigs.{rig}", "no such rig", ", ".join(rigs) or "(none)")
    t = rigs[rig]
    w = f"rigs.{rig}"
    c = t.get("chunks", {})
    cw = f"{w}.chunks"
    chunks = ChunkConfig(
        timeout_s=_num(c, "timeout_s", 0.3, file, cw, 0.005, 60.0),
        blend_s=_num(c, "blend_s", 0.05, file, cw, 0.0, 5.0),
        ensemble_m=_num(c, "ensemble_m", -1.0, file, cw),
        path_velocity=_flag(c, "path_velocity", False, file, cw),
        force_joints=_joint_names(c, "force_joints", file, cw),
        limit_margin=_num(c, "limit_margin", 0.02, file, cw, 0.0, 1.0),
        ref_tolerance=_num(c, "ref_tolerance", 0.1, file, cw, 0.0, 1.0),
        max_future_s=_num(c, "max_future_s", 5.0, file, cw, 0.0),
        max_past_s=_num(c, "max_past_s", 10.0, file, cw, 0.0),
        schedule=parse_schedule(c, file, cw),
    )
    backend = _choice(t, "backend", "sim", BACKENDS, file, w)
    arms_raw = t.get("arms", {})
    if not arms_raw:
        raise ConfigError(file, f"{w}.arms", "a rig needs at least one [rigs.<rig>.arms.<arm>] table")
    arms = []
    for name, a in arms_raw.items():
        aw = f"{w}.arms.{name}"
        if not is_name(name):
            raise ConfigError(file, aw, "illegal arm name", NAME_PATTERN)
        arm = ArmConfig(
            name,
            str(a.get("leader_port", "sim")),
            str(a.get("follower_port", "sim")),
            _ids(a, "leader_ids", file, aw),
            _ids(a, "follower_ids", file, aw),
            _num(a, "baud", 4_000_000, file, aw, 9600, 4_500_000, integer=True),
            str(a.get("calibration", "")),
        )
        if backend == "dynamixel" and (not arm.leader_ids or len(arm.leader_ids) != len(arm.follower_ids)):
            raise ConfigError(
                file, f"{aw}.leader_ids", "dynamixel arms need leader and follower IDs of equal length"
            )
        arms.append(arm)
    block = _num(t, "block", 10, file, w, 1, 1000, integer=True)
    if 1000 % block:
        raise ConfigError(
            file, f"{w}.block", f"got {block}", "a divisor of 1000 (blocks per second stay whole)"
        )
    return RigConfig(
        name=rig,
        host=str(t.get("host", "")),
        robot=str(t.get("robot", "omx")),
        backend=backend,
        task=str(t.get("task", "")),
        pace=_choice(t, "pace", "realtime", PACES, file, w),
        operator=_choice(t, "operator", "scripted", OPERATORS, file, w),
        world_rate_hz=_num(t, "world_rate_hz", 100.0, file, w, 1.0, 1000.0),
        block=block,
        lockstep_wait_s=_num(t, "lockstep_wait_s", 30.0, file, w, 0.01, 3600.0),
        bus_io=_choice(t, "bus_io", "auto", BUS_IO, file, w),
        chunks=chunks,
        arms=tuple(arms),
        source=file,
    )


def load_driver_config(path: str | Path, rig: str) -> DriverConfig:
    path = Path(path)
    file = str(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(file, "(file)", "not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, "(syntax)", str(exc)) from exc
    rc = parse_rig(raw, rig, file)
    host = raw.get("hosts", {}).get(rc.host, {})
    clock = raw.get("deployment", {}).get("clock", "sim" if rc.backend == "sim" else "realtime")
    if clock not in ("sim", "realtime"):
        raise ConfigError(file, "deployment.clock", f"got {clock!r}", "sim, realtime")
    return DriverConfig(
        path=path,
        rig=rc,
        transport=transport_for_host(raw, rc.host, file, "arm_driver"),
        clock=clock,
        cores=tuple(host.get("arm_cores", ())),
        priority=host.get("arm_priority"),
        wake_latency_us=host_wake_latency_us(raw, rc.host, file),
    )
