"""A sim rig run in-process: the arm driver's own rig (services.arm_driver.rig), its own tick and loop, and
episodes started and stopped through the sim backend's episode events, exactly as the operator console does
over Zenoh. `biact sim teleop`, `biact sim collect` and `biact eval` all run their episodes here, so what they
measure is what the deployed arm driver does; only the transport is missing (the driver's out-queue is read
here instead of by its publisher thread).

    session = SimSession(sim_rig_config(task="pick_place"), object_name="foam_ball")
    ep = session.teleop_episode("demo_0", seed=3, record=True)    # scripted operator through the 4ch loop
    ep = session.autonomous_episode("auto_0", seed=1000, gate=LockstepGate(...))   # a policy drives

An autonomous episode starts as an operator runs one on the rig: the start event resets the scene with the
arms holding their home pose, and `settle_s` of sim time later a Command switches them to autonomous (the
object has come to rest on the table by then). Its clock for `max_s` starts at that switch.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.messages import Command, EpisodeEvent, WorldState
from common.timing import TICK_NS, TICK_S
from services.arm_driver.config import ArmConfig, ChunkConfig, RigConfig
from services.arm_driver.rig import Gate, Rig, UnpacedPacer, run_rig
from services.arm_driver.state_block import BlockBuffer, block_message

AUTONOMOUS_SETTLE_S = 0.3  # sim seconds an autonomous episode holds at home before the policy takes over
TAIL_S = 0.3  # sim seconds an episode runs on after its end condition, so the object settles before scoring
_NOT_STAGES = ("final", "ticks", "success", "object")  # the final mark's other keys
_PHYSICS = "physics."  # and its grasp record (sim_backend: grip force, slip, damage)


def sim_rig_config(robot: str = "omx", task: str = "pick_place", arm: str = "main", *, rig: str = "sim",
                   pace: str = "lockstep", operator: str = "scripted", chunks: ChunkConfig | None = None,
                   world_rate_hz: float = 100.0, arms: tuple[str, ...] | None = None) -> RigConfig:
    """A sim rig like deploy/sim.toml's, for in-process runs: one pair named `arm`, or the pairs `arms`
    (default for ALPHA-alpha: "left" and "right", the two pairs of its bimanual rig)."""
    if arms is None:
        arms = ("left", "right") if robot == "alpha" else (arm,)
    return RigConfig(name=rig, host="", robot=robot, backend="sim", task=task, pace=pace, operator=operator,
                     world_rate_hz=world_rate_hz, chunks=chunks or ChunkConfig(),
                     arms=tuple(ArmConfig(a) for a in arms), source="<in-process>")


@dataclass
class EpisodeRun:
    """One episode as the driver reported it (its EpisodeEvent marks), plus what was recorded."""

    name: str
    seed: int
    object: str
    mode: str
    marks: list[dict[str, Any]] = field(default_factory=list)
    final: dict[str, Any] = field(default_factory=dict)
    start_tick: int = 0  # the driver tick of the episode's reset
    switch_tick: int = 0  # the tick the policy took over (autonomous) or the operator started (teleop)
    end_tick: int = 0
    wall_s: float = 0.0
    data: Any = None  # sim.episode.EpisodeData with record=True

    @property
    def stages(self) -> dict[str, bool]:
        """The task's stages and "failed", as the final mark reported them."""
        return {k: bool(v) for k, v in self.final.items()
                if k not in _NOT_STAGES and not k.startswith(_PHYSICS)}

    @property
    def physics(self) -> dict[str, Any]:
        """What force did to the object (sim.tasks.grasp_physics.GraspRecord), from the final mark."""
        return {k[len(_PHYSICS):]: v for k, v in self.final.items() if k.startswith(_PHYSICS)}

    @property
    def success(self) -> bool:
        return bool(self.final.get("success"))

    @property
    def failure(self) -> str:
        return next((str(m.get("reason", "")) for m in self.marks if m.get("failed")), "")

    @property
    def sim_s(self) -> float:
        return (self.end_tick - self.switch_tick) * TICK_S

    def mark(self, key: str) -> dict[str, Any] | None:
        return next((m for m in self.marks if m.get(key)), None)


