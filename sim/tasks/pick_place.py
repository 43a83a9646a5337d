"""Pick-and-place on OpenMANIPULATOR-X (the paper's unimanual task): take the object from the pick area to the
place area. Stages, from world state (DESIGN.md 7):

- Pick #1: the object is held between both follower fingers and off the table;
- Move #2: still held, it has been carried over the place area;
- Place #3: it rests on the table inside the place area, released.

Stages latch in order. Dropping the object anywhere but the place area after the pick fails the episode:
nothing after it can latch, as in the paper ("any dropping outside the designated place area was considered a
failure"). So does damaging it: a GraspMonitor (sim.tasks.grasp_physics) watches the contacts every tick, and
a broken or crushed object ends the episode as a failure whose reason names the force or the strain.
`physics()` returns that monitor's record (grip force, slip, deformation, damage) for the episode result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim.objects import ObjectSpec, add_object, get_object
from sim.tasks.grasp_physics import GraspMonitor, add_grasp_sensors

STAGES = ("pick", "move", "place")

# Areas in the follower's base frame (m): the pick area on its right, the place area on its left.
PICK_CENTER = (0.19, -0.10)
PICK_HALF = 0.035  # square marker half-size
PLACE_CENTER = (0.19, 0.10)
PLACE_RADIUS = 0.05
# Object start offset from the pick centre, uniform per axis (m); the yaw is uniform over the full circle.
# The default +-15 mm is the demo's (its policy and the README's demo figures were measured with it); an
# episode may ask for another (episode meta "start_jitter_m", PickPlaceTask.start_jitter): the unimanual
# experiment's protocol randomizes more widely. At most the pick marker's half-size, so the object's centre
# always starts on the marker.
START_JITTER = 0.015
LIFT_MIN = 0.015  # m above its start height before a grasp counts as a pick
REST_SPEED = 0.05  # m/s: an object slower than this and touching the table is resting
# sim.robots.omx puts the pads 16 mm off the centre line at slide 0, a 12-70 mm stroke; the real gripper's
# is 20-75 mm, and a 66 mm softball needs room to pass between the fingers. Moving the pads out by this much
# gives 17-75 mm.
PAD_SHIFT = 0.0025
PAD_INNER_AT_ZERO = 0.016 + PAD_SHIFT


@dataclass
class StageState:
    pick: bool = False
    move: bool = False
    place: bool = False
    failed: bool = False
    reason: str = ""

    def as_dict(self) -> dict[str, bool]:
        return {"pick": self.pick, "move": self.move, "place": self.place, "failed": self.failed}


def start_jitter_from(value: object) -> float:
    """An episode's "start_jitter_m" (None: the default START_JITTER) as metres, or ValueError naming the
    allowed range: a spread past the pick marker would start objects off it, a negative one is no spread."""
    if value is None:
        return START_JITTER
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not 0.0 <= value <= PICK_HALF:
        raise ValueError(f"start_jitter_m {value!r}: a number of metres from 0 to {PICK_HALF} (the pick "
                         "marker's half-size)")
    return float(value)


@dataclass
class PickPlaceTask:
    """One object, one follower. `pair` names the leader/follower pair in the sim.robots scene."""

    object_name: str = "foam_ball"
    pair: str = "arm"
    name: str = "pick_place"
    robot: str = "omx"
    stage_names: tuple[str, ...] = STAGES
    obj: ObjectSpec = field(init=False)
    base: np.ndarray = field(init=False, default_factory=lambda: np.zeros(3))
    start_pos: np.ndarray = field(init=False, default_factory=lambda: np.zeros(3))
    start_yaw: float = field(init=False, default=0.0)
    state: StageState = field(init=False, default_factory=StageState)
    monitor: GraspMonitor | None = field(init=False, default=None)
    # sim time (s) by which the object must be up, or the episode fails ("not picked up"); None: no limit.
    # A replay or a scripted plan knows when its lift ends; waiting past it only burns simulation.
    pick_deadline_s: float | None = None
    start_jitter: float = START_JITTER  # m, per axis: the next reset's spread (start_jitter_from checks it)
    _monitor_model: object = field(init=False, default=None)
    _ids: dict[str, object] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.obj = get_object(self.object_name)

    @property
    def _sensor_prefix(self) -> str:
        return f"grasp_{self.pair}"

    # -- geometry ------------------------------------------------------------------------------------------
    def world_xy(self, local_xy: tuple[float, float]) -> np.ndarray:
        return self.base[:2] + np.asarray(local_xy)

    @property
    def pick_center(self) -> np.ndarray:
        return self.world_xy(PICK_CENTER)

    @property
    def place_center(self) -> np.ndarray:
        return self.world_xy(PLACE_CENTER)

    # -- build ---------------------------------------------------------------------------------------------
    def build(self, scene) -> None:  # noqa: ANN001 (sim.robots.omx.Scene)
        """Add the object (at the pick area's centre; reset moves it) and the two area markers."""
        self.base = np.asarray(scene.follower_base[self.pair], dtype=float)
        spec: mujoco.MjSpec = scene.spec
        widen_gripper(scene)
        px, py = self.pick_center
        add_object(spec, self.obj, (px, py, 0.0), body_name="object", timestep=spec.option.timestep)
        f = f"{self.pair}_follower"
        add_grasp_sensors(spec, self._sensor_prefix, "object", (f"{f}_finger_l", f"{f}_finger_r"), "table")
        marker = dict(contype=0, conaffinity=0, group=2)
        spec.worldbody.add_geom(name="pick_area", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[px, py, 0.0004],
                                size=[PICK_HALF, PICK_HALF, 0.0004], rgba=[0.2, 0.5, 0.9, 0.6], **marker)
        qx, qy = self.place_center
        spec.worldbody.add_geom(name="place_area", type=mujoco.mjtGeom.mjGEOM_CYLINDER, pos=[qx, qy, 0.0004],
                                size=[PLACE_RADIUS, 0.0004, 0], rgba=[0.2, 0.8, 0.3, 0.6], **marker)

    # -- episode -------------------------------------------------------------------------------------------
    def reset(self, world, seed: int) -> None:  # noqa: ANN001 (sim.world.SimWorld)
        """Put the object at a seeded random pose inside the pick area, at rest, and clear the stages."""
        m, d = world.model, world.data
        rng = np.random.default_rng(seed)
        self._bind(m)
        off = rng.uniform(-self.start_jitter, self.start_jitter, 2)
        yaw = float(rng.uniform(-math.pi, math.pi))
        self.start_pos = np.array([*(self.pick_center + off), 0.0005])
        self.start_yaw = yaw
        adr = self._ids["qadr"]
        d.qpos[adr:adr + 3] = self.start_pos
        d.qpos[adr + 3:adr + 7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        d.qvel[self._ids["dofs"]] = 0.0  # the free joint and any sloshing liquid at rest
        d.qpos[self._ids["slosh_q"]] = 0.0
        mujoco.mj_forward(m, d)
        self.state = StageState()
        if self._monitor_model is not m:
            self.monitor = GraspMonitor(m, self.obj, self._sensor_prefix, "object",
                                        f"{self.pair}_follower_grip_center")
            self._monitor_model = m
        assert self.monitor is not None
        self.monitor.reset()
        world.monitors[f"grasp_{self.pair}"] = self.monitor

    def physics(self) -> dict[str, float | str]:
        """What force did to the object this episode (sim.tasks.grasp_physics.GraspRecord as a dict)."""
        return self.monitor.record.as_dict() if self.monitor is not None else {}

    def object_position(self, world) -> np.ndarray:  # noqa: ANN001
        return world.data.xpos[self._ids["body"]].copy()

    def object_yaw(self, world) -> float:  # noqa: ANN001
        q = world.data.xquat[self._ids["body"]]
        return 2.0 * math.atan2(q[3], q[0])

    def contacts(self, world) -> tuple[bool, bool, bool, bool]:  # noqa: ANN001
        """(left finger, right finger, table, anything else) touching the object now."""
        m, d = world.model, world.data
        body = self._ids["body"]
        fl, fr, table = self._ids["finger_l"], self._ids["finger_r"], self._ids["table"]
        left = right = on_table = other = False
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            b1, b2 = m.geom_bodyid[g1], m.geom_bodyid[g2]
            if b1 == body:
                g, b = g2, b2
            elif b2 == body:
                g, b = g1, b1
            else:
                continue
            if b == fl:
                left = True
            elif b == fr:
                right = True
            elif g == table:
                on_table = True
            else:
                other = True
        return left, right, on_table, other

    def stages(self, world) -> dict[str, bool]:  # noqa: ANN001
        """Update the latched stages from the current world state and return them (plus 'failed')."""
        s = self.state
        if s.failed or s.place:
            return s.as_dict()
        d = world.data
        if self.monitor is not None and self.monitor.damaged:
            s.failed, s.reason = True, self.monitor.record.damage_detail
            return s.as_dict()
        pos = d.xpos[self._ids["body"]]
        left, right, on_table, _ = self.contacts(world)
        held = left and right
        off_table = not on_table and pos[2] > self.start_pos[2] + LIFT_MIN
        dist = float(np.hypot(*(pos[:2] - self.place_center)))
        over_place = dist < PLACE_RADIUS + 0.01
        if pos[2] < -0.05:
            s.failed, s.reason = True, "fell off the table"
        elif not s.pick:
            if held and off_table:
                s.pick = True
            elif self.pick_deadline_s is not None and world.tick * world.dt > self.pick_deadline_s:
                s.failed, s.reason = True, f"not picked up by {self.pick_deadline_s:.1f} s"
        else:
            if on_table and not over_place and not held:
                s.failed, s.reason = True, "dropped outside the place area"
            elif not s.move:
                if held and over_place:
                    s.move = True
                elif not held and not on_table and not (left or right):
                    pass  # in the air after slipping: the table contact decides
            else:
                dadr = self._ids["dadr"]
                speed = float(np.linalg.norm(d.qvel[dadr:dadr + 3]))
                if on_table and not (left or right) and dist < PLACE_RADIUS and speed < REST_SPEED:
                    s.place = True
        return s.as_dict()

    def _bind(self, m: mujoco.MjModel) -> None:  # noqa: D102
        body = m.body("object").id
        jnt = m.body_jntadr[body]
        subtree = [b for b in range(m.nbody) if b == body or m.body_rootid[b] == body]
        joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] in subtree]
        dofs = [int(m.jnt_dofadr[j]) + k for j in joints
                for k in range(6 if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else 1)]
        self._ids = {
            "body": body,
            "qadr": int(m.jnt_qposadr[jnt]),
            "dadr": int(m.jnt_dofadr[jnt]),
            "dofs": np.array(dofs, dtype=np.int64),
            "slosh_q": np.array([int(m.jnt_qposadr[j]) for j in joints if j != jnt], dtype=np.int64),
            "finger_l": m.body(f"{self.pair}_follower_finger_l").id,
            "finger_r": m.body(f"{self.pair}_follower_finger_r").id,
            "table": m.geom("table").id,
        }


def widen_gripper(scene, shift: float = PAD_SHIFT) -> None:  # noqa: ANN001 (sim.robots.omx.Scene)
    """Move every arm's finger pads and plates outward by `shift` (see PAD_SHIFT)."""
    spec: mujoco.MjSpec = scene.spec
    for arm in scene.arms.values():
        for side, sign in (("l", 1.0), ("r", -1.0)):
            dy = sign * shift
            for k in range(2):
                g = spec.geom(arm.mj(f"pad_{side}{k}"))
                ft = list(g.fromto)
                ft[1] += dy
                ft[4] += dy
                g.fromto = ft
            plate = spec.geom(arm.mj(f"finger_{side}_plate"))
            pos = list(plate.pos)
            pos[1] += dy
            plate.pos = pos
