"""The one place that builds a sim rig's world: the scene of the robot with the task's objects, the compiled
world, the task, the scripted operator (when the task has one) and the home pose every episode starts from.
The arm driver's sim backend (services.arm_driver.sim_backend) builds its world with `make_sim_world`; the
controller and the loop come from services/, which sim/ must not import.

    w = make_sim_world("omx", ("main",), "pick_place", "foam_ball")
    reset_episode(w, seed=3)     # arms at home, object at the seed's pose, the operator's plan made
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import ConfigError
from sim.kinematics.omx import OmxKinematics
from sim.operators.pick_place import GRIP_CENTER_OFFSET, OperatorParams, PickPlaceOperator
from sim.tasks import make_task

# Where both arms start: the grip centre 16 cm in front of the follower, 12 cm up, pitched down.
HOME_GRIP = (0.16, 0.0, 0.12)
HOME_PITCH = 1.2
HOME_GRIPPER = 0.5  # motor rad, half open


@dataclass
class SimWorldSetup:
    """What make_sim_world built. `home_q` and `kinematics` are None where the task defines no home pose, and
    `operator` where it has no scripted operator or none was asked for."""

    robot: str
    pairs: tuple[str, ...]
    scene: Any  # sim.robots.omx.Scene
    world: Any  # sim.world.SimWorld
    task: Any  # sim.tasks.Task or None
    operator: PickPlaceOperator | None
    home_q: np.ndarray | None
    kinematics: OmxKinematics | None

    @property
    def pair(self) -> str:
        """The pair the task and its operator work with."""
        return getattr(self.task, "pair", None) or self.pairs[0]


def omx_home(kin: OmxKinematics) -> np.ndarray:
    q = kin.ik(kin.to_world(np.array(HOME_GRIP)), HOME_PITCH)
    assert q is not None, "home pose must be reachable"
    return np.r_[q, HOME_GRIPPER]


SCENES = ("omx", "alpha")


def make_sim_world(robot: str = "omx", pairs: tuple[str, ...] = ("arm",), task_name: str = "",
                   object_name: str | None = None, *, world_seed: int = 0, operator: bool = True,
                   params: OperatorParams | None = None, scene: Any = None,
                   sensing: Any = "xm430") -> SimWorldSetup:
    """Scene -> task.build -> SimWorld -> operator. `operator=False` leaves the task unscripted (an
    autonomous-only rig). `scene`: an uncompiled sim.robots Scene to use instead of the robot's standard one
    (a test rig with a wall in it). `sensing` (sim.motor_model.Sensing or its name): how far the plant departs
    from the controller's model. Raises ConfigError for a robot or task this simulation does not have."""
    from sim.world import SimWorld

    if scene is None:
        if robot == "omx":
            from sim.robots import omx as scenes
        elif robot == "alpha":
            from sim.robots import alpha as scenes
        else:
            raise ConfigError("--robot", "robot", f"no sim model of {robot!r}", ", ".join(SCENES))
        scene = scenes.build_scene(tuple(pairs))
    task = None
    if task_name:
        kw: dict[str, Any] = {"pair": pairs[0]}
        if object_name:
            kw["object_name"] = object_name
        task = make_task(task_name, **kw)
        if getattr(task, "robot", robot) != robot:
            raise ConfigError("--task", "task", f"task {task_name!r} runs on {task.robot!r}, not {robot!r}")
        task.build(scene)
    world = SimWorld(scene, seed=world_seed, sensing=sensing)
    op = home = kin = None
    if task is not None and robot == "omx" and task_name == "pick_place":
        # Every episode of this task starts at the same home pose, scripted or autonomous: a policy starts
        # where its demonstrations started.
        base = tuple(float(v) for v in scene.follower_base[task.pair])
        kin = OmxKinematics(base_pos=base, ee_offset=GRIP_CENTER_OFFSET)
        home = omx_home(kin)
        if operator:
            op = PickPlaceOperator(task.obj, kin, params or OperatorParams())
    if task is not None:
        task.reset(world, world_seed)
    return SimWorldSetup(robot=robot, pairs=tuple(pairs), scene=scene, world=world, task=task, operator=op,
                         home_q=home, kinematics=kin)


@dataclass
class EpisodeSetup:
    """What reset_episode() decided: the seed, where the object started, the operator's plan length."""

    seed: int
    object_start: np.ndarray | None
    planned_s: float


def reset_episode(s: SimWorldSetup, seed: int) -> EpisodeSetup:
    """The start of an episode: the world reset with the seed, both arms of the task's pair at home, the
    object at the seed's pose, and the operator's plan made from what it sees."""
    world, task, op = s.world, s.task, s.operator
    world.reset(seed=seed)
    if s.home_q is not None:
        for role in ("leader", "follower"):
            world.set_joint_positions(f"{s.pair}_{role}", s.home_q)
    if task is None:
        return EpisodeSetup(seed=seed, object_start=None, planned_s=0.0)
    task.reset(world, seed)
    planned = 0.0
    if op is not None:
        rng = np.random.default_rng(seed + 7919)
        op.plan(task.object_position(world), task.object_yaw(world), task.place_center,
                world.joint_positions(f"{s.pair}_leader"), rng)
        planned = op.duration
    return EpisodeSetup(seed=seed, object_start=task.object_position(world), planned_s=planned)
