"""Self-contact of one arm: which pairs of its own geoms MuJoCo collides, and how far apart they are at a
joint configuration.

    probe = SelfContactProbe("omx")           # the robot's arm alone (sim.robots.<robot>.build_arm_only)
    probe.pair_names                          # ("base/link5", "link2/finger_l", ...) body pairs
    probe.fixed_gaps                          # pairs left out: the same gap in every configuration
    probe.clearance(q)                        # [P] signed distance (m) per geom pair; < 0: penetration
    probe.min_clearance(q), probe.closest(q)  # the smallest one, and which body pair it is

q is motor space, as the controller sees it (the gripper in motor radians). The pair list follows MuJoCo's own
collision filter (contype/conaffinity, same body, parent-child of welded bodies, the model's excludes), so a
pair listed here is one MuJoCo would turn into a contact force when the two geoms touch; the table and other
arms are not in the scene (this is the arm against itself only). Used by `biact sim self-collision` to map the
colliding set and check a robot config's keep-out against it, and by tests that measure the clearance the
controller keeps.
"""

from __future__ import annotations

import importlib

import mujoco
import numpy as np

# Beyond this clearance a pair is reported as this value (mj_geomDistance's distmax): only near misses matter.
FAR = 0.1


def _filtered(m: mujoco.MjModel, b1: int, b2: int) -> bool:
    """Whether MuJoCo's collision filter drops every geom pair between bodies b1 and b2 (engine_collision's
    body filter: the same weld, a welded parent and child unless one is welded to the world, an exclude)."""
    w1, w2 = int(m.body_weldid[b1]), int(m.body_weldid[b2])
    if w1 == w2:
        return True
    p1, p2 = int(m.body_weldid[m.body_parentid[w1]]), int(m.body_weldid[m.body_parentid[w2]])
    filterparent = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    if filterparent and w1 != 0 and w2 != 0 and (w1 == p2 or w2 == p1):
        return True
    lo, hi = min(b1, b2), max(b1, b2)
    signature = (lo << 16) + hi
    return bool(np.any(m.exclude_signature == signature))


class SelfContactProbe:
    """One arm of `robot` alone on the origin, its self-contact geom pairs, and their clearance."""

    def __init__(self, robot: str = "omx") -> None:
        module = importlib.import_module(f"sim.robots.{robot}")
        scene = module.build_arm_only()
        self.robot = robot
        self.arm = next(iter(scene.arms.values()))
        # the surface the base stands on (z = 0): not part of the arm, measured apart (floor_clearance)
        floor = scene.spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE,
                                              size=[1, 1, 0.1])
        floor.contype = floor.conaffinity = 0
        self.model = scene.spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        prefix = self.arm.name + "_"
        self._qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in self.arm.joint_names])
        self._sub = int(m.jnt_qposadr[m.joint(self.arm.mj("gripper_sub")).id])
        self.scale = np.array(self.arm.scale)
        geoms = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith(prefix)]
        pairs = []
        for i, g1 in enumerate(geoms):
            for g2 in geoms[i + 1:]:
                b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
                compatible = (m.geom_contype[g1] & m.geom_conaffinity[g2]) or (
                    m.geom_contype[g2] & m.geom_conaffinity[g1])
                if compatible and not _filtered(m, b1, b2):
                    pairs.append((g1, g2))
        self.pairs = np.array(pairs, dtype=np.int64)
        self._fromto = np.zeros(6)
        # A pair whose gap is the same in every configuration is a joint's own bearing faces (the OMX base and
        # link 1 turn against each other), not a collision: found on random poses and left out.
        lo, hi = np.array([self.arm.limits[j] for j in self.arm.joints]).T * self.scale
        rng = np.random.default_rng(0)
        gaps = np.array([self._distances(q) for q in rng.uniform(lo, hi, (32, len(lo)))])
        fixed = np.ptp(gaps, axis=0) < 1e-9

        def body(g: int) -> str:
            return m.body(m.geom_bodyid[g]).name[len(prefix):]

        self.fixed_gaps = tuple(sorted({f"{body(g1)}/{body(g2)}" for g1, g2 in self.pairs[fixed]}))
        self.pairs = self.pairs[~fixed]
        self.pair_bodies = tuple((body(g1), body(g2)) for g1, g2 in self.pairs)
        self.pair_names = tuple(f"{a}/{b}" for a, b in self.pair_bodies)
        self._floor = int(m.geom("floor").id)
        base = int(m.body(self.arm.mj("base")).id)
        self._moving = np.array([g for g in geoms if int(m.geom_bodyid[g]) != base], dtype=np.int64)

    def set(self, q: np.ndarray) -> None:
        """Put the arm at motor-space pose q (the mirrored finger follows) and update the geoms' frames."""
        d = self.data
        d.qpos[self._qadr] = np.asarray(q, dtype=np.float64) / self.scale
        d.qpos[self._sub] = d.qpos[self._qadr[-1]]
        mujoco.mj_kinematics(self.model, d)

    def _distances(self, q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        self.set(q)
        out = np.empty(len(self.pairs)) if out is None else out
        m, d, ft = self.model, self.data, self._fromto
        for k, (g1, g2) in enumerate(self.pairs):
            out[k] = mujoco.mj_geomDistance(m, d, int(g1), int(g2), FAR, ft)
        return out

    def clearance(self, q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """[P] signed distance (m) of every self-contact geom pair at q (at most FAR); < 0: penetration."""
        return self._distances(q, out)

    def floor_clearance(self, q: np.ndarray) -> float:
        """The smallest distance (m) of a moving link to the surface the base stands on (z = 0), < 0 below
        it: a configuration below it cannot be reached on a table, whatever the controller does."""
        self.set(q)
        m, d, ft = self.model, self.data, self._fromto
        return min(mujoco.mj_geomDistance(m, d, int(g), self._floor, FAR, ft) for g in self._moving)

    def min_clearance(self, q: np.ndarray) -> float:
        return float(self.clearance(q).min())

    def closest(self, q: np.ndarray) -> tuple[str, float]:
        """The body pair nearest contact at q and its clearance (m)."""
        c = self.clearance(q)
        k = int(np.argmin(c))
        return self.pair_names[k], float(c[k])