class SimSession:
    """One sim rig in this process. Not thread-safe; one episode at a time."""

    def __init__(self, config: RigConfig, *, object_name: str | None = None, seed: int = 0,
                 robot: Any = None) -> None:
        self.rig = Rig.build(config, seed=seed, object_name=object_name, robot=robot)
        self.sim = self.rig.sim
        self.driver = self.rig.driver
        self.pacer = UnpacedPacer(config.rate_hz)
        self.on_block: Callable[[Any, BlockBuffer], None] | None = None  # (JointStateBlock, buffer)
        self.on_world: Callable[[WorldState], None] | None = None
        self.on_event: Callable[[EpisodeEvent], None] | None = None  # the driver's episode marks
        # what this session sends as an operator console would (EpisodeEvents, Commands): in-process
        # listeners see what a policy server subscribed to the rig's episode and cmd keys would see
        self.on_operator: Callable[[Any], None] | None = None
        self._marks: list[EpisodeEvent] = []
        self.rig.start()
        # What the rig published before anyone listened (the pre-reset world) is gone, as on a bus with no
        # subscriber yet: a recording attached later starts at its episode's reset, not in the old world.
        self.drain()

    @property
    def world(self) -> Any:
        return self.sim.world

    @property
    def task(self) -> Any:
        return self.sim.task

    @property
    def arm(self) -> str:
        return self.sim.setup.pair

    def close(self) -> None:
        self.rig.close()

    # ---- the driver's out-queue, read here instead of by its publisher thread ----
    def drain(self) -> None:
        out = self.driver.out
        while True:
            try:
                item = out.get_nowait()
            except queue.Empty:
                return
            if isinstance(item, BlockBuffer):
                p = self.driver.pairs[item.arm_index]
                try:
                    if self.on_block is not None:
                        self.on_block(block_message(item, self.driver.rig, p.name, p.joint_list), item)
                finally:
                    p.block.release(item)
            elif isinstance(item, EpisodeEvent):
                self._marks.append(item)
                if self.on_event is not None:
                    self.on_event(item)
            elif isinstance(item, WorldState) and self.on_world is not None:
                self.on_world(item)

    def _episode_marks(self, name: str) -> list[dict[str, Any]]:
        return [dict(m.meta) for m in self._marks if m.episode == name]

    def run(self, *, gate: Gate | None = None, until: Callable[[], bool] | None = None,
            max_ticks: int | None = None) -> None:
        """Tick unpaced (the out-queue drained every tick) until `until()` or max_ticks."""

        def done() -> bool:
            self.drain()
            return until is not None and until()

        run_rig(self.rig, self.pacer, gate=gate, until=done, max_ticks=max_ticks)

    def _event(self, event: str, name: str, meta: dict[str, Any] | None = None) -> None:
        ev = EpisodeEvent(t_ns=self.rig.now_ns(), rig=self.driver.rig, event=event, episode=name,
                          task=self.rig.config.task, meta=meta or {})
        if self.on_operator is not None:
            self.on_operator(ev)
        self.sim.submit_event(ev)

    def _command(self, mode: str, reason: str) -> None:
        cmd = Command(t_ns=self.rig.now_ns(), rig=self.driver.rig, mode=mode, reason=reason)
        if self.on_operator is not None:
            self.on_operator(cmd)
        self.driver.submit_command(cmd)

    def _has_mark(self, name: str, *keys: str) -> bool:
        """A mark of episode `name` that carries one of `keys` ({failed: 1}, {final: 1} ...) or names it as
        the stage that latched ({stage: "place", tick}: how the sim backend marks a stage)."""
        return any(m.episode == name and any(m.meta.get(k) or m.meta.get("stage") == k for k in keys)
                   for m in self._marks)

    def _start(self, name: str, meta: dict[str, Any]) -> None:
        """Submit the start event and tick until the backend has applied it (on the next block boundary)."""
        self._event("start", name, meta)
        self.run(until=lambda: self.sim.episode == name or self._has_mark(name, "rejected"),
                 max_ticks=self.rig.config.block + 1)

    def _finish(self, run: EpisodeRun, gate: Gate | None, t0: float) -> EpisodeRun:
        run.end_tick = self.driver.tick
        self._event("stop", run.name)
        self.run(gate=gate, until=lambda: self._has_mark(run.name, "final", "rejected"),
                 max_ticks=self.rig.config.block + 1)
        run.marks = self._episode_marks(run.name)
        final = run.mark("final")
        run.final = dict(final) if final is not None else {}
        run.wall_s = time.perf_counter() - t0
        self._marks = [m for m in self._marks if m.episode != run.name]
        return run

    # ---- episodes ----
    def teleop_episode(self, name: str, seed: int, *, object_name: str | None = None, max_s: float = 14.0,
                       tail_s: float = TAIL_S, record: bool = False, true_torque: bool = False,
                       frame_every: int = 0, render: Callable[[], dict[str, np.ndarray]] | None = None,
                       after_reset: Callable[[SimSession], None] | None = None,
                       meta: dict[str, Any] | None = None) -> EpisodeRun:
        """The scripted operator through the bilateral loop until its plan is done (plus tail_s), a failure
        latches, or max_s. record=True keeps every 1 kHz sample (and, with true_torque, the follower's true
        contact torque; with render, frames every frame_every ticks) in run.data (sim.episode.EpisodeData).
        after_reset(session) runs once the scene is reset, before the operator's first move (tests re-plan
        the operator there). `meta`: more of the start event's meta (e.g. start_jitter_m)."""
        t0 = time.perf_counter()
        own = {"seed": seed, "mode": "teleop"} | ({"object": object_name} if object_name else {})
        self._start(name, (meta or {}) | own)
        if after_reset is not None:
            after_reset(self)
        start = self.sim.episode_start_tick
        run = EpisodeRun(name, seed, self.sim.object_name or "", "teleop", start_tick=start,
                         switch_tick=start)
        if self._has_mark(name, "rejected"):
            return self._finish(run, None, t0)
        rec = _Recording(self, int(max_s / TICK_S) + 10, true_torque, frame_every, render) if record else None
        end_at: list[int] = []

        def until() -> bool:
            if not end_at and self._has_mark(name, "operator_done"):
                end_at.append(self.driver.tick + int(round(tail_s / TICK_S)))
            return self._has_mark(name, "failed") or bool(end_at and self.driver.tick >= end_at[0])

        try:
            self.run(until=until, max_ticks=int(round(max_s / TICK_S)))
            run = self._finish(run, None, t0)
        finally:
            if rec is not None:
                rec.detach()
        if rec is not None:
            run.data = rec.finish(run)
        return run

    def autonomous_episode(self, name: str, seed: int, *, gate: Gate, object_name: str | None = None,
                           max_s: float = 15.0, settle_s: float = AUTONOMOUS_SETTLE_S, tail_s: float = TAIL_S,
                           on_tick: Callable[[], None] | None = None,
                           meta: dict[str, Any] | None = None) -> EpisodeRun:
        """Reset to the home pose, hold settle_s, then autonomous behind `gate` until the task's last stage
        (pick_place: place; open_cap: open ...) or a failure latches (plus tail_s) or max_s after the switch.
        on_tick runs after every tick; `meta`: more of the start event's meta (e.g. start_jitter_m)."""
        t0 = time.perf_counter()
        own = {"seed": seed, "mode": "hold"} | ({"object": object_name} if object_name else {})
        self._start(name, (meta or {}) | own)
        run = EpisodeRun(name, seed, self.sim.object_name or "", "autonomous",
                         start_tick=self.sim.episode_start_tick)
        if self._has_mark(name, "rejected"):
            return self._finish(run, gate, t0)
        settle_end = run.start_tick + int(round(settle_s / TICK_S))
        if settle_end > self.driver.tick:
            self.run(max_ticks=settle_end - self.driver.tick)
        self._command("autonomous", f"episode {name}")
        run.switch_tick = self.driver.tick
        end_at: list[int] = []
        last = tuple(getattr(self.task, "stage_names", None) or ("place",))[-1]  # the task's final stage

        def until() -> bool:
            if on_tick is not None:
                on_tick()
            if not end_at and self._has_mark(name, last, "failed"):
                end_at.append(self.driver.tick + int(round(tail_s / TICK_S)))
            return bool(end_at and self.driver.tick >= end_at[0])

        self.run(gate=gate, until=until, max_ticks=int(round(max_s / TICK_S)))
        return self._finish(run, gate, t0)


