"""ALPHA-alpha as an MjSpec: a bimanual rig of two 6-DOF + gripper arms (XM430 on every joint, reach about 0.4
m) facing a shared table, each follower with its own leader.

No public description of ALPHA-alpha's links exists; the kinematics here follow the paper's summary (6 DOF +
gripper, XM430s, about 0.4 m reach) with a ViperX-like layout, and are approximate:
    j1 waist yaw (z), j2 shoulder pitch (y), j3 elbow pitch (y), j4 forearm roll (x), j5 wrist pitch (y),
    j6 wrist roll (x), gripper: the OpenMANIPULATOR-X gripper (sim.robots.omx.add_gripper), same coupling.
At zero the upper arm stands vertical and the forearm points forward (+x), like the OMX.

Names follow sim.robots.omx: arms `<pair>_<role>` (pairs "left" and "right" by default), joints `<arm>_j1..j6`
and `<arm>_gripper`, actuators `<arm>_motor_<joint>` / `<arm>_hand_<joint>`, sites `<arm>_ee` and
`<arm>_grip_center`. Cameras, as the paper's four: `overhead`, `side` (from the front-left, looking across the
table), `left_gripper`, `right_gripper` (on each follower's wrist). Gravity is not a pitch chain here (roll
joints turn the pitch axes), so its config uses compensation = "model".

Layout: the two followers stand 0.4 m apart (y = +-0.2, "left" at +y) facing +x over one table, so the
middle of the table in front of them (x 0.2-0.3 m, y 0) is inside both arms' reach with the hand pitched
down: a handover, a cup set down between the arms, the cap turned with the hand pointing straight down. The
leaders stand 0.8 m behind, out of the workspace. sim.kinematics.alpha has the closed-form IK of this arm.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim.robots import omx
from sim.robots.omx import ArmLayout, Scene, _box, _capsule, _material, look_quat

JOINTS: tuple[str, ...] = ("j1", "j2", "j3", "j4", "j5", "j6", "gripper")
LIMITS: dict[str, tuple[float, float]] = {
    "j1": (-0.9 * math.pi, 0.9 * math.pi),
    "j2": (-1.8, 1.6),
    "j3": (-1.6, 1.6),
    "j4": (-0.9 * math.pi, 0.9 * math.pi),
    "j5": (-1.8, 1.8),
    "j6": (-0.9 * math.pi, 0.9 * math.pi),
    "gripper": omx.LIMITS["gripper"],
}
SCALE: tuple[float, ...] = (1.0,) * 6 + (1.0 / omx.GRIPPER_M_PER_RAD,)


def _hinge(body: mujoco.MjsBody, arm: ArmLayout, joint: str, axis: tuple[float, float, float]) -> None:
    j = body.add_joint(name=arm.mj(joint), type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(axis))
    j.range = list(LIMITS[joint])
    j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    j.armature = omx.ARMATURE
    j.frictionloss = omx.FRICTIONLOSS
    j.damping = [omx.DAMPING, 0, 0]


def add_arm(scene: Scene, pair: str, role: str, base_pos: tuple[float, float, float],
            yaw: float = 0.0) -> ArmLayout:
    """One ALPHA-alpha arm, its base at base_pos facing +x rotated by yaw."""
    spec = scene.spec
    arm = ArmLayout(name=f"{pair}_{role}", pair=pair, role=role, joints=JOINTS, scale=SCALE,
                    limits=dict(LIMITS), wrist_link="link7", robot="alpha")
    n = arm.mj
    mat = "omx_dark" if role == "follower" else "omx_leader"
    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, [0.0, 0.0, yaw], "xyz")
    base = spec.worldbody.add_body(name=n("base"), pos=list(base_pos), quat=list(q))
    _box(base, (0, 0, 0.01), (0.04, 0.04, 0.01), 0.3, "omx_grey")
    l1 = base.add_body(name=n("link1"), pos=[0, 0, 0.02])
    _hinge(l1, arm, "j1", (0, 0, 1))
    _box(l1, (0, 0, 0.025), (0.02, 0.02, 0.025), 0.1, mat)
    l2 = l1.add_body(name=n("link2"), pos=[0, 0, 0.05])
    _hinge(l2, arm, "j2", (0, 1, 0))
    _capsule(l2, (0, 0, 0.01), (0.02, 0, 0.15), 0.017, 0.18, mat)
    l3 = l2.add_body(name=n("link3"), pos=[0.02, 0, 0.16])
    _hinge(l3, arm, "j3", (0, 1, 0))
    _capsule(l3, (0.01, 0, 0), (0.07, 0, 0), 0.016, 0.12, mat)
    l4 = l3.add_body(name=n("link4"), pos=[0.08, 0, 0])
    _hinge(l4, arm, "j4", (1, 0, 0))
    _capsule(l4, (0.0, 0, 0), (0.07, 0, 0), 0.015, 0.12, mat)
    l5 = l4.add_body(name=n("link5"), pos=[0.08, 0, 0])
    _hinge(l5, arm, "j5", (0, 1, 0))
    _box(l5, (0.015, 0, 0), (0.018, 0.02, 0.016), 0.1, mat)
    l6 = l5.add_body(name=n("link6"), pos=[0.035, 0, 0])
    _hinge(l6, arm, "j6", (1, 0, 0))
    # link7 carries the gripper housing; it has no joint of its own (the OMX gripper's frame)
    l7 = l6.add_body(name=n("link7"), pos=[0.0, 0, 0])
    _box(l7, (0.02, 0, -0.006), (0.014, 0.036, 0.012), 0.09, "omx_grey")
    l7.add_site(name=n("ee"), pos=[0.085, 0, 0], size=[0.004, 0, 0])
    l7.add_site(name=n("grip_center"), pos=[0.075, 0, 0], size=[0.003, 0, 0])
    omx.add_gripper(spec, l7, n, 0.035)
    omx.add_actuators(spec, arm)
    for a, b in (("link7", "finger_l"), ("link7", "finger_r"), ("link6", "finger_l"), ("link6", "finger_r"),
                 ("link5", "link7"), ("link4", "link6"), ("base", "link1"), ("base", "link2")):
        spec.add_exclude(bodyname1=n(a), bodyname2=n(b))
    scene.arms[arm.name] = arm
    return arm


def build_scene(pairs: tuple[str, ...] = ("left", "right"), *, timestep: float = 0.001,
                follower_spacing: float = 0.4, leader_offset: float = -0.8) -> Scene:
    """Two followers side by side at y = +-follower_spacing/2 facing +x over a shared table; each leader
    stands `leader_offset` behind its follower (out of the workspace)."""
    spec = mujoco.MjSpec()
    spec.modelname = "alpha_" + "_".join(pairs)
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    # as sim.robots.omx: without the noslip pass a held object creeps along the fingers (a solver artifact)
    spec.option.noslip_iterations = 5
    spec.compiler.autolimits = True
    spec.compiler.degree = False
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 360
    scene = Scene(spec=spec, robot="alpha")
    for name, rgba in (("omx_dark", (0.25, 0.25, 0.28, 1)), ("omx_leader", (0.2, 0.35, 0.7, 1)),
                       ("omx_grey", (0.6, 0.6, 0.62, 1)), ("omx_pad", (0.1, 0.1, 0.1, 1)),
                       ("table", (0.75, 0.68, 0.55, 1))):
        _material(spec, name, rgba)
    table = spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.0, 0.0, -0.02],
                                    size=[1.0, 0.8, 0.02])
    table.material = "table"
    table.friction = [0.8, 0.01, 0.001]
    light = spec.worldbody.add_light(name="top", pos=[0.2, 0, 1.5], dir=[0, 0, -1])
    light.castshadow = False
    half = follower_spacing / 2
    ys = np.linspace(half, -half, len(pairs)) if len(pairs) > 1 else np.zeros(1)
    for pair, y in zip(pairs, ys, strict=True):
        add_arm(scene, pair, "follower", (0.0, float(y), 0.0))
        add_arm(scene, pair, "leader", (leader_offset, float(y), 0.0))
        scene.follower_base[pair] = np.array([0.0, float(y), 0.0])
        spec.body(f"{pair}_follower_link7").add_camera(
            name=f"{pair}_gripper", pos=[0.0, 0, 0.05], quat=look_quat((1, 0, -0.4), (0, 0, 1)), fovy=75)
    spec.worldbody.add_camera(name="overhead", pos=[0.25, 0, 0.9], quat=look_quat((0, 0, -1), (1, 0, 0)),
                              fovy=60)
    spec.worldbody.add_camera(name="side", pos=[0.75, 0.45, 0.45],
                              quat=look_quat((-0.5, -0.45, -0.4), (0, 0, 1)), fovy=60)
    return scene


def build_arm_only(timestep: float = 0.001) -> Scene:
    """One arm on the origin, nothing else: the model-based compensation's inverse dynamics."""
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    spec.compiler.autolimits = True
    spec.compiler.degree = False
    scene = Scene(spec=spec, robot="alpha")
    for name in ("omx_dark", "omx_leader", "omx_grey", "omx_pad"):
        _material(spec, name, (0.5, 0.5, 0.5, 1))
    add_arm(scene, "model", "follower", (0.0, 0.0, 0.0))
    return scene
