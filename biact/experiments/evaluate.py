"""`biact eval`: run checkpoints autonomously in sim, in lockstep, and score success by stage (the paper's
unimanual experiment: Pick #1 / Move #2 / Place #3 per object, trained vs untrained objects).

    biact eval --checkpoint runs/biact runs/noforce --objects foam_ball,softball,eye_cream --episodes 10

What runs is the deployment's code, in one process and without Zenoh (biact.experiments.sim_session):
- the arm driver's rig, built by the same factory and ticked by the same loop as the service
  (services.arm_driver.rig), with the sim backend's world, task, home pose and episode lifecycle; episodes
  start and end through its episode events, and are scored from its stage marks;
- the lockstep gate of a lockstep rig (services.arm_driver.lockstep), asking the same chunk schedule as the
  policy server (common.chunk_schedule) when a chunk is due;
- at each pause, the observation the policy server would assemble at that instant (policy_server.window:
  the follower sample from the state block that just went out, camera frames rendered from the paused world
  and JPEG-encoded as the sim camera service does, decoded and resized as the server does), the policy
  through PolicyRunner (what the server wraps), and the chunk through an encode/decode round trip of the
  ActionChunk wire message into the driver's own chunk gate (ArmDriver.offer_chunk). Full chunks run the
  bilateral follower law; position-only chunks (fields ["pos"]) the position-only law, exactly as on the rig.

Each checkpoint runs with the chunk execution its config.json recommends (policy_server.variants.Execution:
the schedule, blend and ensembling), unless --deployment names a rig whose [rigs.<rig>.chunks] table is to
be used (as the arm driver would) or --replan-s/--threshold override the schedule. A recurrent checkpoint
(`lstm`) is stepped once per 10 ms chunk, with its hidden state started afresh by the same rule the policy
server applies (policy_server.recurrent: the episode's start event, the command into autonomous).

The result is therefore the same on a slow CPU and a fast GPU; only wall time differs. An autonomous episode
holds at home for a moment after the reset before the policy takes over (sim_session.AUTONOMOUS_SETTLE_S),
and ends when the place stage or a failure latches, or max_s after the switch.

A "checkpoint" may also be the word `replay`: the scripted teleop episode of the same object and seed is run
first and its leader trajectory is then served as chunks through the same path (the perfect policy). It is the
ceiling of the table and the check that execution is faithful.

Outputs: a success table by stage per object (terminal), DIR/results.json, DIR/success.png (bars per stage per
object, seen and unseen objects grouped, one panel per checkpoint) and with --video one mp4 per episode.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from common.entry import hw_size
from common.errors import BiactError, ConfigError
from common.timing import ROW_NS, TICK_NS

log = logging.getLogger("biact.eval")

STAGE_LABELS = (("pick", "Pick #1"), ("move", "Move #2"), ("place", "Place #3"))
REPLAY = "replay"
DEFAULT_RENDER = (360, 640)  # (H, W) the sim cameras record at (deploy/sim.toml); resized like the dataset
DEFAULT_JPEG = 90  # the sim camera service's JPEG quality (services.camera.config), which the recordings had


# ------------------------------------------------------------------------------------------ policies


class ChunkPolicy(Protocol):
    """What the evaluator needs from a policy: PolicyRunner's interface (policy_server.runner)."""

    cfg: Any  # .arms, .cameras, .image_size (H, W), .chunk_size, .dt_ns, .joints_of(arm), .variant
    fields: list[str]
    model_id: str

    def check(self, obs: Any) -> str | None: ...

    def predict(self, obs: Any) -> Any: ...  # -> policy_server.runner.PolicyChunk

    # and, for a recurrent checkpoint: `recurrent = True` and reset(), which starts its state from zeros


@dataclass
class _ReplayConfig:
    arms: list[str]
    joints: list[str]
    chunk_size: int = 20
    dt_ns: int = ROW_NS
    cameras: list[str] = field(default_factory=list)
    image_size: tuple[int, int] = (64, 112)
    variant: str = REPLAY

    def joints_of(self, arm: str) -> list[str]:
        return [j.split("/", 1)[1] for j in self.joints if j.split("/", 1)[0] == arm]


class ReplayPolicy:
    """The perfect policy: serves a recorded leader trajectory (sim.episode.EpisodeData) as chunks.

    Row i of the chunk answering the observation at t is the leader's (pos, vel, tau) at t + dt + i*dt, read
    from the 1 kHz record by the time since `start_ns` (the moment the replayed episode's clock started: set
    to the switch to autonomous before each episode); past the end the last sample is held. `pos_only`
    serves fields ["pos"] (zeros elsewhere, as PolicyRunner does for position variants)."""

    def __init__(self, episode: Any, arm: str, *, chunk_size: int = 20, dt_ns: int = ROW_NS,
                 pos_only: bool = False) -> None:
        joints = [f"{arm}/{j}" for j in episode.joints]
        self.cfg = _ReplayConfig(arms=[arm], joints=joints, chunk_size=chunk_size, dt_ns=dt_ns)
        self.fields = ["pos"] if pos_only else ["pos", "vel", "tau"]
        self.model_id = "replay" + ("-pos" if pos_only else "")
        lead = episode.leader
        self._rows = np.stack([lead["pos"], lead["vel"], lead["tau"]], axis=1)  # [T, 3, J]
        if pos_only:
            self._rows[:, 1:, :] = 0.0
        self._arm = arm
        self.start_ns = 0

    def check(self, obs: Any) -> str | None:
        return None if self._arm in obs.arms else f"arm {self._arm!r} missing"

    def predict(self, obs: Any) -> Any:
        from policy_server.runner import PolicyChunk

        c = self.cfg
        t0 = int(obs.t_ns) + c.dt_ns
        idx = (t0 - self.start_ns + np.arange(c.chunk_size) * c.dt_ns) // TICK_NS
        ref = self._rows[np.clip(idx, 0, len(self._rows) - 1)].astype(np.float32)
        return PolicyChunk(obs_t_ns=int(obs.t_ns), t0_ns=t0, dt_ns=c.dt_ns, fields=self.fields,
                           joints={self._arm: c.joints_of(self._arm)}, ref={self._arm: ref},
                           model=self.model_id, infer_s=0.0)