class _Recording:
    """Every 1 kHz sample of the episode's pair from its state blocks (sim.episode.EpisodeBuffer)."""

    def __init__(self, s: SimSession, max_ticks: int, true_torque: bool, frame_every: int,
                 render: Callable[[], dict[str, np.ndarray]] | None) -> None:
        from sim.episode import EpisodeBuffer

        self.s = s
        self.pair = s.driver.by_name[s.arm]
        j = len(self.pair.joints)
        self.buf = EpisodeBuffer(list(self.pair.joints), max_ticks, robot=s.rig.config.robot,
                                 task=s.rig.config.task)
        self.first = s.sim.episode_start_tick
        self.true = np.zeros((max_ticks, j)) if true_torque else None
        self.frame_every, self.render = frame_every, render
        self._fname = f"{s.arm}_follower"
        s.on_block = self._block
        if true_torque or (render is not None and frame_every):
            s.sim.on_physics = self._physics

    def _physics(self, world: Any, tick: int) -> None:
        k = tick - 1 - self.first  # the sample recorded at tick - 1, whose physics step just ran
        if self.true is not None and 0 <= k < len(self.true):
            world.true_contact_torque(self._fname, out=self.true[k])
        if self.render is not None and self.frame_every and k % self.frame_every == 0:
            for cam, img in self.render().items():
                self.buf.add_frame(cam, tick * TICK_NS, img)

    def _block(self, msg: Any, b: BlockBuffer) -> None:
        if msg.arm != self.s.arm:
            return
        lead, fol = msg.leader, msg.follower
        for i in range(msg.n):
            tick = msg.first_tick + i
            if tick < self.first or self.buf.full:
                continue
            k = tick - self.first
            self.buf.append(tick, msg.t_ns + i * msg.dt_ns,
                            {s: getattr(lead, s)[i] for s in ("pos", "vel", "tau", "i_cmd", "i_meas")},
                            {s: getattr(fol, s)[i] for s in ("pos", "vel", "tau", "i_cmd", "i_meas")},
                            self.true[k] if self.true is not None and k < len(self.true) else None)

    def detach(self) -> None:
        """Stop recording. The block in progress (under 10 samples of the settling tail) is not waited for:
        flushing it early would break the block grid a lockstep gate relies on."""
        self.s.drain()
        self.s.on_block = None
        self.s.sim.on_physics = None

    def finish(self, run: EpisodeRun) -> Any:
        op = self.s.sim.setup.operator
        meta: dict[str, Any] = {"task": self.s.rig.config.task, "object": run.object, "seed": run.seed,
                                "failure": run.failure,
                                "grasp_tau_felt": float(getattr(op, "grasp_tau", 0.0)),
                                "physics": run.physics}
        if op is not None and hasattr(op, "phase_times"):
            meta["phases"] = {k: [float(a), float(b)] for k, (a, b) in op.phase_times().items()}
        start = self.s.sim.episode_setup
        if start is not None and start.object_start is not None:
            meta["object_start"] = [float(v) for v in start.object_start]
            meta["planned_s"] = start.planned_s
        return self.buf.finish(stages=run.stages, meta=meta)
