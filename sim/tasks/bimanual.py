"""What the three ALPHA-alpha tasks (put_cup_ball, egg_handling, open_cap) share: the objects of the paper's
bimanual experiments, seats that keep a round object where it was put, contact queries (which gripper holds
what, what rests on what), latched stages with a failure reason, and one grasp monitor per (object, gripper)
so a fragile object's break limit is watched at 1 kHz (sim.tasks.grasp_physics).

The objects' physical values follow docs/physics.md's rules (stiffness at a finger, friction, damage); their
derivations are in each ObjectSpec's notes and in docs/bimanual.md.

Frames: the scene's followers stand at y = +-0.2 facing +x ("left" at +y, sim.robots.alpha); task positions
are world coordinates on the table (z = 0 is its top).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from sim.object_spec import Damage, ObjectSpec, Part
from sim.tasks.grasp_physics import GraspMonitor, add_grasp_sensors

PAIRS = ("left", "right")
REST_SPEED = 0.05  # m/s: slower than this and touching its support, an object rests
LIFT_MIN = 0.012  # m above where it started before a grasp counts as a pick
FALLEN_Z = -0.05  # below the table top: it fell off


def _cup_wall(
    n: int, radius: float, r_capsule: float, half_len: float, z: float, share: float
) -> tuple[Part, ...]:
    return tuple(
        Part("capsule", (r_capsule, half_len), (radius * math.cos(a), radius * math.sin(a), z), share / n)
        for a in (2 * math.pi * i / n for i in range(n))
    )


CUP = ObjectSpec(
    "cup",
    52,
    20,
    "high",
    False,
    (
        Part("cylinder", (0.024, 0.002), (0.0, 0.0, 0.002), 0.25),
        *_cup_wall(20, 0.022, 0.004, 0.026, 0.034, 0.75),
    ),
    stiffness_n_per_m=20_000,
    friction=0.45,
    rgba=(0.2, 0.55, 0.85, 1),
    notes="stiff plastic tumbler (PP, 1.5 mm wall): ring stiffness of a short tube at the rim, tens of kN/m; "
    "open top, 36 mm clear inside; the wall is 20 upright capsules (MuJoCo has no hollow primitive)",
)
BALL = ObjectSpec(
    "ball",
    32,
    12,
    "medium",
    False,
    (Part("sphere", (0.016,), (0.0, 0.0, 0.016), 1.0),),
    stiffness_n_per_m=8_000,
    friction=0.8,
    rgba=(0.9, 0.25, 0.2, 1),
    notes="rubber toy ball: Hertz contact of a 32 mm rubber sphere (E ~ 2 MPa) linearized at 3 N",
)
EGG = ObjectSpec(
    "egg",
    44,
    58,
    "very_high",
    False,
    (Part("ellipsoid", (0.022, 0.022, 0.0285), (0.0, 0.0, 0.0285), 1.0),),
    stiffness_n_per_m=120_000,
    friction=0.4,
    damage=Damage(break_force_n=30.0),
    rgba=(0.96, 0.9, 0.8, 1),
    notes="hen egg (44 x 57 mm, 58 g): shell stiffness about 120 N/mm and static failure at 30-40 N "
    "(compression between plates, poultry-science literature); the lower end is the limit, since a "
    "finger's contact is smaller than a plate's",
)
BOTTLE = ObjectSpec(
    "bottle",
    44,
    120,
    "high",
    False,
    (
        Part("cylinder", (0.022, 0.035), (0.0, 0.0, 0.035), 0.92),
        Part("cylinder", (0.011, 0.006), (0.0, 0.0, 0.076), 0.08),
    ),
    stiffness_n_per_m=15_000,
    friction=0.45,
    rgba=(0.7, 0.85, 0.95, 0.8),
    notes="small full PET bottle (44 mm, 70 mm body, 110 ml of water): the liquid stiffens the wall "
    "(tens of kN/m at a finger); a full bottle has no free surface to slosh",
)
CAP = ObjectSpec(
    "cap",
    30,
    4,
    "very_high",
    False,
    (Part("cylinder", (0.015, 0.009), (0.0, 0.0, 0.009), 1.0),),
    stiffness_n_per_m=60_000,
    friction=0.7,
    rgba=(0.2, 0.3, 0.8, 1),
    notes="ribbed HDPE cap: rigid at a finger; the ribs give a high friction coefficient",
)


def seat_height(a: float, c: float, ring_radius: float, ball_radius: float, ball_z: float) -> float:
    """Height of the centre of an upright ellipsoid (semi-axes a, a, c) resting on a ring of spheres
    (radius ball_radius, centres on a circle of ring_radius at height ball_z)."""
    th = np.linspace(-math.pi, math.pi, 8000)
    xs, zs = a * np.cos(th), c * np.sin(th)
    lo, hi = ball_z - c, ball_z + c + ball_radius
    for _ in range(60):
        h = 0.5 * (lo + hi)
        inside = (ring_radius / a) ** 2 + ((ball_z - h) / c) ** 2 < 1.0
        gap = -1.0 if inside else np.min(np.hypot(xs - ring_radius, zs + h - ball_z)) - ball_radius
        lo, hi = (lo, h) if gap > 0 else (h, hi)
    return 0.5 * (lo + hi)


SEAT_BALLS = 8
SEAT_BALL_R = 0.005


def add_seat(
    body: mujoco.MjsBody,
    name: str,
    ring_radius: float,
    z: float,
    rgba: tuple[float, float, float, float] = (0.55, 0.5, 0.45, 1),
) -> None:
    """A ring of small spheres at height z on `body`: a round object set on it stays put (an egg cup)."""
    for i in range(SEAT_BALLS):
        a = 2 * math.pi * i / SEAT_BALLS
        g = body.add_geom(
            name=f"{name}_s{i}",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[SEAT_BALL_R, 0, 0],
            pos=[ring_radius * math.cos(a), ring_radius * math.sin(a), z],
            rgba=list(rgba),
        )
        g.friction = [0.8, 0.01, 0.001]
        g.condim = 4


def add_stand(spec: mujoco.MjSpec, name: str, pos: tuple[float, float], ring_radius: float) -> mujoco.MjsBody:
    """A heavy free stand (a 6 mm disc) with a seat on top: where a round object waits to be picked."""
    body = spec.worldbody.add_body(name=name, pos=[pos[0], pos[1], 0.0])
    body.add_freejoint(name=f"{name}_free")
    g = body.add_geom(
        name=f"{name}_base",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[ring_radius + 0.01, 0.003, 0],
        pos=[0, 0, 0.003],
        mass=0.3,
        rgba=[0.55, 0.5, 0.45, 1],
    )
    g.friction = [1.0, 0.01, 0.001]
    add_seat(body, name, ring_radius, 0.006 + SEAT_BALL_R)
    return body


@dataclass
class Stages:
    """Latched stages in order, plus a failure and its reason."""

    names: tuple[str, ...]
    done: dict[str, bool] = field(default_factory=dict)
    failed: bool = False
    reason: str = ""

    def __post_init__(self) -> None:
        self.done = {n: False for n in self.names}

    def latch(self, name: str) -> None:
        self.done[name] = True

    def fail(self, reason: str) -> None:
        if not self.failed:
            self.failed, self.reason = True, reason

    @property
    def next(self) -> str | None:
        return next((n for n in self.names if not self.done[n]), None)

    def as_dict(self) -> dict[str, bool]:
        return {**self.done, "failed": self.failed}


@dataclass
class FreeBody:
    """Indices of one free body in a compiled model."""

    body: int
    qadr: int
    dadr: int

    @classmethod
    def bind(cls, m: mujoco.MjModel, name: str) -> FreeBody:
        b = m.body(name).id
        j = m.body_jntadr[b]
        return cls(b, int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]))

    def place(self, d: mujoco.MjData, xyz: np.ndarray, yaw: float = 0.0) -> None:
        d.qpos[self.qadr : self.qadr + 3] = xyz
        d.qpos[self.qadr + 3 : self.qadr + 7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        d.qvel[self.dadr : self.dadr + 6] = 0.0

    def pos(self, d: mujoco.MjData) -> np.ndarray:
        """The body's origin (an object's bottom centre when upright)."""
        return d.xpos[self.body]

    def com(self, d: mujoco.MjData) -> np.ndarray:
        """Its centre of mass: where a ball or a leaning egg is, whatever it turned by."""
        return d.xipos[self.body]

    def speed(self, d: mujoco.MjData) -> float:
        return float(np.linalg.norm(d.qvel[self.dadr : self.dadr + 3]))

    def tilt(self, d: mujoco.MjData) -> float:
        """Angle (rad) of the body's z axis from vertical."""
        return float(math.acos(min(1.0, max(-1.0, d.xmat[self.body][8]))))