def load_runner(path: Path) -> Any:
    """PolicyRunner for a checkpoint folder; a missing or corrupt checkpoint is a one-line BiactError."""
    from policy_server.runner import PolicyRunner

    if not Path(path).is_dir():
        raise BiactError(f"--checkpoint {path}: not a checkpoint folder")
    return PolicyRunner(path)


def check_compatible(policy: ChunkPolicy, robot_joints: Sequence[str], cameras: Sequence[str],
                     source: str) -> None:
    """Refuse a checkpoint that was not trained on this robot: one arm, the robot's joints in the robot's
    order, cameras that exist in the scene."""
    c = policy.cfg
    if len(c.arms) != 1:
        raise BiactError(f"{source}: trained on {len(c.arms)} arms {c.arms}; the {len(robot_joints)}-joint "
                         f"unimanual task has one")
    got = c.joints_of(c.arms[0])
    if list(got) != list(robot_joints):
        raise BiactError(f"{source}: trained on joints {got} ({len(got)}), this robot has "
                         f"{list(robot_joints)} ({len(robot_joints)}): wrong robot")
    missing = [cam for cam in c.cameras if cam not in cameras]
    if missing:
        raise BiactError(f"{source}: cameras {missing} are not in the sim scene (it has {list(cameras)})")
    if list(policy.fields) not in (["pos", "vel", "tau"], ["pos"]):
        raise BiactError(f"{source}: chunk fields {policy.fields}: the arm driver executes "
                         "[pos, vel, tau] or [pos]")


# ------------------------------------------------------------------------------------------ one episode


@dataclass
class EpisodeResult:
    checkpoint: str  # label
    object: str
    seen: bool
    seed: int
    stages: dict[str, bool]
    success: bool
    failure: str
    sim_s: float
    wall_s: float
    policy_s: float  # wall time inside the policy
    inferences: int
    chunks_rejected: dict[str, int]
    law: str  # the law the driver ran the chunks with, most ticks: "bilateral", "position" (or "none")
    pos_only_ticks: int  # ticks in autonomous mode under the position-only law
    bilateral_ticks: int  # ticks in autonomous mode under the bilateral follower law
    watchdog_holds: int
    grip_tau_true: float  # median true contact torque on the gripper joint while held (N*m), nan if never
    video: str = ""
    start_xy: list[float] = field(default_factory=list)  # the object's start offset from the pick centre (m)
    start_yaw: float = math.nan  # and its start yaw (rad)
    recurrent_resets: int = 0  # times a recurrent policy's state started afresh (1 per episode: the switch)
    # what force did to the object (sim.tasks.grasp_physics.GraspRecord): grip force, slip, damage
    physics: dict[str, float | str] = field(default_factory=dict)


