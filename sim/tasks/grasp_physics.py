"""What force did to the object, tick by tick: the grip force, the slip, the deformation and the damage.

`add_grasp_sensors` puts MuJoCo contact sensors on the scene (each finger against the object, the table
against it); MuJoCo evaluates them inside every physics step, in C. A GraspMonitor is a SimWorld monitor
(called with the world after every 1 ms tick, sim.world.SimWorld.monitors; `observe` takes a bare model and
data) that reads them, so a force spike of a single millisecond is seen, and keeps what an episode result
reports (GraspRecord):

- grip force: the normal force of each finger on the object (summed over the finger's contacts); peak over
  the episode and mean while both fingers hold it;
- slip: how far the object slid along the fingers while both held it in the air: the largest distance, in the
  gripper's frame, that the object's material point which sat at the grip centre when the grasp began moved
  away from there (so the object turning about the grip does not count, sliding does, and contact jitter
  does not add up);
- deformation: the compression between the fingers (sum of the two fingers' deepest penetration);
- damage (sim.object_spec.Damage): broken when a finger or the table pushes harder than the break force,
  crushed when the fingers compress a soft object past its crush strain. The first one latches with its
  time and value.

The task turns damage into a failed episode (sim.tasks.pick_place); the record is plain data, so results of
many episodes aggregate with a dict comprehension.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from sim.object_spec import ObjectSpec

SLOTS = 8  # contacts reported per sensor: a finger's pads and plate against a compound object's parts
_FIELDS = 4  # per slot: normal force, two tangential forces (contact frame), distance (negative: penetration)
_FORCE_AND_DIST = (1 << int(mujoco.mjtConDataField.mjCONDATA_FORCE)) | (
    1 << int(mujoco.mjtConDataField.mjCONDATA_DIST))


@dataclass
class GraspRecord:
    peak_grip_force_n: float = 0.0  # larger finger's normal force, max over the episode
    mean_grip_force_n: float = 0.0  # mean finger force over the ticks both fingers held the object
    held_s: float = 0.0
    first_touch_s: float = -1.0  # when both fingers first touched the object (-1: never)
    slip_mm: float = 0.0  # how far the object slid along the fingers while held
    peak_deformation_mm: float = 0.0  # compression between the fingers
    peak_strain: float = 0.0  # that compression / the object's width
    peak_table_force_n: float = 0.0  # the table's normal force on the object (impacts, being pushed down)
    damage: str = ""  # "" | "broken" | "crushed"
    damage_detail: str = ""
    damage_t_s: float = -1.0

    def as_dict(self) -> dict[str, float | str]:
        return asdict(self)


def _sensor_names(prefix: str) -> dict[str, str]:
    return {k: f"{prefix}_{k}" for k in ("finger_l", "finger_r", "table")}


def add_grasp_sensors(spec: mujoco.MjSpec, prefix: str, object_body: str, fingers: tuple[str, str],
                      table_geom: str) -> None:
    """The sensors a GraspMonitor named `prefix` reads (add them before the scene is compiled)."""
    names = _sensor_names(prefix)
    for key, (objtype, objname) in (("finger_l", (mujoco.mjtObj.mjOBJ_BODY, fingers[0])),
                                    ("finger_r", (mujoco.mjtObj.mjOBJ_BODY, fingers[1])),
                                    ("table", (mujoco.mjtObj.mjOBJ_GEOM, table_geom))):
        s = spec.add_sensor(name=names[key], type=mujoco.mjtSensor.mjSENS_CONTACT)
        s.objtype, s.objname = objtype, objname
        s.reftype, s.refname = mujoco.mjtObj.mjOBJ_BODY, object_body
        s.intprm = [_FORCE_AND_DIST, 0, SLOTS]  # fields, reduce "none", slots


class GraspMonitor:
    """Watches one object held by one gripper through the sensors of `add_grasp_sensors(prefix=...)`;
    `grip_site` is the gripper's grip centre (a site on its wrist). Call `reset()` at the start of an
    episode."""

    def __init__(self, model: mujoco.MjModel, obj: ObjectSpec, prefix: str, object_body: str,
                 grip_site: str) -> None:
        self.obj = obj
        self.body = model.body(object_body).id
        self.site = model.site(grip_site).id
        self.wrist = int(model.site_bodyid[self.site])
        adr = [int(model.sensor(n).adr[0]) for n in _sensor_names(prefix).values()]
        if adr != [adr[0] + k * SLOTS * _FIELDS for k in range(3)]:
            raise ValueError(f"grasp sensors {prefix}_*: expected three adjacent contact sensors")
        self._span = slice(adr[0], adr[0] + 3 * SLOTS * _FIELDS)  # finger_l, finger_r, table
        self._block: np.ndarray | None = None  # a [3, SLOTS, fields] view into the data's sensordata
        self._block_of: object = None
        self._grip_local = np.zeros(3)  # the grip centre in the object's frame when the grasp began
        self._rel = np.zeros(3)
        self.reset()

    def reset(self) -> None:
        self.record = GraspRecord()
        self._force_sum = 0.0
        self._held_ticks = 0
        self._held_s = 0.0
        self._t_prev = 0.0
        self._rel_start = np.zeros(3)
        self._was_carried = False
        self.force = (0.0, 0.0)  # this tick's finger forces (N)
        self.compression = 0.0  # this tick's compression between the fingers (m)
        self.held = False

    @property
    def damaged(self) -> bool:
        return bool(self.record.damage)

    def __call__(self, world) -> None:  # noqa: ANN001 (sim.world.SimWorld; sim.tasks must not import it)
        self.observe(world.model, world.data, world.tick * world.dt)

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, t_s: float) -> None:
        """Account for the state at time t_s (s since the episode started)."""
        step, self._t_prev = t_s - self._t_prev, t_s
        if self._block_of is not data:  # a view, made once per MjData: the tick reads it in two calls
            self._block = data.sensordata[self._span].reshape(3, SLOTS, _FIELDS)
            self._block_of = data
        blk = self._block
        assert blk is not None
        fl, fr, ft = blk[:, :, 0].sum(axis=1).tolist()  # normal forces: left finger, right finger, table
        held = fl > 0.0 and fr > 0.0
        self.force, self.held = (fl, fr), held
        if held:
            dl, dr = blk[:2, :, 3].min(axis=1).tolist()  # the deepest contact of each finger (negative)
            compression = max(-dl, 0.0) + max(-dr, 0.0)
        else:
            compression = 0.0
        self.compression = compression
        strain = compression / self.obj.width
        rec = self.record
        if fl > rec.peak_grip_force_n or fr > rec.peak_grip_force_n:
            rec.peak_grip_force_n = max(fl, fr)
        if ft > rec.peak_table_force_n:
            rec.peak_table_force_n = ft
        if compression * 1e3 > rec.peak_deformation_mm:
            rec.peak_deformation_mm, rec.peak_strain = compression * 1e3, strain
        if held:
            if rec.first_touch_s < 0.0:
                rec.first_touch_s = t_s
            self._force_sum += 0.5 * (fl + fr)
            self._held_ticks += 1
            self._held_s += step
            rec.mean_grip_force_n = self._force_sum / self._held_ticks
            rec.held_s = self._held_s
            carried = ft == 0.0  # the table no longer touches it: only the grip holds it
            if carried and not self._was_carried:
                self._grasp_point(data)
                self._rel_start[:] = self._grip_point_in_wrist(data)
            if carried:
                slip = 1e3 * math.dist(self._grip_point_in_wrist(data), self._rel_start)
                if slip > rec.slip_mm:
                    rec.slip_mm = slip
            self._was_carried = carried
        else:
            self._was_carried = False
        if not rec.damage:
            self._check_damage(fl, fr, ft, strain, t_s)

    def _grasp_point(self, data: mujoco.MjData) -> None:
        """Remember which point of the object sits at the grip centre now."""
        r_obj = data.xmat[self.body].reshape(3, 3)
        self._grip_local[:] = r_obj.T @ (data.site_xpos[self.site] - data.xpos[self.body])

    def _grip_point_in_wrist(self, data: mujoco.MjData) -> np.ndarray:
        """Where that material point of the object is now, in the wrist's frame."""
        p = data.xpos[self.body] + data.xmat[self.body].reshape(3, 3) @ self._grip_local
        self._rel[:] = data.xmat[self.wrist].reshape(3, 3).T @ (p - data.xpos[self.wrist])
        return self._rel

    def _check_damage(self, fl: float, fr: float, ft: float, strain: float, t_s: float) -> None:
        dmg, rec = self.obj.damage, self.record
        if dmg.break_force_n is not None:
            force, by = max((fl, "the left finger"), (fr, "the right finger"), (ft, "the table"))
            if force > dmg.break_force_n:
                rec.damage, rec.damage_t_s = "broken", t_s
                rec.damage_detail = f"broken: {force:.1f} N from {by} > {dmg.break_force_n:g} N"
                return
        if dmg.crush_strain is not None and strain > dmg.crush_strain:
            rec.damage, rec.damage_t_s = "crushed", t_s
            rec.damage_detail = (f"crushed: squeezed by {100 * strain:.0f} % of its width > "
                                 f"{100 * dmg.crush_strain:.0f} %")


__all__ = ["GraspMonitor", "GraspRecord", "add_grasp_sensors"]
