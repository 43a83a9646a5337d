"""OpenMANIPULATOR-X (ROBOTIS) as an MjSpec: leader/follower pairs on one table, torque-driven like XM430s.

Kinematics and joint limits follow ROBOTIS' public `open_manipulator.urdf.xacro`; masses
are approximate (XM430 82 g plus brackets). The model is written here with `mujoco.MjSpec`, so tasks add
objects and cameras to `Scene.spec` before `SimWorld` compiles it.

Per arm (name `<pair>_<role>`, role "leader" or "follower"), all MuJoCo element names are prefixed `<arm>_`:
- joints `j1..j4` (hinges) and `gripper` (slide, metres, positive = open) with a mirrored slide `gripper_sub`
  tied to it by a joint equality, so one motor drives both fingers (as the real rack does);
- motor actuators `<arm>_motor_<joint>` whose ctrl is the MOTOR torque in N*m at the output shaft (the
  gripper's has gear 1/GRIPPER_M_PER_RAD, so its motor angle is slide / GRIPPER_M_PER_RAD);
- "hand" actuators `<arm>_hand_<joint>` (same transmission): where a scripted operator applies torque;
- sites `<arm>_ee` (tool centre point, 0.126 m past joint 4) and bodies `<arm>_link1..link5`, finger bodies
  `<arm>_finger_l/_r` with two capsule pads each (a groove that cradles round objects).
Cameras: `overhead`, `side` (world) and `gripper` on the follower's wrist (with several pairs, one
`<pair>_gripper` per follower).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

JOINTS: tuple[str, ...] = ("j1", "j2", "j3", "j4", "gripper")
ROLES: tuple[str, ...] = ("leader", "follower")

# Rack-and-pinion of the gripper: finger travel per motor radian. Chosen so the 29 mm finger stroke is about
# 1.45 rad of motor travel; the real value is a calibration item.
GRIPPER_M_PER_RAD = 0.02

# Limits from the URDF (rad; gripper in metres).
LIMITS: dict[str, tuple[float, float]] = {
    "j1": (-0.9 * math.pi, 0.9 * math.pi),
    "j2": (-0.57 * math.pi, 0.5 * math.pi),
    "j3": (-0.3 * math.pi, 0.44 * math.pi),
    "j4": (-0.57 * math.pi, 0.65 * math.pi),
    "gripper": (-0.010, 0.019),
}

# Motor-side joint parameters (XM430-W350 reflected through its 353.5:1 gear). Armature: rotor ~0.7e-7 kg*m^2
# times the gear ratio squared. Friction: the gearbox's Coulomb and viscous terms. The gripper's slide sees
# the same motor divided by the transmission squared.
ARMATURE = 0.009
FRICTIONLOSS = 0.03
DAMPING = 0.02
GRIPPER_ARMATURE = 0.004  # the gripper motor carries no arm load; a lighter reflected inertia is plausible
# The gripper's range ends at the rack's mechanical stops, which do not give. MuJoCo's default joint limit is
# a soft spring (default solref): a contact that pushes a finger open harder than the gripper's current cap
# can resist (the arm folded onto its own base drives a finger into it) sank it far enough past the limit to
# read past pos_max, which no controller can prevent. So a hard stop: the shortest time constant MuJoCo keeps
# stable (two timesteps of the world; its refsafe raises it at coarser steps) and an impedance near 1.
GRIPPER_STOP_SOLREF = (0.002, 1.0)
GRIPPER_STOP_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)


@dataclass
class ArmLayout:
    """What SimWorld and SimBus need to find one arm in the compiled model."""

    name: str
    pair: str
    role: str
    joints: tuple[str, ...] = JOINTS
    # motor-space scale per joint: motor angle = joint coordinate * scale
    scale: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0 / GRIPPER_M_PER_RAD)
    limits: dict[str, tuple[float, float]] = field(default_factory=lambda: dict(LIMITS))  # joint units
    wrist_link: str = "link5"  # the body that carries the end-effector site and the fingers
    robot: str = "omx"

    def mj(self, what: str) -> str:
        return f"{self.name}_{what}"

    @property
    def joint_names(self) -> list[str]:
        return [self.mj(j) for j in self.joints]

    @property
    def motor_names(self) -> list[str]:
        return [self.mj(f"motor_{j}") for j in self.joints]

    @property
    def hand_names(self) -> list[str]:
        return [self.mj(f"hand_{j}") for j in self.joints]

    @property
    def ee_site(self) -> str:
        return self.mj("ee")

    @property
    def ee_body(self) -> str:
        return self.mj(self.wrist_link)

    @property
    def pos_limits(self) -> np.ndarray:
        """[J, 2] joint limits in motor space (rad)."""
        pairs = zip(self.joints, self.scale, strict=True)
        return np.array([[self.limits[j][0] * s, self.limits[j][1] * s] for j, s in pairs])


@dataclass
class Scene:
    """An uncompiled scene: the MjSpec plus the arms in it. Add objects to `spec`, then build a SimWorld."""

    spec: mujoco.MjSpec
    arms: dict[str, ArmLayout] = field(default_factory=dict)
    robot: str = "omx"
    # where the follower of each pair stands (world xyz), so tasks place objects relative to it
    follower_base: dict[str, np.ndarray] = field(default_factory=dict)

    def pairs(self) -> list[str]:
        seen: list[str] = []
        for a in self.arms.values():
            if a.pair not in seen:
                seen.append(a.pair)
        return seen


def look_quat(forward: tuple[float, float, float], up: tuple[float, float, float]) -> list[float]:
    """Quaternion of a MuJoCo camera (which looks along its -z with +y up) that looks along `forward`."""
    z = -np.asarray(forward, float)
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.column_stack([x, y, z]).ravel())
    return list(q)


def _material(spec: mujoco.MjSpec, name: str, rgba: tuple[float, float, float, float]) -> str:
    m = spec.add_material(name=name)
    m.rgba = list(rgba)
    return name


def _hinge(body: mujoco.MjsBody, name: str, axis: tuple[float, float, float]) -> None:
    lo, hi = LIMITS[name.rsplit("_", 1)[1]]
    j = body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis))
    j.range = [lo, hi]
    j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    j.armature = ARMATURE
    j.frictionloss = FRICTIONLOSS
    j.damping = [DAMPING, 0, 0]


def _capsule(body: mujoco.MjsBody, frm: tuple[float, ...], to: tuple[float, ...], r: float, mass: float,
             mat: str, name: str = "") -> mujoco.MjsGeom:
    g = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=list(frm) + list(to),
                      size=[r, 0, 0])
    g.mass = mass
    g.material = mat
    return g


def _box(body: mujoco.MjsBody, pos: tuple[float, ...], half: tuple[float, ...], mass: float, mat: str,
         name: str = "") -> mujoco.MjsGeom:
    g = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(pos), size=list(half))
    g.mass = mass
    g.material = mat
    return g


def add_gripper(spec: mujoco.MjSpec, wrist: mujoco.MjsBody, n, finger_x: float) -> None:  # noqa: ANN001
    """The OpenMANIPULATOR-X gripper on `wrist`: two slide fingers `finger_x` along its x axis, 21 mm either
    side, coupled by a joint equality so one motor (on `gripper`) drives both; two capsule pads per finger."""
    finger_mat = "omx_pad"
    for side, sign in (("l", 1.0), ("r", -1.0)):
        fb = wrist.add_body(name=n(f"finger_{side}"), pos=[finger_x, sign * 0.021, 0])
        jn = n("gripper") if side == "l" else n("gripper_sub")
        j = fb.add_joint(name=jn, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, sign, 0])
        j.range = list(LIMITS["gripper"])
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.solref_limit = list(GRIPPER_STOP_SOLREF)
        j.solimp_limit = list(GRIPPER_STOP_SOLIMP)
        j.damping = [0.5, 0, 0]
        # the motor's reflected inertia, half on each finger: the coupled pair moves the same, and each
        # finger's contacts see a finger of realistic mass (MuJoCo's contact softness uses the diagonal)
        j.armature = 0.5 * GRIPPER_ARMATURE / GRIPPER_M_PER_RAD**2
        j.frictionloss = 0.0 if side == "r" else FRICTIONLOSS / GRIPPER_M_PER_RAD
        # finger plate behind the pads, then two capsules along the finger (x) one above the other: a groove
        _box(fb, (0.025, sign * 0.008, 0), (0.028, 0.003, 0.012), 0.01, "omx_grey",
             name=n(f"finger_{side}_plate"))
        for k, z in enumerate((0.0065, -0.0065)):
            g = _capsule(fb, (0.006, sign * 0.0, z), (0.05, sign * 0.0, z), 0.005, 0.002, finger_mat,
                         name=n(f"pad_{side}{k}"))
            g.condim = 4
            g.friction = [1.0, 0.01, 0.001]
            g.priority = 1
            g.solref = [0.004, 1.0]
    eq = spec.add_equality(name=n("gripper_couple"), type=mujoco.mjtEq.mjEQ_JOINT)
    eq.name1 = n("gripper_sub")
    eq.name2 = n("gripper")
    eq.data[0:5] = [0, 1, 0, 0, 0]
    eq.solref = [0.004, 1.0]


def add_actuators(spec: mujoco.MjSpec, arm: ArmLayout) -> None:
    """A motor and a "hand" actuator per joint; ctrl is output-shaft torque (gear = motor-space scale)."""
    for jname, gear in zip(arm.joints, arm.scale, strict=True):
        for kind in ("motor", "hand"):
            a = spec.add_actuator(name=arm.mj(f"{kind}_{jname}"), target=arm.mj(jname))
            a.trntype = mujoco.mjtTrn.mjTRN_JOINT
            a.set_to_motor()
            a.gear[0] = gear
            a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE


def add_arm(scene: Scene, pair: str, role: str, base_pos: tuple[float, float, float],
            yaw: float = 0.0) -> ArmLayout:
    """Add one OpenMANIPULATOR-X to the scene, its base on the table at base_pos, facing +x rotated by yaw."""
    spec = scene.spec
    arm = ArmLayout(name=f"{pair}_{role}", pair=pair, role=role)
    n = arm.mj
    body_mat = "omx_dark" if role == "follower" else "omx_leader"
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, [0.0, 0.0, yaw], "xyz")
    base = spec.worldbody.add_body(name=n("base"), pos=list(base_pos), quat=list(q))
    _box(base, (-0.01, 0, 0.008), (0.035, 0.035, 0.008), 0.2, "omx_grey")

    link1 = base.add_body(name=n("link1"), pos=[0.012, 0, 0.017])
    _hinge(link1, n("j1"), (0, 0, 1))
    _box(link1, (0, 0, 0.025), (0.017, 0.014, 0.025), 0.079, body_mat)

    link2 = link1.add_body(name=n("link2"), pos=[0, 0, 0.0595])
    _hinge(link2, n("j2"), (0, 1, 0))
    _capsule(link2, (0, 0, 0.01), (0.024, 0, 0.118), 0.016, 0.098 + 0.082, body_mat)

    link3 = link2.add_body(name=n("link3"), pos=[0.024, 0, 0.128])
    _hinge(link3, n("j3"), (0, 1, 0))
    _capsule(link3, (0.012, 0, 0), (0.112, 0, 0), 0.015, 0.138 + 0.082, body_mat)

    link4 = link3.add_body(name=n("link4"), pos=[0.124, 0, 0])
    _hinge(link4, n("j4"), (0, 1, 0))
    _box(link4, (0.035, 0, 0), (0.035, 0.022, 0.017), 0.133 + 0.082, body_mat)

    # link5: the gripper housing; joint origin of the fingers at 0.0817 m along x
    link5 = link4.add_body(name=n("link5"), pos=[0.0, 0, 0])
    _box(link5, (0.068, 0, -0.006), (0.012, 0.036, 0.01), 0.05, "omx_grey")
    link5.add_site(name=n("ee"), pos=[0.126, 0, 0], size=[0.004, 0, 0])
    link5.add_site(name=n("grip_center"), pos=[0.115, 0, 0], size=[0.003, 0, 0])

    add_gripper(spec, link5, n, 0.0817)
    add_actuators(spec, arm)

    # Parent-child contacts are excluded by MuJoCo; the fingers also rub the housing and each other by design.
    spec.add_exclude(bodyname1=n("link5"), bodyname2=n("finger_l"))
    spec.add_exclude(bodyname1=n("link5"), bodyname2=n("finger_r"))
    spec.add_exclude(bodyname1=n("link4"), bodyname2=n("finger_l"))
    spec.add_exclude(bodyname1=n("link4"), bodyname2=n("finger_r"))
    spec.add_exclude(bodyname1=n("base"), bodyname2=n("link2"))
    scene.arms[arm.name] = arm
    return arm


def build_scene(pairs: tuple[str, ...] = ("arm",), *, timestep: float = 0.001, pair_spacing: float = 1.2,
                leader_offset: tuple[float, float] = (0.0, -0.55)) -> Scene:
    """A table with one leader/follower OpenMANIPULATOR-X pair per name in `pairs`.

    The follower of pair i stands at (i * pair_spacing, 0, 0) facing +x; its leader stands at leader_offset
    from it, out of the follower's workspace. The table top is at z = 0; the follower's reachable area in
    front of it is roughly x in [0.1, 0.35] m.
    """
    spec = mujoco.MjSpec()
    spec.modelname = "omx_" + "_".join(pairs)
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    # MuJoCo's soft contacts let a held object creep along the fingers under a steady tangential load well
    # inside the friction cone; the noslip pass removes that creep (a solver artifact, not friction)
    spec.option.noslip_iterations = 5
    spec.compiler.autolimits = True
    spec.compiler.degree = False  # every angle in this file is in radians
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 360
    scene = Scene(spec=spec)
    _material(spec, "omx_dark", (0.25, 0.25, 0.28, 1))
    _material(spec, "omx_leader", (0.2, 0.35, 0.7, 1))
    _material(spec, "omx_grey", (0.6, 0.6, 0.62, 1))
    _material(spec, "omx_pad", (0.1, 0.1, 0.1, 1))
    _material(spec, "table", (0.75, 0.68, 0.55, 1))

    width = pair_spacing * len(pairs)
    table = spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX,
                                    pos=[(len(pairs) - 1) * pair_spacing / 2 + 0.1, -0.25, -0.02],
                                    size=[width / 2 + 0.3, 0.6, 0.02])
    table.material = "table"
    table.friction = [0.8, 0.01, 0.001]
    light = spec.worldbody.add_light(name="top", pos=[0.2, 0, 1.5], dir=[0, 0, -1])
    light.castshadow = False

    for i, pair in enumerate(pairs):
        fx = i * pair_spacing
        add_arm(scene, pair, "follower", (fx, 0.0, 0.0))
        add_arm(scene, pair, "leader", (fx + leader_offset[0], leader_offset[1], 0.0))
        scene.follower_base[pair] = np.array([fx, 0.0, 0.0])
        # gripper camera on the follower wrist, looking along the fingers
        cam_name = "gripper" if len(pairs) == 1 else f"{pair}_gripper"
        link5 = spec.body(f"{pair}_follower_link5")
        link5.add_camera(name=cam_name, pos=[0.03, 0, 0.045],
                         quat=look_quat((1, 0, -0.35), (0, 0, 1)), fovy=75)
    c0 = scene.follower_base[pairs[0]]
    spec.worldbody.add_camera(name="overhead", pos=[c0[0] + 0.22, c0[1], 0.75],
                              quat=look_quat((0, 0, -1), (1, 0, 0)), fovy=55)
    spec.worldbody.add_camera(name="side", pos=[c0[0] + 0.22, c0[1] - 0.6, 0.3],
                              quat=look_quat((0, 1, -0.35), (0, 0, 1)), fovy=55)
    return scene


def build_arm_only(timestep: float = 0.001) -> Scene:
    """One follower arm on the world origin with no table, cameras or objects: the model-based compensation
    uses it for inverse dynamics of the robot alone (gravity, Coriolis, inertia)."""
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    spec.compiler.autolimits = True
    spec.compiler.degree = False  # every angle in this file is in radians
    scene = Scene(spec=spec)
    for name, rgba in (("omx_dark", (0.2, 0.2, 0.2, 1)), ("omx_leader", (0.2, 0.3, 0.7, 1)),
                       ("omx_grey", (0.6, 0.6, 0.6, 1)), ("omx_pad", (0.1, 0.1, 0.1, 1))):
        _material(spec, name, rgba)
    add_arm(scene, "model", "follower", (0.0, 0.0, 0.0))
    return scene