class InProcessPolicy:
    """The lockstep gate's chunk source in `biact eval`: at each pause it does what the camera service and the
    policy server do over Zenoh, in this process (see the module docstring)."""

    def __init__(self, session: Any, render_size: tuple[int, int], jpeg_quality: int) -> None:
        self.session = session
        self.render_size = render_size
        self.jpeg_quality = int(jpeg_quality)
        self.policy: ChunkPolicy | None = None
        self.window: Any = None
        self._renderer: Any = None
        self.last_obs_t = -1
        self.seq = 0
        self.inferences = 0
        self.policy_s = 0.0
        self.rejected: dict[str, int] = {}
        self.not_ready: dict[str, int] = {}
        self.boundaries: Any = None
        session.on_block = self._on_block
        session.on_operator = self._on_operator

    def use(self, policy: ChunkPolicy) -> None:
        """Serve this policy from the next episode on (a fresh window, as a freshly started server)."""
        from policy_server.recurrent import EpisodeBoundaries
        from policy_server.window import ObservationWindow

        self.policy = policy
        self.window = ObservationWindow(policy.cfg.arms, policy.cfg.cameras)
        self.last_obs_t = -1
        self.inferences, self.policy_s = 0, 0.0
        self.rejected, self.not_ready = {}, {}
        # a recurrent policy's state: the policy server's rule, fed what an operator console sends
        self.boundaries = EpisodeBoundaries(policy.cfg.dt_ns) if getattr(policy, "recurrent", False) else None
        if self.boundaries is not None:
            policy.reset()

    def _on_operator(self, msg: Any) -> None:
        if self.boundaries is not None:
            self.boundaries.note(msg)

    def _on_block(self, msg: Any, buffer: Any) -> None:
        if self.window is not None and msg.arm in self.window.blocks:
            self.window.add_block(msg.arm, msg)

    def renderer(self) -> Any:
        if self._renderer is None:
            from sim.render import SceneRenderer

            h, w = self.render_size
            self._renderer = SceneRenderer(self.session.world.model, width=w, height=h)
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _frames(self, t_ns: int) -> None:
        from services.camera.sim_camera import encode_frame

        cams = self.policy.cfg.cameras
        if not cams:
            return
        r = self.renderer()
        r.set_state(self.session.world.qpos)
        rig = self.session.driver.rig
        for cam in cams:
            rgb = r.render(cam)
            f = (encode_frame(rgb, rig, cam, t_ns, self.jpeg_quality) if self.jpeg_quality > 0
                 else _raw_frame(rgb, rig, cam, t_ns))
            self.window.add_frame(cam, f)

    def wait(self, rig: Any, pairs: Any, need_obs_ns: int, deadline: float, should_stop: Any,
             heartbeat: Any) -> str:
        from common.messages import ActionChunk, decode, encode
        from policy_server.serving import decode_image
        from policy_server.window import Snapshot, assemble
        from services.arm_driver.lockstep import answered

        session, policy = self.session, self.policy
        session.drain()  # the state block that just went out
        self._frames(rig.now_ns())  # the cameras render the paused world
        size = tuple(policy.cfg.image_size)
        obs, why = assemble(Snapshot.of(self.window), lambda cam, f: decode_image(f, size),
                            after_t_ns=self.last_obs_t, max_frame_age_ns=250_000_000, fresh_frames=True)
        if obs is None:
            self.not_ready[why or "answered"] = self.not_ready.get(why or "answered", 0) + 1
            return "timeout"
        reason = policy.check(obs)
        if reason is not None:
            raise BiactError(f"the policy refused the observation: {reason}")
        if self.boundaries is not None and self.boundaries.before_step(obs.t_ns) is not None:
            policy.reset()
        t = time.perf_counter()
        ch = policy.predict(obs)
        self.policy_s += time.perf_counter() - t
        self.inferences += 1
        self.last_obs_t = obs.t_ns
        driver = session.driver
        for p in pairs:
            self.seq += 1
            msg = decode(encode(ActionChunk(
                seq=self.seq, t_ns=rig.now_ns(), rig=driver.rig, arm=p.name, joints=list(ch.joints[p.name]),
                model=ch.model, obs_t_ns=ch.obs_t_ns, t0_ns=ch.t0_ns, dt_ns=ch.dt_ns,
                ref=np.ascontiguousarray(ch.ref[p.name]), fields=list(ch.fields))), ActionChunk)
            why = driver.offer_chunk(p, msg, rig.now_ns())
            if why is not None:
                self.rejected[why] = self.rejected.get(why, 0) + 1
        return "released" if answered(pairs, need_obs_ns) else "timeout"


def _raw_frame(rgb: np.ndarray, rig: str, camera: str, t_ns: int) -> Any:
    from common.messages import CameraFrame

    h, w = rgb.shape[:2]
    return CameraFrame(t_ns=int(t_ns), rig=rig, camera=camera, encoding="raw_rgb8", width=w, height=h,
                       data=np.ascontiguousarray(rgb).tobytes())


