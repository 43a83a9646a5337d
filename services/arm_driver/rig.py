"""One rig, built in one place, and the one 1 kHz tick that everything runs (DESIGN.md §5 "Loop").

    rig = Rig.build(rig_config, seed=0, object_name="foam_ball")   # pairs, buses or sim world, no Zenoh
    run_rig(rig, RealtimePacer(rig.config.rate_hz), stop=stop)     # the service, paced to the wall clock
    run_rig(rig, UnpacedPacer(), gate=LockstepGate(...))           # evaluation: the world waits for chunks

`Rig.build` is the only place that turns a rig's config into pairs (controller, buses, chunk executor, chunk
limits, state-block accumulator); the arm-driver service, `biact sim teleop`, `biact sim collect`, `biact
eval` and the benchmarks all call it. `Rig.tick` is the only tick: the sim side before (episode events, the
scripted operator's hand), the driver's step (read -> references -> control -> safety -> write -> record), the
sim side after (physics, clock, world state, scoring). `run_rig` is the only loop around it; how fast it goes
is the pacer's business (real time, or as fast as the CPU allows), and a lockstep gate in front of the tick
makes the world wait for the chunks it needs. So what is evaluated is exactly what is deployed.

Time: in sim a tick is exactly TICK_NS of physics, so the controller runs on the nominal period and `now` is
the tick count; on hardware `now` is the deployment clock and the controller gets the period the loop really
took (the pacer measures it).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from common.clock import DeploymentClock, RealtimeClock
from common.errors import ConfigError
from common.motor_bus import MotorBus, OperatingMode
from common.realtime import RateKeeper
from common.timing import TICK_NS
from services.arm_driver.chunk_executor import ChunkExecutor
from services.arm_driver.config import ChunkConfig, RigConfig
from services.arm_driver.control import PairController, RobotConfig, load_robot_config
from services.arm_driver.driver import ArmDriver, Pair
from services.arm_driver.safety import ArmLimits
from services.arm_driver.state_block import BlockBuffer, StateBlockAccumulator

log = logging.getLogger("biact.arm_driver")


def arm_limits(rig: str, arm: str, robot: RobotConfig, chunks: ChunkConfig) -> ArmLimits:
    """What a chunk for this arm must satisfy (services.arm_driver.safety.check_chunk): every field bounded by
    the robot config (ArmLimits.for_robot)."""
    return ArmLimits.for_robot(rig, arm, robot, chunks)


def make_controller(rig: RigConfig, robot: RobotConfig) -> PairController:
    """A pair's controller at the rig's rate, with the chunks' force joints (a fresh one after a torque-off
    too: ArmDriver.make_controller)."""
    controller = PairController(robot, dt=1.0 / rig.rate_hz)
    try:
        controller.set_force_joints(rig.chunks.force_joints)
    except ValueError as e:
        raise ConfigError(rig.source or "(rig config)", f"rigs.{rig.name}.chunks.force_joints", str(e)) from e
    return controller


def make_pair(index: int, arm: str, rig: RigConfig, robot: RobotConfig, leader: MotorBus, follower: MotorBus,
              out: queue.SimpleQueue) -> Pair:
    """One leader/follower pair with everything the loop keeps for it; both buses in current mode."""
    for bus in (leader, follower):
        bus.set_mode(OperatingMode.CURRENT)
    c = rig.chunks
    n = len(robot.joints)
    return Pair(
        name=arm,
        joints=tuple(robot.joints),
        leader=leader,
        follower=follower,
        controller=make_controller(rig, robot),
        executor=ChunkExecutor(n, timeout_s=c.timeout_s, blend_s=c.blend_s,
                               ensemble_m=c.ensemble_m if c.ensemble_m >= 0 else None,
                               path_velocity=c.path_velocity),
        limits=arm_limits(rig.name, arm, robot, c),
        block=StateBlockAccumulator(index, n, out, n=rig.block),
    )


def _hardware_buses(rig: RigConfig, arm: Any) -> tuple[MotorBus, MotorBus]:
    from services.arm_driver.hardware.calibration import load_calibration
    from services.arm_driver.hardware.dynamixel_bus import DynamixelBus

    buses = []
    for role, port, ids in (("leader", arm.leader_port, arm.leader_ids),
                            ("follower", arm.follower_port, arm.follower_ids)):
        cal = load_calibration(arm.calibration, f"{arm.name}_{role}") if arm.calibration else None
        bus = DynamixelBus(port, ids, baud=arm.baud, calibration=cal)
        bus.connect()
        buses.append(bus)
    return buses[0], buses[1]


@dataclass
class Rig:
    """A rig's driver (its pairs) and, in sim, the world side that owns the physics and the episodes."""

    config: RigConfig
    robot: RobotConfig
    driver: ArmDriver
    sim: Any = None  # services.arm_driver.sim_backend.SimBackend, or None on hardware
    clock: DeploymentClock = field(default_factory=RealtimeClock)

    @classmethod
    def build(cls, rig: RigConfig, *, seed: int = 0, object_name: str | None = None,
              robot: RobotConfig | str | None = None, scene: Any = None) -> Rig:
        """Pairs from the config: SimBuses of a fresh world for backend "sim", DynamixelBuses otherwise.
        `robot` overrides the robot config the rig names (a RobotConfig, a name or a TOML path); `scene`
        the sim scene (services.arm_driver.sim_backend.SimBackend)."""
        robot_cfg = robot if isinstance(robot, RobotConfig) else load_robot_config(robot or rig.robot)
        sim = None
        if rig.backend == "sim":
            from services.arm_driver.sim_backend import SimBackend

            sim = SimBackend(rig, seed=seed, object_name=object_name, scene=scene)
        out: queue.SimpleQueue = queue.SimpleQueue()
        pairs = []
        for i, arm in enumerate(rig.arms):
            leader, follower = sim.buses(arm.name) if sim is not None else _hardware_buses(rig, arm)
            pairs.append(make_pair(i, arm.name, rig, robot_cfg, leader, follower, out))
        driver = ArmDriver(rig.name, pairs, out,
                           make_controller=lambda: make_controller(rig, robot_cfg),
                           bus_io=rig.bus_io)
        return cls(config=rig, robot=robot_cfg, driver=driver, sim=sim)

    @property
    def name(self) -> str:
        return self.config.name

    def now_ns(self) -> int:
        """The deployment time of the next tick: the tick count in sim, the host's clock on hardware."""
        if self.sim is not None:
            return self.driver.tick * TICK_NS
        return self.clock.now_ns()

    def tick(self, now_ns: int, dt: float | None = None) -> None:
        """The one 1 kHz tick. dt: the measured period (hardware), None for the nominal one (sim)."""
        sim, driver = self.sim, self.driver
        if sim is not None:
            sim.before_tick(driver)
        driver.step(now_ns, dt)
        if sim is not None:
            sim.after_tick(driver)

    def start(self) -> None:
        """Every pair idle (torque on, zero current) and, in sim, the first world state out."""
        if self.sim is not None:
            self.sim.publish_world(self.driver)
        for p in self.driver.pairs:
            self.driver.set_mode(p, "idle", reason="start")

    def discard_output(self) -> None:
        """Drop what the tick queued for a publisher (in-process runs with none): buffers go back to the
        pools, so they never run dry."""
        out = self.driver.out
        while True:
            try:
                item = out.get_nowait()
            except queue.Empty:
                return
            if isinstance(item, BlockBuffer):
                self.driver.pairs[item.arm_index].block.release(item)

    def close(self) -> None:
        """Torque off on every bus, then close them."""
        self.driver.torque_off()
        self.driver.close()
        for p in self.driver.pairs:
            for bus in (p.leader, p.follower):
                try:
                    bus.close()
                except Exception:  # noqa: BLE001 - closing is best effort after torque off
                    log.debug("close failed", exc_info=True)


