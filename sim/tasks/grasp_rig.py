"""A bare two-finger grasp rig for tuning object contact and finger pads without the arm (the object
tests use it).

Two fingers on slides squeeze an object with a set force, a z slide lifts the hand, then an x slide shakes it
sideways. Tests use it to check that every object has a force window in which it holds, and that finger travel
at a given force depends on hardness.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

from sim.objects import ObjectSpec, add_object, grasp_height

PAD_STYLES = ("flat", "capsules")


def add_finger_pads(body: mujoco.MjsBody, side: float, style: str, name: str, center_z: float = 0.0,
                    rgba: tuple[float, float, float, float] = (0.2, 0.2, 0.25, 1.0)) -> None:
    """Pads on a finger whose gripping surface is the body's y = 0 plane; the pad's material lies on the
    +y*side side of it, and the finger closes toward -y*side. 'flat': one box. 'capsules': two horizontal
    capsules one above the other, a shallow V that cradles a round object so a hard squeeze cannot pop it out.
    """
    common = dict(condim=4, friction=[1.0, 0.02, 0.001], rgba=list(rgba))
    if style == "flat":
        body.add_geom(name=f"{name}_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.012, 0.003, 0.016],
                      pos=[0, 0.003 * side, center_z], **common)
    elif style == "capsules":
        for k, dz in enumerate((-0.009, 0.009)):
            body.add_geom(name=f"{name}_pad{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.004, 0.012, 0],
                          pos=[0, 0.004 * side, center_z + dz], quat=[0.7071068, 0, 0.7071068, 0], **common)
    else:
        raise ValueError(f"pad style '{style}' (allowed: {', '.join(PAD_STYLES)})")


@dataclass
class RigResult:
    travel: float  # finger closure beyond first touch at the set force (m, both fingers)
    lifted: bool  # object 5 cm above the table after the lift
    held: bool  # still in the hand after the sideways shake
    drop_height: float  # object bottom height at the end (m)


def build_rig(obj: ObjectSpec, pad_style: str = "capsules", timestep: float = 1e-3) -> mujoco.MjModel:
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10
    spec.option.noslip_iterations = 3
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.5, 0.5, 0.01])
    z0 = grasp_height(obj)
    hand = spec.worldbody.add_body(name="hand", pos=[0, 0, z0])
    hand.add_joint(name="hx", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], armature=1.0, damping=50)
    hand.add_joint(name="hz", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], armature=1.0, damping=50)
    hand.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, 0.05, 0.005], pos=[0, 0, 0.09], mass=0.2,
                  contype=0, conaffinity=0)
    half = obj.width / 2 + 0.012
    for side, name in ((1.0, "left"), (-1.0, "right")):
        f = hand.add_body(name=name, pos=[0, side * half, 0])
        f.add_joint(name=f"{name}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, -side, 0],
                    range=[-0.005, 0.04], armature=0.05, damping=2.0)
        f.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.005, 0.004, 0.05], pos=[0, side * 0.012, 0.04],
                   mass=0.02, contype=0, conaffinity=0)
        add_finger_pads(f, side, pad_style, name)
        a = spec.add_actuator(name=f"{name}_force", target=f"{name}_slide")
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
    for j in ("hx", "hz"):
        a = spec.add_actuator(name=j, target=j)
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
    add_object(spec, obj, (0.0, 0.0, 0.0), timestep=timestep)
    return spec.compile()


def run_rig(obj: ObjectSpec, force: float, pad_style: str = "capsules", lift: float = 0.10,
            shake_accel: float = 2.0) -> RigResult:
    """Squeeze with `force` (N per finger), lift `lift` m in 1 s, then accelerate sideways at `shake_accel`.
    """
    m = build_rig(obj, pad_style)
    d = mujoco.MjData(m)
    dt = m.opt.timestep
    mujoco.mj_forward(m, d)
    ql, qr = m.joint("left_slide").qposadr[0], m.joint("right_slide").qposadr[0]
    qx, qz = m.joint("hx").qposadr[0], m.joint("hz").qposadr[0]
    obj_body = m.body("object").id
    vx, vz = m.joint("hx").dofadr[0], m.joint("hz").dofadr[0]

    def hand_pd(tx: float, tz: float) -> None:
        # stiff PD on the hand's slides; the 1 kg armatures make gravity on the 0.24 kg hand a small sag
        d.ctrl[m.actuator("hx").id] = 400 * (tx - d.qpos[qx]) - 60 * d.qvel[vx]
        d.ctrl[m.actuator("hz").id] = 900 * (tz - d.qpos[qz]) - 60 * d.qvel[vz]

    touch = None
    steps = 0

    def run(seconds: float, tx_fn, tz_fn, squeeze: float) -> None:
        nonlocal touch, steps
        for _ in range(int(seconds / dt)):
            t = steps * dt
            ramp = min(1.0, t / 0.3)
            d.ctrl[m.actuator("left_force").id] = squeeze * ramp
            d.ctrl[m.actuator("right_force").id] = squeeze * ramp
            hand_pd(tx_fn(t), tz_fn(t))
            mujoco.mj_step(m, d)
            steps += 1
            if touch is None and d.ncon and _fingers_touch(m, d):
                touch = d.qpos[ql] + d.qpos[qr]

    run(0.8, lambda t: 0.0, lambda t: 0.0, force)
    closed = d.qpos[ql] + d.qpos[qr]
    travel = closed - (touch if touch is not None else closed)
    t_lift0 = steps * dt
    run(1.0, lambda t: 0.0, lambda t: lift * min(1.0, (t - t_lift0) / 0.8), force)
    lifted = d.xpos[obj_body][2] > 0.5 * lift
    t_sh = steps * dt
    run(0.6, lambda t: 0.5 * shake_accel * min(t - t_sh, 0.3) ** 2, lambda t: lift, force)
    held = d.xpos[obj_body][2] > 0.5 * lift
    return RigResult(travel=float(travel), lifted=bool(lifted), held=bool(held),
                     drop_height=float(d.xpos[obj_body][2]))


def _fingers_touch(m: mujoco.MjModel, d: mujoco.MjData) -> bool:
    obj_body = m.body("object").id
    for i in range(d.ncon):
        c = d.contact[i]
        b1, b2 = m.geom_bodyid[c.geom[0]], m.geom_bodyid[c.geom[1]]
        if obj_body in (b1, b2) and ({b1, b2} & {m.body("left").id, m.body("right").id}):
            return True
    return False


def travel_at(obj: ObjectSpec, force: float, pad_style: str = "capsules") -> float:
    return run_rig(obj, force, pad_style, lift=0.0).travel


__all__ = ["PAD_STYLES", "RigResult", "add_finger_pads", "build_rig", "run_rig", "travel_at"]