class EvalRig:
    """One object's sim rig (the arm driver's, in-process) and its lockstep gate; episodes run one after
    another."""

    def __init__(self, task: str, object_name: str, arm: str, robot: str = "omx",
                 robot_config: str | None = None, render_size: tuple[int, int] = DEFAULT_RENDER,
                 chunk_cfg: Any = None, video_size: tuple[int, int] = (360, 640),
                 jpeg_quality: int = DEFAULT_JPEG, schedule: Any = None) -> None:
        from biact.experiments.sim_session import SimSession, sim_rig_config
        from services.arm_driver.config import ChunkConfig
        from services.arm_driver.lockstep import LockstepGate

        self.arm = arm
        chunks = chunk_cfg or ChunkConfig()
        if schedule is not None:
            chunks = dataclasses.replace(chunks, schedule=schedule)
        cfg = sim_rig_config(robot, task, arm, rig="eval", pace="lockstep", operator="none", chunks=chunks)
        self.session = SimSession(cfg, object_name=object_name, robot=robot_config)
        self.world = self.session.world
        self.joints = tuple(self.session.rig.robot.joints)
        self.fname = f"{arm}_follower"
        self.source = InProcessPolicy(self.session, render_size, jpeg_quality)
        self.gate = LockstepGate(chunks.schedule, self.source, wait_s=1e9)
        self.video_size = video_size
        self._video_renderer: Any = None

    @property
    def pair(self) -> Any:
        return self.session.driver.by_name[self.arm]

    @property
    def cameras(self) -> list[str]:
        from sim.render import camera_names

        return camera_names(self.world.model)

    def video_renderer(self) -> Any:
        if self._video_renderer is None:
            from sim.render import SceneRenderer

            h, w = self.video_size
            self._video_renderer = SceneRenderer(self.world.model, width=w, height=h)
        return self._video_renderer

    def close(self) -> None:
        self.source.close()
        if self._video_renderer is not None:
            self._video_renderer.close()
            self._video_renderer = None
        self.session.close()

    def run_episode(self, policy: ChunkPolicy, seed: int, *, label: str, max_s: float = 15.0,
                    seen: bool = False, on_frame: Callable[[np.ndarray], None] | None = None,
                    frame_every: int = 40, video_camera: str = "side",
                    trace: dict[str, list] | None = None,
                    gripper_trace: dict[str, list] | None = None,
                    start_jitter_m: float | None = None) -> EpisodeResult:
        """One autonomous episode in lockstep (see the module docstring). `start_jitter_m`: the object's start
        spread per axis for this episode (None: the task's default, sim.tasks.pick_place.START_JITTER).
        `trace`, if given, receives the follower's measured positions per tick ("follower_pos") and the
        reference the autonomous law ran ("reference_pos", NaN while another law runs) and the distance of
        its tool centre point minus the object's centre, world x, y, z in m ("ee_object_m", one [3] per tick;
        a miss to the side and one that stops above read differently) for fidelity checks; `gripper_trace`
        every 10 ms from the switch on: "t" (s), the follower gripper's "tau" (its RFOB estimate, what the
        policy sees), "tau_true" (MuJoCo's contact torque on it), "pos" (rad), "held" (1 while both fingers
        touch the object)."""

        session, p = self.session, self.pair
        self.source.use(policy)
        holds0 = p.counters["watchdog_holds"]
        counts = {"pos_only": 0, "bilateral": 0, "k": 0}
        grip: list[float] = []
        true_tau = np.zeros(len(self.joints))
        task, world = session.task, self.world

        ee_site = -1
        if trace is not None:
            import mujoco

            ee_site = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_SITE, f"{self.fname}_ee")

        def on_tick() -> None:
            if counts["k"] == 0 and isinstance(policy, ReplayPolicy):
                policy.start_ns = session.rig.now_ns()
            k = counts["k"]
            counts["k"] = k + 1
            if p.law == "autonomous":  # what the driver ran this tick (not what the policy claims)
                counts["pos_only" if p.pos_only else "bilateral"] += 1
            if trace is not None:
                trace.setdefault("follower_pos", []).append(p.fp.copy())
                # the reference the law ran this tick (NaN outside the autonomous law: hold has none)
                live = p.law == "autonomous"
                trace.setdefault("reference_pos", []).append(
                    p.controller.ref_pos.copy() if live else np.full(len(self.joints), np.nan))
                if ee_site >= 0:  # the follower's tool centre point from the object's centre (m)
                    trace.setdefault("ee_object_m", []).append(
                        world.data.site_xpos[ee_site] - task.object_position(world))
            if on_frame is not None and k % frame_every == 0:
                r = self.video_renderer()
                r.set_state(world.qpos)
                on_frame(r.render(video_camera).copy())
            if k % 10 == 0 and session.sim.stages.get("pick") and not session.sim.stages.get("place"):
                left, right, _, _ = task.contacts(world)
                if left and right:
                    grip.append(float(world.true_contact_torque(self.fname, out=true_tau)[-1]))
            if gripper_trace is not None and k % 10 == 0:
                gripper_trace.setdefault("t", []).append(k * 1e-3)
                gripper_trace.setdefault("tau", []).append(float(p.controller.follower.tau[-1]))
                gripper_trace.setdefault("tau_true", []).append(
                    float(world.true_contact_torque(self.fname, out=true_tau)[-1]))
                gripper_trace.setdefault("pos", []).append(float(p.fp[-1]))
                left, right, _, _ = task.contacts(world)
                gripper_trace.setdefault("held", []).append(float(left and right))

        if isinstance(policy, ReplayPolicy):
            policy.start_ns = 0
        spread = {} if start_jitter_m is None else {"start_jitter_m": float(start_jitter_m)}
        run = session.autonomous_episode(f"{label}_seed{seed}", seed, gate=self.gate, max_s=max_s,
                                         on_tick=on_tick, meta=spread)
        names = tuple(getattr(task, "stage_names", ("pick", "move", "place")))
        failure = run.failure or ("estop" if p.estopped else "")
        if not failure and not run.success:
            failure = f"timeout after {max_s:g} s"
        src = self.source
        start = session.sim.episode_setup
        start_xy: list[float] = []
        if start is not None and start.object_start is not None:
            start_xy = [float(v) for v in np.asarray(start.object_start)[:2] - task.pick_center]
        return EpisodeResult(
            checkpoint=label, object=task.obj.name, seen=seen, seed=seed,
            stages={s: bool(run.final.get(s)) for s in names}, success=run.success,
            failure=failure, sim_s=run.sim_s, wall_s=run.wall_s, policy_s=src.policy_s,
            inferences=src.inferences, chunks_rejected=dict(src.rejected),
            law=("position" if counts["pos_only"] > counts["bilateral"]
                 else "bilateral" if counts["bilateral"] else "none"),
            pos_only_ticks=counts["pos_only"], bilateral_ticks=counts["bilateral"],
            watchdog_holds=p.counters["watchdog_holds"] - holds0,
            grip_tau_true=float(np.median(grip)) if grip else math.nan,
            start_xy=start_xy, start_yaw=float(getattr(task, "start_yaw", math.nan)),
            recurrent_resets=src.boundaries.counters["recurrent_resets"] if src.boundaries is not None else 0,
            physics=task.physics() if hasattr(task, "physics") else {},
        )