def bare_sim_rig(robot: RobotConfig, *, pairs: tuple[str, ...] = ("arm",), robot_name: str | None = None,
                 scene: Any = None) -> Rig:
    """A started sim rig with no task and no operator: the pairs of the robot's scene (or `scene`) under
    their controllers, for tests and benchmarks of the control loop itself."""
    from services.arm_driver.config import ArmConfig

    rc = RigConfig(name="sim", host="", robot=robot_name or robot.name, backend="sim", task="",
                   operator="none", arms=tuple(ArmConfig(a) for a in pairs), source="<in-process>")
    rig = Rig.build(rc, robot=robot, scene=scene)
    rig.start()
    return rig


# ------------------------------------------------------------------------------------------ pacing


class Pacer(Protocol):
    """How fast `run_rig` goes: `reset()` before the first tick, `dt()` the measured period to hand the
    controller (None: the nominal one), `wait()` after each tick."""

    def reset(self) -> None: ...

    def dt(self) -> float | None: ...

    def wait(self) -> None: ...

    def stats(self) -> dict[str, float]: ...


class RealtimePacer:
    """The wall clock: a fixed grid of deadlines (common.realtime.RateKeeper). `measure_dt` hands the real
    period to the controller (hardware: its filters and observers integrate over the time that passed); a
    sim world steps exactly one tick of physics whatever the wall clock did, so it keeps the nominal one."""

    def __init__(self, rate_hz: float, *, measure_dt: bool) -> None:
        self.rate = RateKeeper(rate_hz)
        self.measure_dt = measure_dt

    def reset(self) -> None:
        self.rate.reset()

    def dt(self) -> float | None:
        return self.rate.last_period() if self.measure_dt else None

    def wait(self) -> None:
        self.rate.keep_time()

    def stats(self) -> dict[str, float]:
        return self.rate.stats()


class UnpacedPacer:
    """As fast as the CPU allows (sim only: evaluation, data collection); still measures the periods."""

    def __init__(self, rate_hz: float = 1000.0) -> None:
        self.rate = RateKeeper(rate_hz)

    def reset(self) -> None:
        self.rate.reset()

    def dt(self) -> float | None:
        return None

    def wait(self) -> None:
        self.rate.monitor_time()

    def stats(self) -> dict[str, float]:
        return self.rate.stats()


class Gate(Protocol):
    """Something that may hold the world before a tick (services.arm_driver.lockstep.LockstepGate)."""

    def before_tick(self, rig: Rig, should_stop: Callable[[], bool],
                    heartbeat: Callable[[], None]) -> None: ...


def run_rig(rig: Rig, pacer: Pacer, *, stop: threading.Event | None = None, gate: Gate | None = None,
            max_ticks: int | None = None, until: Callable[[], bool] | None = None,
            heartbeat: Callable[[], None] = lambda: None, beat_every: int = 100) -> None:
    """Tick the rig until `stop` is set, `until()` is true (checked after each tick), or `max_ticks` ticks
    have run. Does not torque off: the caller owns the rig's lifetime (and must, on every exit path)."""
    should_stop = stop.is_set if stop is not None else (lambda: False)
    end = None if max_ticks is None else rig.driver.tick + max_ticks
    pacer.reset()
    while not should_stop():
        if gate is not None:
            gate.before_tick(rig, should_stop, heartbeat)
        rig.tick(rig.now_ns(), pacer.dt())
        if rig.driver.tick % beat_every == 0:
            heartbeat()
        if (until is not None and until()) or (end is not None and rig.driver.tick >= end):
            return
        pacer.wait()