class BimanualTask:
    """Base of the ALPHA-alpha tasks: both pairs, contact queries, grasp monitors, latched stages."""

    name = ""
    robot = "alpha"
    stage_names: tuple[str, ...] = ()
    object_name = ""
    # (object body, pair whose gripper may hold it, ObjectSpec): one grasp monitor each
    monitored: tuple[tuple[str, str, ObjectSpec], ...] = ()

    def __init__(
        self,
        pairs: tuple[str, ...] = PAIRS,
        object_name: str | None = None,
        pick_deadline_s: float | None = None,
    ) -> None:
        if tuple(pairs) != PAIRS:
            from common.errors import ConfigError

            raise ConfigError("--task", "task", f"{self.name} needs the pairs {PAIRS}, got {tuple(pairs)}")
        if object_name not in (None, "", self.object_name):
            raise ValueError(
                f"task {self.name} has its own objects ({self.object_name}), not {object_name!r}"
            )
        self.pairs = tuple(pairs)
        self.pair = pairs[0]  # what single-pair code (recording, the session) takes as the rig's pair
        self.base = {p: np.zeros(3) for p in pairs}
        self.state = Stages(self.stage_names)
        self.monitors: dict[str, GraspMonitor] = {}
        self.start: dict[str, Any] = {}  # the episode's randomized start (reported with the result)
        self.pick_deadline_s = pick_deadline_s
        self._model: Any = None
        self._fingers: dict[str, tuple[int, int]] = {}
        self._table = -1

    # -- build -----------------------------------------------------------------------------------------
    def build(self, scene: Any) -> None:
        for p in self.pairs:
            self.base[p] = np.asarray(scene.follower_base[p], dtype=float)
        self.build_objects(scene.spec)
        for body, pair, _obj in self.monitored:
            f = f"{pair}_follower"
            add_grasp_sensors(scene.spec, f"grasp_{body}", body, (f"{f}_finger_l", f"{f}_finger_r"), "table")

    def build_objects(self, spec: mujoco.MjSpec) -> None:
        raise NotImplementedError

    # -- episode -----------------------------------------------------------------------------------------
    def reset(self, world: Any, seed: int) -> None:
        m, d = world.model, world.data
        if self._model is not m:
            self._bind(m)
            self.monitors = {
                body: GraspMonitor(m, obj, f"grasp_{body}", body, f"{pair}_follower_grip_center")
                for body, pair, obj in self.monitored
            }
            self._model = m
        rng = np.random.default_rng(seed)
        self.start = self.place_objects(d, rng)
        mujoco.mj_forward(m, d)
        self.state = Stages(self.stage_names)
        for body, mon in self.monitors.items():
            mon.reset()
            world.monitors[f"grasp_{body}"] = mon
        self.on_reset(world)

    def place_objects(self, d: mujoco.MjData, rng: np.random.Generator) -> dict[str, Any]:
        raise NotImplementedError

    def on_reset(self, world: Any) -> None:  # noqa: B027 - optional hook
        pass

    def _bind(self, m: mujoco.MjModel) -> None:
        self._fingers = {
            p: (m.body(f"{p}_follower_finger_l").id, m.body(f"{p}_follower_finger_r").id) for p in self.pairs
        }
        self._table = m.geom("table").id
        self.bind(m)

    def bind(self, m: mujoco.MjModel) -> None:
        raise NotImplementedError

    # -- contacts ------------------------------------------------------------------------------------------
    def touching(self, world: Any, body: int) -> set[int]:
        """Bodies in contact with `body` (the table's geom counts as body -1)."""
        m, d = world.model, world.data
        out: set[int] = set()
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            b1, b2 = m.geom_bodyid[g1], m.geom_bodyid[g2]
            if b1 == body:
                out.add(-1 if g2 == self._table else int(b2))
            elif b2 == body:
                out.add(-1 if g1 == self._table else int(b1))
        return out

    def held_by(self, touch: set[int], pair: str) -> bool:
        fl, fr = self._fingers[pair]
        return fl in touch and fr in touch

    def touched_by_any_gripper(self, touch: set[int]) -> bool:
        return any(f in touch for fs in self._fingers.values() for f in fs)

    def damage(self) -> str:
        """The first damage any monitor saw ("" if none)."""
        return next(
            (f"{body}: {mon.record.damage_detail}" for body, mon in self.monitors.items() if mon.damaged), ""
        )

    def physics(self) -> dict[str, float | str]:
        """Each monitored object's grasp record, keys `<body>.<field>`, plus the task's own figures."""
        out: dict[str, float | str] = {}
        for body, mon in self.monitors.items():
            for k, v in mon.record.as_dict().items():
                out[f"{body}.{k}"] = v
        out.update(self.extra_physics())
        out.update({f"start.{k}": v for k, v in self.start.items()})
        return out

    def extra_physics(self) -> dict[str, float | str]:
        return {}

    def stages(self, world: Any) -> dict[str, bool]:
        s = self.state
        if s.failed or s.next is None:
            return s.as_dict()
        dmg = self.damage()
        if dmg:
            s.fail(dmg)
            return s.as_dict()
        if (
            self.pick_deadline_s is not None
            and not s.done[self.stage_names[0]]
            and world.tick * world.dt > self.pick_deadline_s
        ):
            s.fail(f"not picked up by {self.pick_deadline_s:.1f} s")
            return s.as_dict()
        self.score(world, s)
        return s.as_dict()

    def score(self, world: Any, s: Stages) -> None:
        raise NotImplementedError


__all__ = [
    "BALL",
    "BOTTLE",
    "CAP",
    "CUP",
    "EGG",
    "PAIRS",
    "BimanualTask",
    "FreeBody",
    "Stages",
    "add_seat",
    "add_stand",
    "seat_height",
]