def teleop_episode(task: str, object_name: str, seed: int, arm: str, robot: str = "omx",
                   robot_config: str | None = None, max_s: float = 14.0,
                   start_jitter_m: float | None = None) -> tuple[Any, dict[str, bool]]:
    """The scripted teleop episode of (object, seed), recorded at 1 kHz, on the same rig as EvalRig's
    (start_jitter_m as in EvalRig.run_episode)."""
    from biact.experiments.sim_session import SimSession, sim_rig_config

    session = SimSession(sim_rig_config(robot, task, arm, pace="realtime"), object_name=object_name,
                         robot=robot_config)
    try:
        spread = {} if start_jitter_m is None else {"start_jitter_m": float(start_jitter_m)}
        run = session.teleop_episode(f"teleop_seed{seed}", seed, max_s=max_s, record=True, meta=spread)
    finally:
        session.close()
    return run.data, run.stages


# ------------------------------------------------------------------------------------------ many episodes


@dataclass
class CheckpointSpec:
    label: str
    path: str  # folder, or "replay"
    variant: str = ""
    fields: list[str] = field(default_factory=list)
    model_id: str = ""
    exec_mode: str = ""
    cameras: list[str] = field(default_factory=list)
    image_size: list[int] = field(default_factory=list)
    chunk_size: int = 0
    chunks: dict[str, Any] = field(default_factory=dict)  # the chunk execution it ran with (ChunkConfig)


def chunk_config(execution: dict[str, float]) -> Any:
    """The arm driver's ChunkConfig that runs an execution (policy_server.variants.Execution as a dict, as
    checkpoints and the experiments' ledgers keep it)."""
    from common.chunk_schedule import ChunkSchedule
    from policy_server.variants import Execution
    from services.arm_driver.config import ChunkConfig

    ex = Execution.from_dict(execution)
    return ChunkConfig(blend_s=ex.blend_s, ensemble_m=ex.ensemble_m, path_velocity=bool(ex.path_velocity),
                       force_joints=ex.force_joints, schedule=ChunkSchedule(ex.replan_s, ex.threshold))


def execution_for(meta: dict[str, Any] | None, chunk_cfg: Any = None, schedule: Any = None,
                  source: str = "--checkpoint") -> Any:
    """The ChunkConfig a checkpoint (its config.json `meta`; None: the replay policy) is evaluated with:
    `chunk_cfg` when given (a deployment's rig table), else the checkpoint's recommended execution, else the
    driver's defaults; `schedule` overrides the schedule. A recurrent checkpoint must re-plan at its step."""
    from services.arm_driver.config import ChunkConfig

    cfg = chunk_cfg
    if cfg is None:
        rec = (meta or {}).get("execution")
        cfg = chunk_config(rec) if rec else ChunkConfig()
    if schedule is not None:
        cfg = dataclasses.replace(cfg, schedule=schedule)
    if meta and meta.get("recurrent"):
        step_s = int(meta["robot"]["dt_ns"]) * 1e-9
        if abs(cfg.schedule.replan_s - step_s) > 1e-9:
            raise BiactError(f"{source}: the recurrent {meta.get('variant')} checkpoint is stepped once "
                             f"per chunk, every {step_s:g} s as trained; replan_s {cfg.schedule.replan_s:g} "
                             f"would step it at another rate (leave the schedule to the checkpoint, or set "
                             f"replan_s = {step_s:g})")
    return cfg


def _labels(paths: Sequence[str], labels: Sequence[str] | None) -> list[str]:
    if labels:
        if len(labels) != len(paths):
            raise ConfigError("--labels", "labels", f"{len(labels)} labels for {len(paths)} checkpoints")
        return list(labels)
    return [Path(p).name or str(p) for p in paths]


