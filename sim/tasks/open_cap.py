"""Open Cap on ALPHA-alpha (the paper's third bimanual task): the right arm picks a small bottle up and hands
it to the left arm, which holds it while the right arm turns the cap off. Stages, from world state, latched
in order:

- #1 `grasp`: the right gripper holds the bottle off the table (a bottle that brushes the table while held
  is not dropped; one that stands on it in no hand is);
- #2 `handover`: the left gripper holds it, the right one no longer touches it, still off the table;
- #3 `open`: the cap has turned OFF_ANGLE from closed (where its thread lets go) while the left arm holds
  the bottle off the table.

The cap sits on a revolute joint about the bottle's axis with the thread's friction (Coulomb, THREAD_FRICTION
N*m, MuJoCo frictionloss) and cannot turn tighter than closed (the joint's lower limit). Turning it puts the
same torque back on the bottle, which the left grip must hold. Past OFF_ANGLE the thread is off; the joint
keeps the cap on the bottle's axis (the model has no loose cap to lift away).

Failures: the bottle dropped after the grasp (it touches the table, or falls off it), knocked over before.
Start state: the bottle stands at a seeded offset within START_JITTER of its spot in front of the right
arm, at a random yaw.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from sim.objects import add_object
from sim.tasks.bimanual import BOTTLE, CAP, FALLEN_Z, LIFT_MIN, BimanualTask, FreeBody, Stages

BOTTLE_START = (0.21, -0.18)
START_JITTER = 0.02
NECK_TOP = 0.082  # m above the bottle's bottom (sim.tasks.bimanual.BOTTLE: its body and neck)
CAP_HEIGHT = 0.018
THREAD_FRICTION = 0.06  # N*m: a cap whose seal is broken turns against a few hundredths of a N*m
OFF_ANGLE = np.pi  # rad: half a turn and the thread is off
KNOCKED_OVER = 0.9  # rad of tilt
_THREAD_ROWS = (int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF), int(mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT))


class OpenCapTask(BimanualTask):
    name = "open_cap"
    stage_names = ("grasp", "handover", "open")
    object_name = "bottle"
    monitored = (("bottle", "right", BOTTLE),)

    def build_objects(self, spec: mujoco.MjSpec) -> None:
        ts = spec.option.timestep
        bottle = add_object(spec, BOTTLE, (*BOTTLE_START, 0.0), body_name="bottle", timestep=ts)
        cap = bottle.add_body(name="cap", pos=[0.0, 0.0, NECK_TOP])
        j = cap.add_joint(name="cap_thread", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
        j.range = [0.0, OFF_ANGLE + 1.5]
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.frictionloss = THREAD_FRICTION
        j.armature = 1e-5
        j.damping = [1e-4, 0, 0]
        solref, solimp = CAP.contact_parameters(ts)
        g = cap.add_geom(
            name="cap_g",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.015, CAP_HEIGHT / 2, 0],
            pos=[0, 0, CAP_HEIGHT / 2],
            mass=CAP.mass,
            rgba=list(CAP.parts[0].rgba or CAP.rgba),
        )
        g.condim, g.friction, g.solref, g.solimp, g.priority = (
            4,
            CAP.friction_coefficients(),
            solref,
            solimp,
            2,
        )
        # a mark on the cap so the turn shows on camera
        cap.add_geom(
            name="cap_mark",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.012, 0.002, 0.0005],
            pos=[0.0, 0, CAP_HEIGHT + 0.0005],
            rgba=[1, 1, 1, 1],
            contype=0,
            conaffinity=0,
            mass=1e-5,
        )
        f = "left_follower"
        from sim.tasks.grasp_physics import add_grasp_sensors

        # the left hand's grip on the bottle (its own monitor: the handover and the hold against the cap)
        add_grasp_sensors(spec, "grasp_bottle_left", "bottle", (f"{f}_finger_l", f"{f}_finger_r"), "table")

    def bind(self, m: mujoco.MjModel) -> None:
        self.bottle = FreeBody.bind(m, "bottle")
        self.cap_body = m.body("cap").id
        j = m.joint("cap_thread").id
        self.cap_q, self.cap_dof = int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])

    def on_reset(self, world: Any) -> None:
        from sim.tasks.grasp_physics import GraspMonitor

        m = world.model
        if getattr(self, "_left_model", None) is not m:
            self.left_monitor = GraspMonitor(
                m, BOTTLE, "grasp_bottle_left", "bottle", "left_follower_grip_center"
            )
            self._left_model = m
        self.left_monitor.reset()
        world.monitors["grasp_bottle_left"] = self.left_monitor
        self.peak_cap_torque = 0.0
        self.peak_angle = 0.0
        world.monitors["cap_torque"] = self._watch_cap

    def _watch_cap(self, world: Any) -> None:
        """The torque the thread resisted with (friction and the closed stop), every tick."""
        d = world.data
        # the thread's own constraint row (the dof's friction loss, or the closed stop): qfrc_constraint would
        # add the fingers' contact torque on the cap, which balances it
        rows = (d.efc_id[: d.nefc] == self.cap_dof) & np.isin(d.efc_type[: d.nefc], _THREAD_ROWS)
        tq = float(np.abs(d.efc_force[: d.nefc][rows]).max()) if rows.any() else 0.0
        if tq > self.peak_cap_torque:
            self.peak_cap_torque = tq
        a = float(d.qpos[self.cap_q])
        if a > self.peak_angle:
            self.peak_angle = a

    def place_objects(self, d: mujoco.MjData, rng: np.random.Generator) -> dict[str, Any]:
        xy = np.asarray(BOTTLE_START) + rng.uniform(-START_JITTER, START_JITTER, 2)
        yaw = float(rng.uniform(-np.pi, np.pi))
        self.bottle.place(d, np.r_[xy, 0.0005], yaw)
        d.qpos[self.cap_q] = 0.0
        d.qvel[self.cap_dof] = 0.0
        return {"bottle_x": float(xy[0]), "bottle_y": float(xy[1]), "bottle_yaw": yaw}

    def cap_angle(self, world: Any) -> float:
        return float(world.data.qpos[self.cap_q])

    def observe(self, world: Any) -> dict[str, np.ndarray]:
        d = world.data
        return {"bottle": self.bottle.pos(d).copy(), "cap": d.xpos[self.cap_body].copy()}

    def score(self, world: Any, s: Stages) -> None:
        d = world.data
        pos = self.bottle.pos(d)
        if pos[2] < FALLEN_Z:
            s.fail("bottle fell off the table")
            return
        touch = self.touching(world, self.bottle.body)
        right, left = self.held_by(touch, "right"), self.held_by(touch, "left")
        on_table = -1 in touch
        if not s.done["grasp"]:
            if self.bottle.tilt(d) > KNOCKED_OVER:
                s.fail("bottle knocked over")
            elif right and not on_table and pos[2] > LIFT_MIN:
                s.latch("grasp")
            return
        if on_table and not (left or right):
            s.fail("dropped the bottle")
            return
        right_touch = any(f in touch for f in self._fingers["right"])
        if not s.done["handover"]:
            if left and not right_touch:
                s.latch("handover")
            return
        if left and self.cap_angle(world) >= OFF_ANGLE:
            s.latch("open")

    def physics(self) -> dict[str, float | str]:
        out = super().physics()
        for k, v in self.left_monitor.record.as_dict().items():
            out[f"bottle_left.{k}"] = v
        return out

    def extra_physics(self) -> dict[str, float | str]:
        return {"cap.peak_torque_nm": self.peak_cap_torque, "cap.angle_rad": self.peak_angle}
