"""The sim side of the arm driver: owns the MuJoCo world (sim.world.SimWorld) with the rig's task, steps it
once per tick, publishes the sim clock and the world state, hosts the task's scripted operator on the leader,
scores the task and runs the sim episode lifecycle. Also the LOCKSTEP gate for evaluation.

Sim time is the driver's tick times 1 ms, monotonic across episodes (the world's own tick restarts at reset).

Episode lifecycle (EpisodeEvent on biact/<rig>/episode):
    start  meta {seed: int, object: str, mode: "teleop"|"autonomous"|...}: rebuild the world when the object
           changes, reset world + task with the seed (arms at home, object at a seeded pose), plan the
           scripted operator, and enter `mode` (default: teleop). In teleop the operator's hand drives the
           leader at 1 kHz; in autonomous the leader is left alone and the follower follows chunks.
    stop / discard: the hand lets go, the pairs hold, and a final "mark" reports the stages.
The driver itself publishes EpisodeEvent "mark"s: {reset: 1, tick} at the first tick of the reset world,
{stage: <name>, tick} when a stage latches, {failed: 1,
reason} on failure, {operator_done: 1} when the scripted operator has finished its plan, and at stop {final:
1, <stage>: 0|1 ..., success: 0|1}.

Pacing is not this module's business: services.arm_driver.rig.run_rig paces the tick (real time or
unpaced) and services.arm_driver.lockstep makes a lockstep world wait for its chunks.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from common.errors import ConfigError
from common.messages import Clock, EpisodeEvent, WorldState
from common.motor_bus import MotorBus
from common.timing import TICK_NS, TICKS_PER_ROW
from services.arm_driver.config import RigConfig
from services.arm_driver.driver import ArmDriver

log = logging.getLogger("biact.arm_driver.sim")

STAGE_EVERY = 10  # ticks between stage evaluations (contacts are walked in Python)


class SimBackend:
    def __init__(self, rig: RigConfig, *, seed: int = 0, object_name: str | None = None,
                 scene: Any = None) -> None:
        """scene: an uncompiled sim.robots Scene instead of the rig robot's standard one (test rigs); it is
        compiled once, so a rig with one cannot switch objects."""
        self.rig = rig
        self.pairs = tuple(a.name for a in rig.arms)
        self.seed = seed
        self.object_name = object_name
        self.task: Any = None
        self.operator: Any = None
        self.episode_setup: Any = None  # sim.operators.setup.EpisodeSetup of the current episode
        self.world: Any = None
        self._events: deque[EpisodeEvent] = deque(maxlen=64)
        self.episode: str | None = None
        self.episode_task = rig.task
        self.episode_start_tick = 0
        self.stages: dict[str, bool] = {}
        self._marked: set[str] = set()
        self._operator_done = False
        self._scene = scene
        self.counters = {"episodes": 0, "world_rebuilds": 0}
        self._world_every = max(1, round(1000.0 / rig.world_rate_hz))
        # Called after each physics step with (world, tick): in-process runs probe ground truth here (the
        # true contact torque for RFOB accuracy); the service never sets it.
        self.on_physics: Callable[[Any, int], None] | None = None
        self._build()

    # ---- world construction ----
    def _build(self) -> None:
        from sim.operators.setup import make_sim_world

        try:
            self.setup = make_sim_world(self.rig.robot, self.pairs, self.rig.task, self.object_name,
                                        world_seed=self.seed, operator=self.rig.operator == "scripted",
                                        scene=self._scene)
        except ConfigError as exc:  # the rig's config asked for it: say which field
            field = f"rigs.{self.rig.name}.{exc.field.lstrip('-')}"
            raise ConfigError(self.rig.source or "<rig config>", field, exc.problem, exc.allowed) from None
        self.world, self.task = self.setup.world, self.setup.task
        if self.task is not None:
            self.object_name = self.task.object_name
        self.operator = None

    def buses(self, arm: str) -> tuple[MotorBus, MotorBus]:
        return self.world.bus(f"{arm}_leader"), self.world.bus(f"{arm}_follower")

    @property
    def model_hash(self) -> str:
        return self.world.model_hash

    # ---- inbox (Zenoh's thread) ----
    def submit_event(self, ev: EpisodeEvent) -> None:
        if ev.event != "mark":  # our own marks come back on the same key
            self._events.append(ev)

    def has_events(self) -> bool:
        return bool(self._events)

    # ---- per tick ----
    def before_tick(self, driver: ArmDriver) -> None:
        """Episode events (on a state-block boundary), then the scripted hand's torque on the leader.

        Why events wait for a boundary (at most a block, 10 ms): an episode then fills whole blocks from its
        first sample, and its lockstep pauses fall at the same times after its start whatever tick it began
        at, so two runs of one seed are the same episode."""
        if self._events and driver.tick % self.rig.block == 0:
            while self._events:
                self._handle_event(driver, self._events.popleft())
        self._drive_leader(driver)

    def after_tick(self, driver: ArmDriver) -> None:
        """Physics for the tick the driver just computed, then the 100/s clock and the world state."""
        self.world.step()
        tick = driver.tick  # already advanced: the world now stands at this tick
        if self.on_physics is not None:
            self.on_physics(self.world, tick)
        t_ns = tick * TICK_NS
        if tick % TICKS_PER_ROW == 0:
            driver.out.put(Clock(t_ns=t_ns, rig=driver.rig, tick=tick))
        if tick % self._world_every == 0:
            self.publish_world(driver)
        if self.episode is not None and self.task is not None and tick % STAGE_EVERY == 0:
            self._score(driver)

    def publish_world(self, driver: ArmDriver) -> None:
        driver.out.put(
            WorldState(
                t_ns=driver.tick * TICK_NS,
                rig=driver.rig,
                model=self.world.model_hash,
                tick=driver.tick,
                qpos=np.array(self.world.qpos, dtype=np.float64),
            )
        )

    # ---- the scripted operator ----
    def _drive_leader(self, driver: ArmDriver) -> None:
        if self.operator is None or self.episode is None:
            return
        if hasattr(self.operator, "step_pairs"):
            self._drive_leaders(driver)
            return
        p = driver.by_name[self.setup.pair]
        lname = f"{p.name}_leader"
        if p.mode != "teleop" or p.estopped:
            self.world.set_hand_torque(lname, np.zeros(len(p.joints)))
            return
        t = (driver.tick - self.episode_start_tick) * 1e-3
        le = p.controller.leader
        self.world.set_hand_torque(lname, self.operator.step(le.pos, le.vel, le.tau, t))
        if not self._operator_done and self.operator.done(t):
            self._operator_done = True
            self._mark(driver, {"operator_done": 1, "tick": driver.tick})

    def _drive_leaders(self, driver: ArmDriver) -> None:
        """A two-handed operator (sim.operators.bimanual): one call for all its leaders, since its hands wait
        for each other. A pair out of teleop (or estopped) lets go with both hands: the person stops."""
        op = self.operator
        pairs = [driver.by_name[n] for n in op.pairs]
        if any(p.mode != "teleop" or p.estopped for p in pairs):
            for p in pairs:
                self.world.set_hand_torque(f"{p.name}_leader", np.zeros(len(p.joints)))
            return
        t = (driver.tick - self.episode_start_tick) * 1e-3
        states = {p.name: (p.controller.leader.pos, p.controller.leader.vel, p.controller.leader.tau)
                  for p in pairs}
        for name, tau in op.step_pairs(states, t).items():
            self.world.set_hand_torque(f"{name}_leader", tau)
        if not self._operator_done and op.done(t):
            self._operator_done = True
            self._mark(driver, {"operator_done": 1, "tick": driver.tick})

    # ---- episodes ----
    def _start_spread(self, value: object) -> float | str | None:
        """The start spread an episode's meta asks for (its absence: the task's default), None for a task
        that has no such setting and was not asked for one, or why the request is refused."""
        if not hasattr(self.task, "start_jitter"):
            return None if value is None else f"task {self.rig.task!r} takes no start_jitter_m"
        from sim.tasks.pick_place import start_jitter_from

        try:
            return start_jitter_from(value)
        except ValueError as exc:
            return str(exc)

    def _handle_event(self, driver: ArmDriver, ev: EpisodeEvent) -> None:
        if ev.event == "start":
            self._start(driver, ev)
        elif ev.event in ("stop", "discard"):
            self._stop(driver, ev)

    def _start(self, driver: ArmDriver, ev: EpisodeEvent) -> None:
        meta = ev.meta
        seed = int(meta.get("seed", self.counters["episodes"]))
        obj = meta.get("object")
        spread = self._start_spread(meta.get("start_jitter_m"))
        if isinstance(spread, str):  # checked before anything changes: a bad start moves nothing
            log.warning("episode %s: %s", ev.episode, spread)
            self._mark(driver, {"rejected": 1, "reason": spread[:200]}, ev.episode)
            return
        if self.episode is not None:
            self._stop(driver, ev)
        if obj and self.task is not None and obj != self.object_name:
            try:
                self.object_name, old = str(obj), self.object_name
                self.seed = seed
                self._build()
                self.counters["world_rebuilds"] += 1
            except Exception as exc:  # noqa: BLE001 - an unknown object is a bad event, not a crash
                log.warning("episode %s: cannot build object %r: %s", ev.episode, obj, exc)
                self.object_name = old
                self._build()
                self._mark(driver, {"rejected": 1, "reason": f"object {obj!r}: {exc}"[:200]}, ev.episode)
                return
        from sim.operators.setup import reset_episode

        if spread is not None:
            self.task.start_jitter = spread
        self.episode_setup = reset_episode(self.setup, seed)
        self.operator = self.setup.operator
        mode = str(meta.get("mode", "teleop"))
        for p in driver.pairs:
            lb, fb = self.buses(p.name)
            driver.replace_pair_hardware(p, lb, fb)
            # an estopped pair stays off until an operator's Command re-arms it; an episode does not
            if not p.estopped and mode in ("teleop", "autonomous", "unilateral", "replay", "hold"):
                driver.set_mode(p, mode, reason=f"episode {ev.episode}")
            # The world was just reset: a chunk planned before (kept when the pair was autonomous already)
            # answers a world that no longer exists, and must neither be executed nor release the gate.
            p.executor.reset()
        self.episode = ev.episode or f"episode_{self.counters['episodes']}"
        self.episode_task = ev.task or self.rig.task
        self.episode_start_tick = driver.tick
        self.counters["episodes"] += 1
        self.stages = {}
        self._marked = set()
        self._operator_done = False
        self.publish_world(driver)
        # The first tick of the new world: blocks of earlier ticks (the previous episode's last pose) can
        # reach the recorder after it opened this episode's file; readers start here.
        self._mark(driver, {"reset": 1, "tick": driver.tick})
        log.info(
            "episode %s started (seed %d, object %s, mode %s)", self.episode, seed, self.object_name, mode
        )

    def _stop(self, driver: ArmDriver, ev: EpisodeEvent) -> None:
        if self.episode is None:
            return
        if self.task is not None:
            self._score(driver)
        final: dict[str, Any] = {"final": 1, "ticks": driver.tick - self.episode_start_tick}
        names = getattr(self.task, "stage_names", ())
        for s in names:
            final[s] = int(bool(self.stages.get(s)))
        final["failed"] = int(bool(self.stages.get("failed")))
        final["success"] = int(bool(names) and all(self.stages.get(s) for s in names))
        if self.object_name:
            final["object"] = self.object_name
        if hasattr(self.task, "physics"):  # grip force, slip, deformation, damage (sim.tasks.grasp_physics)
            final.update({f"physics.{k}": v for k, v in self.task.physics().items()})
        self._mark(driver, final)
        for p in driver.pairs:
            self.world.set_hand_torque(f"{p.name}_leader", np.zeros(len(p.joints)))
            if not p.estopped and p.mode != "idle":
                driver.set_mode(p, "hold", reason=f"episode {self.episode} {ev.event}")
        log.info("episode %s %s: %s", self.episode, ev.event, final)
        self.episode = None
        self.operator = None

    def _score(self, driver: ArmDriver) -> None:
        self.stages = self.task.stages(self.world)
        for name in getattr(self.task, "stage_names", ()):
            if self.stages.get(name) and name not in self._marked:
                self._marked.add(name)
                self._mark(driver, {"stage": name, "tick": driver.tick})
        if self.stages.get("failed") and "failed" not in self._marked:
            self._marked.add("failed")
            reason = getattr(getattr(self.task, "state", None), "reason", "")
            self._mark(driver, {"failed": 1, "reason": reason, "tick": driver.tick})

    def _mark(self, driver: ArmDriver, meta: dict[str, Any], episode: str | None = None) -> None:
        driver.out.put(
            EpisodeEvent(
                t_ns=driver.tick * TICK_NS,
                rig=driver.rig,
                event="mark",
                episode=episode or self.episode or "",
                task=self.episode_task or "",
                meta=meta,
            )
        )

    def stats(self) -> dict[str, float]:
        out = {f"stage.{k}": float(bool(v)) for k, v in self.stages.items()}
        out["episode_active"] = float(self.episode is not None)
        out.update({f"sim.{k}": float(v) for k, v in self.counters.items()})
        return out