def evaluate(checkpoints: Sequence[str], objects: Sequence[str], episodes: int, *, task: str = "pick_place",
             seed: int = 1000, labels: Sequence[str] | None = None, max_s: float = 15.0,
             schedule: Any = None,
             seen_objects: Sequence[str] | None = None, video_dir: Path | None = None,
             render_size: tuple[int, int] = DEFAULT_RENDER, jpeg_quality: int = DEFAULT_JPEG,
             robot: str = "omx",
             robot_config: str | None = None, progress: bool = True, chunk_cfg: Any = None,
             on_result: Callable[[EpisodeResult], None] | None = None,
             ) -> tuple[list[CheckpointSpec], list[EpisodeResult]]:
    """Every checkpoint x object x episode (seeds seed .. seed+episodes-1, the same for every checkpoint, so
    the comparison is paired). `chunk_cfg` (services.arm_driver.config.ChunkConfig: timeout, blend,
    ensembling, the chunk schedule) applies to every checkpoint when given; by default each runs with its
    own recommended execution (execution_for); `schedule` (common.chunk_schedule) overrides the schedule.
    Returns the checkpoint descriptions and one result per episode."""
    from tqdm import tqdm

    from sim.objects import OBJECTS, TRAINING_OBJECTS
    from sim.tasks import TASKS

    if task not in TASKS:
        raise ConfigError("--task", "task", f"unknown task '{task}'", ", ".join(TASKS))
    if episodes < 1:
        raise ConfigError("--episodes", "episodes", f"must be >= 1, got {episodes}")
    for o in objects:
        if o not in OBJECTS:
            raise ConfigError("--objects", "objects", f"unknown object '{o}'", ", ".join(OBJECTS))
    seen = set(TRAINING_OBJECTS if seen_objects is None else seen_objects)
    names = _labels(checkpoints, labels)

    # Load and check every checkpoint before any episode runs: a mismatch fails in a second, not an hour in.
    policies: list[ChunkPolicy | None] = []
    specs: list[CheckpointSpec] = []
    from services.arm_driver.control import load_robot_config

    robot_joints = list(load_robot_config(robot_config or robot).joints)
    runners: list[Any] = [None if path == REPLAY else load_runner(Path(path)) for path in checkpoints]
    arm = next((r.cfg.arms[0] for r in runners if r is not None and r.cfg.arms), "main")
    cameras = _scene_cameras(arm)
    executions: list[Any] = []
    for path, label, runner in zip(checkpoints, names, runners, strict=True):
        ex = execution_for(None if runner is None else runner.meta, chunk_cfg, schedule,
                           f"--checkpoint {path}")
        executions.append(ex)
        if runner is None:
            policies.append(None)
            specs.append(CheckpointSpec(label, path, variant=REPLAY, fields=["pos", "vel", "tau"],
                                        model_id=REPLAY, exec_mode="autonomous", chunk_size=20,
                                        chunks=asdict(ex)))
            continue
        check_compatible(runner, robot_joints, cameras, f"--checkpoint {path}")
        _check_aspect(runner, render_size, f"--checkpoint {path}")
        if runner.cfg.arms[0] != arm:
            raise BiactError(f"--checkpoint {path}: arm {runner.cfg.arms[0]!r}, the others use {arm!r}")
        from policy_server.variants import get_variant

        c = runner.cfg
        specs.append(CheckpointSpec(label, str(path), variant=c.variant, fields=list(runner.fields),
                                    model_id=runner.model_id, exec_mode=get_variant(c.variant).exec_mode,
                                    cameras=list(c.cameras), image_size=list(c.image_size),
                                    chunk_size=int(c.chunk_size), chunks=asdict(ex)))
        policies.append(runner)

    results: list[EpisodeResult] = []
    bar = tqdm(total=len(checkpoints) * len(objects) * episodes, unit="ep", desc="eval", dynamic_ncols=True,
               disable=not progress)
    ok = 0
    try:
        for obj in objects:
            rig: EvalRig | None = None
            rig_cfg: Any = None
            try:
                replays: dict[int, Any] = {}
                for policy, spec, ex in zip(policies, specs, executions, strict=True):
                    if rig is None or ex != rig_cfg:  # the executors and the gate are built with the rig
                        if rig is not None:
                            rig.close()
                        rig = EvalRig(task, obj, arm, robot=robot, robot_config=robot_config,
                                      render_size=render_size, chunk_cfg=ex, jpeg_quality=jpeg_quality)
                        rig_cfg = ex
                    for i in range(episodes):
                        s = seed + i
                        pol = policy
                        if pol is None:
                            if s not in replays:
                                replays[s] = teleop_episode(task, obj, s, arm, robot, robot_config)[0]
                            pol = ReplayPolicy(replays[s], arm)
                        writer = None
                        if video_dir is not None:
                            writer = _Mp4(video_dir / f"{_safe(spec.label)}_{obj}_seed{s:03d}.mp4", fps=25)
                        try:
                            r = rig.run_episode(pol, s, label=spec.label, max_s=max_s,
                                                seen=obj in seen, on_frame=writer.write if writer else None)
                        finally:
                            if writer is not None:
                                writer.close()
                        if writer is not None:
                            r.video = str(writer.path)
                        results.append(r)
                        ok += int(r.success)
                        bar.update(1)
                        bar.set_postfix(success=f"{ok}/{len(results)}")
                        if on_result is not None:
                            on_result(r)
            finally:
                if rig is not None:
                    rig.close()
    finally:
        bar.close()
    return specs, results


def _check_aspect(policy: ChunkPolicy, render_size: tuple[int, int], source: str) -> None:
    """Fail before the first episode, not at its first observation, when the frames cannot be resized."""
    from policy_server.observation import ASPECT_TOLERANCE

    if not policy.cfg.cameras:
        return
    (h, w), (ch, cw) = render_size, policy.cfg.image_size
    if abs((w / h) - (cw / ch)) / (cw / ch) > ASPECT_TOLERANCE:
        raise BiactError(f"{source}: sees {cw}x{ch} frames; --render-size {h}x{w} has another aspect ratio "
                         f"(render at a multiple, e.g. --render-size {ch * 4}x{cw * 4})")


def _scene_cameras(arm: str) -> list[str]:
    """Camera names of the one-pair scene (they do not depend on the object)."""
    from sim.render import camera_names
    from sim.robots import omx

    return camera_names(omx.build_scene((arm,)).spec.compile())


def _safe(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in text)


class _Mp4:
    """One mp4 per episode (cv2.VideoWriter), opened on the first frame."""

    def __init__(self, path: Path, fps: int) -> None:
        self.path, self.fps, self._w = path, fps, None

    def write(self, rgb: np.ndarray) -> None:
        import cv2

        if self._w is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            h, w = rgb.shape[:2]
            self._w = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self._w.isOpened():
                raise BiactError(f"cannot open a video writer for {self.path}")
        self._w.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        if self._w is not None:
            self._w.release()


# ------------------------------------------------------------------------------------------ reporting


