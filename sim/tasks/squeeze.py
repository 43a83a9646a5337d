"""Hardness as the fingers feel it: squeeze an object with the OMX follower's own gripper and measure the
contact stiffness (finger force against finger travel into the object).

The arm holds a grasp pose around the object resting in the pick area (firmware position loop); the gripper
motor, in current mode, ramps its closing torque slowly enough to be quasi-static. Per tick: the normal force
of each finger on the object (sim.tasks.grasp_physics) and the closure of the two fingers. Closure is the sum
of both slides, so a rigid shift of the object between the fingers does not count; the stiffness felt at one
finger is K = 2 * dF/d(closure), fitted over a force window. Beside it, the contact's own stiffness (force
against penetration): where the two differ, the object turns or wedges in the grip as it is squeezed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import xm430
from common.motor_bus import OperatingMode

GRIP_PITCH = 1.25  # hand pitch of the grasp pose (as the scripted operator's)
FINGERTIP_CLEARANCE = 0.02  # m: lowest grip height at which the fingertips clear the table at that pitch
GENTLE_TORQUE = 0.06  # N*m: past the gripper's friction, about 1 N at the fingers


@dataclass
class SqueezeResult:
    name: str
    stiffness_n_per_m: float  # felt at one finger: its force against its travel into the object (fitted)
    contact_stiffness_n_per_m: float  # of the contact itself: force against penetration
    window_n: tuple[float, float]
    travel_mm_at: dict[float, float]  # finger force (N) -> travel of one finger into the object (mm)
    peak_force_n: float
    damage: str


def measure_stiffness(name: str, *, window_n: tuple[float, float] = (2.0, 6.0), max_torque: float = 0.4,
                      ramp_s: float = 2.5, substeps: int = 1) -> SqueezeResult:
    """Close gently on `name`, then ramp the closing torque up to max_torque over ramp_s and fit the stiffness
    over the finger-force window (N)."""
    from sim.kinematics.omx import OmxKinematics
    from sim.objects import grasp_height
    from sim.operators.pick_place import GRIP_CENTER_OFFSET, gripper_angle_for_width
    from sim.robots import omx
    from sim.tasks import make_task
    from sim.world import SimWorld

    scene = omx.build_scene()
    task = make_task("pick_place", object_name=name)
    task.build(scene)
    world = SimWorld(scene, sensing="ideal", substeps=substeps)
    task.reset(world, seed=0)
    kin = OmxKinematics(ee_offset=GRIP_CENTER_OFFSET)
    p0 = task.object_position(world)
    grasp = np.array([p0[0], p0[1], max(grasp_height(task.obj), FINGERTIP_CLEARANCE)])
    q = kin.ik(grasp, GRIP_PITCH)
    if q is None:
        raise ValueError(f"{name}: the grasp pose is out of reach")
    open_angle = min(gripper_angle_for_width(task.obj.width + 0.008), 0.86)
    world.set_joint_positions("follower", np.r_[q, open_angle])
    bus = world.bus("follower")
    bus.set_mode([OperatingMode.POSITION] * 4 + [OperatingMode.CURRENT])
    bus.enable()
    goal, cur = np.r_[q, open_angle], np.zeros(5)
    m, d = world.model, world.data
    ql = m.jnt_qposadr[m.joint("arm_follower_gripper").id]
    qr = m.jnt_qposadr[m.joint("arm_follower_gripper_sub").id]
    mon = task.monitor
    assert mon is not None
    forces, closures, compressions = [], [], []

    def squeeze(seconds: float, tau_of_s, record: bool) -> None:  # noqa: ANN001
        n = int(seconds * 1000)
        for k in range(n):
            cur[4] = -tau_of_s(k / n) / xm430.TORQUE_CONSTANT_NM_PER_A  # closing is the negative direction
            bus.write_position(goal)
            bus.write_current(cur)
            world.step()
            fl, fr = mon.force
            if record and fl > 0.0 and fr > 0.0:
                forces.append(0.5 * (fl + fr))
                closures.append(-(d.qpos[ql] + d.qpos[qr]))
                compressions.append(mon.compression)

    # close gently onto the object and let the touch settle, then ramp: the fit sees no impact transient
    squeeze(1.5, lambda s: GENTLE_TORQUE, record=False)
    squeeze(ramp_s, lambda s: GENTLE_TORQUE + (max_torque - GENTLE_TORQUE) * s, record=True)
    bus.disable()
    f, c = np.asarray(forces), np.asarray(closures)
    lo, hi = window_n
    sel = (f >= lo) & (f <= hi)
    if sel.sum() < 20:
        raise ValueError(f"{name}: the squeeze never spanned {lo}-{hi} N (peak {f.max(initial=0):.1f} N)")
    slope = np.polyfit(f[sel], c[sel], 1)[0]  # closure per N of finger force
    slope_contact = np.polyfit(f[sel], np.asarray(compressions)[sel], 1)[0]
    touch = c[0]
    travel = {}
    for force in (1.0, 2.0, 4.0, 6.0):
        i = int(np.argmax(f >= force))
        if f[i] >= force:
            travel[force] = float((c[i] - touch) / 2 * 1e3)
    return SqueezeResult(name=name, stiffness_n_per_m=float(2.0 / slope),
                         contact_stiffness_n_per_m=float(2.0 / slope_contact), window_n=window_n,
                         travel_mm_at=travel, peak_force_n=float(f.max()), damage=mon.record.damage)


__all__ = ["SqueezeResult", "measure_stiffness"]