def summarize(specs: Sequence[CheckpointSpec], results: Sequence[EpisodeResult]) -> list[dict[str, Any]]:
    """One row per (checkpoint, object): n and success rate (%) per stage and in total."""
    rows = []
    for spec in specs:
        mine = [r for r in results if r.checkpoint == spec.label]
        for obj in dict.fromkeys(r.object for r in mine):
            rs = [r for r in mine if r.object == obj]
            row: dict[str, Any] = {"checkpoint": spec.label, "object": obj, "seen": rs[0].seen, "n": len(rs)}
            for key, _ in STAGE_LABELS:
                row[key] = 100.0 * float(np.mean([r.stages.get(key, False) for r in rs]))
            row["total"] = 100.0 * float(np.mean([r.success for r in rs]))
            g = [r.grip_tau_true for r in rs if math.isfinite(r.grip_tau_true)]
            row["grip_tau_true"] = float(np.median(g)) if g else None
            row["wall_s_per_episode"] = float(np.mean([r.wall_s for r in rs]))
            rows.append(row)
    return rows


def format_table(specs: Sequence[CheckpointSpec], rows: Sequence[dict[str, Any]]) -> str:
    """The paper's table: model | trained/untrained | object | Pick #1 | Move #2 | Place #3 | Total (%)."""
    head = ("model", "objects", "object", "n", *(label for _, label in STAGE_LABELS), "Total", "grip N*m")
    out_rows: list[tuple[str, ...]] = []
    for spec in specs:
        mine = sorted((r for r in rows if r["checkpoint"] == spec.label), key=lambda r: not r["seen"])
        for i, r in enumerate(mine):
            group = "trained" if r["seen"] else "untrained"
            first_of_group = i == 0 or mine[i - 1]["seen"] != r["seen"]
            g = r["grip_tau_true"]
            out_rows.append((
                f"{spec.label} ({spec.variant})" if i == 0 else "", group if first_of_group else "",
                r["object"],
                str(r["n"]), *(f"{r[k]:.0f}" for k, _ in STAGE_LABELS), f"{r['total']:.0f}",
                f"{g:.3f}" if g is not None else "-"))
    widths = [max(len(x[i]) for x in [head, *out_rows]) for i in range(len(head))]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths,
                                                                                           strict=True)))

    lines = [line(head), "  ".join("-" * w for w in widths)]
    prev = None
    for row, spec_label in zip(out_rows, _row_owners(specs, rows), strict=True):
        if prev is not None and spec_label != prev:
            lines.append("  ".join("-" * w for w in widths))
        lines.append(line(row))
        prev = spec_label
    return "\n".join(lines)


def _row_owners(specs: Sequence[CheckpointSpec], rows: Sequence[dict[str, Any]]) -> list[str]:
    return [spec.label for spec in specs for r in rows if r["checkpoint"] == spec.label]


def plot_success(specs: Sequence[CheckpointSpec], rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Bars per stage per object, trained objects first then untrained (a gap and a label between), one
    panel per checkpoint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = ("#4c9be8", "#e8a34c", "#5cb85c")
    fig, axes = plt.subplots(len(specs), 1, figsize=(max(7.0, 1.1 * 10), 2.8 * len(specs) + 0.6), dpi=110,
                             squeeze=False)
    for ax, spec in zip(axes[:, 0], specs, strict=True):
        mine = sorted((r for r in rows if r["checkpoint"] == spec.label), key=lambda r: not r["seen"])
        xs, x, prev_seen = [], 0.0, None
        for r in mine:
            if prev_seen is not None and r["seen"] != prev_seen:
                x += 0.6  # gap between trained and untrained objects
            xs.append(x)
            prev_seen = r["seen"]
            x += 1.0
        w = 0.26
        for si, (key, label) in enumerate(STAGE_LABELS):
            ax.bar([xi + (si - 1) * w for xi in xs], [r[key] for r in mine], w, color=colors[si],
                   label=label if ax is axes[0, 0] else None)
        ax.set_xticks(xs, [f"{r['object'].replace('_', ' ')}\n({'trained' if r['seen'] else 'untrained'})"
                           for r in mine], fontsize=7)
        ax.set_ylim(0, 122)  # headroom for the legend above the 100 % bars
        ax.set_yticks(range(0, 101, 20))
        ax.set_ylabel("success [%]")
        n = max((r["n"] for r in mine), default=0)
        ax.set_title(f"{spec.label} ({spec.variant}, {spec.exec_mode}), {n} episodes per object", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(fontsize=8, ncol=3, loc="upper center")
    fig.suptitle("Pick-and-place success by stage (sim, lockstep)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def write_results(path: Path, specs: Sequence[CheckpointSpec], results: Sequence[EpisodeResult],
                  rows: Sequence[dict[str, Any]], settings: dict[str, Any]) -> None:
    def clean(v: Any) -> Any:  # JSON has no NaN
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    body = {"settings": settings, "checkpoints": [asdict(s) for s in specs], "summary": list(rows),
            "episodes": [asdict(r) for r in results]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean(body), indent=1, allow_nan=False))


# ------------------------------------------------------------------------------------------ CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", nargs="+", required=True, metavar="CKPT",
                        help="checkpoint folder(s) to compare side by side, or 'replay' (the scripted teleop "
                             "episode's leader served as chunks: the perfect policy)")
    parser.add_argument("--labels", nargs="+", metavar="NAME", help="one name per checkpoint for the table")
    parser.add_argument("--task", default="pick_place", help="sim task (default pick_place)")
    parser.add_argument("--objects", default="foam_ball,softball", metavar="A,B,...",
                        help="comma-separated objects, or 'all' for the nine paper objects "
                             "(default foam_ball,softball)")
    parser.add_argument("--seen", default=None, metavar="A,B,...",
                        help="objects that were in the training data (default: the paper's "
                             "foam_ball,softball)")
    parser.add_argument("--episodes", type=int, default=10, metavar="N",
                        help="episodes per object (default 10)")
    parser.add_argument("--seed", type=int, default=1000, metavar="S",
                        help="seed of the first episode, S+i for episode i (default 1000: start states that "
                             "`biact sim collect` did not train on)")
    parser.add_argument("--deployment", type=Path, default=None, metavar="TOML",
                        help="take the chunk execution settings (timeout, blend, ensembling, schedule) "
                             "from this deployment file's rig, as the arm driver would, for every "
                             "checkpoint (default: each checkpoint's recommended execution, in its "
                             "config.json)")
    parser.add_argument("--rig", default="omx", help="rig of --deployment (default omx)")
    parser.add_argument("--max-s", type=float, default=15.0, help="sim seconds before an episode is cut off")
    parser.add_argument("--replan-s", type=float, default=None, metavar="S",
                        help="a new chunk at least this often in sim time (common.chunk_schedule; default: "
                             "the --deployment rig's, else each checkpoint's: 0.1 Bi-ACT, 0.01 lstm)")
    parser.add_argument("--threshold", type=float, default=None,
                        help="...or when fewer than this fraction of k rows are left (default: the "
                             "--deployment rig's, else the checkpoint's, 0.5)")
    parser.add_argument("--render-size", type=hw_size, default=DEFAULT_RENDER, metavar="HxW",
                        help="size the cameras render at before the policy's resize (default 360x640, the "
                             "recording size)")
    parser.add_argument("--jpeg-quality", type=int, default=DEFAULT_JPEG, metavar="Q",
                        help="JPEG round trip of every observed frame, as recorded frames had (default 90; "
                             "0: raw renders)")
    parser.add_argument("--robot-config", default=None,
                        help="controller TOML (default: the robot's own, common/robots/<robot>.toml)")
    parser.add_argument("--out", type=Path, default=Path("runs/eval"), metavar="DIR",
                        help="results.json, success.png and videos go here (default runs/eval)")
    parser.add_argument("--video", action="store_true", help="write DIR/videos/<model>_<object>_seed<S>.mp4")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")


def _objects(text: str) -> list[str]:
    from sim.objects import OBJECTS

    return list(OBJECTS) if text == "all" else [s.strip() for s in text.split(",") if s.strip()]


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    # the driver logs every mode change at INFO; per episode that is noise between the progress lines
    logging.getLogger("biact.arm_driver").setLevel(logging.WARNING)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    objects = _objects(args.objects)
    seen = _objects(args.seen) if args.seen else None
    out: Path = args.out

    def on_result(r: EpisodeResult) -> None:
        s = "  ".join(f"{label} {'yes' if r.stages.get(k) else 'no '}" for k, label in STAGE_LABELS)
        why = f"  ({r.failure})" if r.failure and not r.success else ""
        tqdm.write(f"{r.checkpoint:14s} {r.object:18s} seed {r.seed:3d}: {s}  {r.sim_s:4.1f} s sim in "
                   f"{r.wall_s:5.1f} s, {r.inferences} chunks{why}")

    from common.chunk_schedule import ChunkSchedule

    chunk_cfg = None  # each checkpoint's own recommended execution
    if args.deployment is not None:
        from services.arm_driver.config import load_driver_config

        chunk_cfg = load_driver_config(args.deployment, args.rig).rig.chunks
    schedule = None
    if args.replan_s is not None or args.threshold is not None:
        base = chunk_cfg.schedule if chunk_cfg is not None else ChunkSchedule()
        try:
            schedule = ChunkSchedule(replan_s=base.replan_s if args.replan_s is None else args.replan_s,
                                     threshold=base.threshold if args.threshold is None else args.threshold)
        except ValueError as exc:
            raise ConfigError("--replan-s/--threshold", "schedule", str(exc)) from None
    t = time.perf_counter()
    specs, results = evaluate(args.checkpoint, objects, args.episodes, task=args.task, seed=args.seed,
                              labels=args.labels, max_s=args.max_s, schedule=schedule,
                              seen_objects=seen, video_dir=out / "videos" if args.video else None,
                              render_size=args.render_size, jpeg_quality=args.jpeg_quality,
                              robot_config=args.robot_config,
                              chunk_cfg=chunk_cfg, on_result=on_result)
    rows = summarize(specs, results)
    print()
    print(format_table(specs, rows))
    settings = {"task": args.task, "objects": objects, "episodes": args.episodes, "seed": args.seed,
                "max_s": args.max_s, "render_size": list(args.render_size),
                "jpeg_quality": args.jpeg_quality,
                "lockstep": True, "wall_s": time.perf_counter() - t,
                # the deployment's table when given, else each checkpoint's own (checkpoints[i].chunks)
                "chunks": asdict(chunk_cfg) if chunk_cfg is not None else "per checkpoint"}
    write_results(out / "results.json", specs, results, rows, settings)
    plot_success(specs, rows, out / "success.png")
    total = sum(r.success for r in results)
    sim_s, wall_s = sum(r.sim_s for r in results), sum(r.wall_s for r in results)
    print(f"\nsuccess (all stages): {total}/{len(results)}; {sim_s:.1f} s simulated in {wall_s:.1f} s")
    print(f"results: {out / 'results.json'}\nsuccess table: {out / 'success.png'}")
    if args.video:
        print(f"videos: {out / 'videos'}/")
    return 0
