"""SimWorld: owns one compiled MuJoCo model and its data, steps it in 1 ms ticks, and hands out a SimBus per
arm.

    scene = omx.build_scene(pairs=("arm",))      # an MjSpec plus arm layouts; tasks add objects to scene.spec
    world = SimWorld(scene, seed=0)
    lb, fb = world.bus("arm_leader"), world.bus("arm_follower")   # or world.bus("leader") with one pair
    ...read buses, run the controller, write currents...
    world.step()                                 # 1 ms: every bus applies its motor model, then physics

Sensing (sim.motor_model.Sensing) is how far the plant is from the controller's model: "xm430" (the default)
gives every motor a K_t of its own, noisy and lagging current, and joint friction that differs from the
identified one; "ideal" is the controller's model exactly (for tests of the controller's own accuracy).

Monitors: callables in `world.monitors` (name -> fn(world)) run after every tick's physics, so a task can
watch contact forces at 1 kHz whatever loop steps the world (sim.tasks.grasp_physics).

Ground truth for observer validation: `true_contact_torque(arm)` is the joint-space torque that contacts put
on the arm, in motor space and with the RFOB's sign (the torque the motor has to supply to balance them: +1
N*m means the environment pushes the joint backwards by 1 N*m). A scripted operator drives a leader with
`set_hand_torque(arm, tau)` (motor-space joint torques through the "hand" actuators) or `set_hand_wrench(arm,
force, torque)` (a world-frame wrench at the arm's end-effector site).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable

import mujoco
import numpy as np

from sim.motor_model import MotorParams, Sensing
from sim.robots import omx
from sim.robots.omx import ArmLayout, Scene
from sim.sim_bus import SimBus


class SimWorld:
    """One MuJoCo world with one or more leader/follower pairs."""

    def __init__(self, scene: Scene | None = None, *, seed: int = 0, substeps: int = 1,
                 motor: MotorParams | None = None, sensing: Sensing | str = "xm430") -> None:
        self.scene = scene or omx.build_scene()
        self.model: mujoco.MjModel = self.scene.spec.compile()
        self.data = mujoco.MjData(self.model)
        self.sensing = Sensing.named(sensing) if isinstance(sensing, str) else sensing
        self.monitors: dict[str, Callable[[SimWorld], None]] = {}
        self.substeps = int(substeps)
        self.dt = self.model.opt.timestep * self.substeps
        self.dt_ns = int(round(self.dt * 1e9))
        self.model_hash = hashlib.sha256(self.scene.spec.to_xml().encode()).hexdigest()
        self.arms: dict[str, ArmLayout] = dict(self.scene.arms)
        self._buses: dict[str, SimBus] = {n: SimBus(self, a, motor, self.sensing)
                                          for n, a in self.arms.items()}
        self.tick = 0
        self.rng = np.random.default_rng(seed)
        self._seed = seed
        m = self.model
        self._body_arm = np.full(m.nbody, -1, dtype=np.int64)  # arm index of each body, -1 for none
        self._arm_index = {n: i for i, n in enumerate(self.arms)}
        self._dofs: dict[str, np.ndarray] = {}
        for name, a in self.arms.items():
            i = self._arm_index[name]
            for b in range(m.nbody):
                if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b).startswith(name + "_"):
                    self._body_arm[b] = i
            ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in a.joint_names]
            self._dofs[name] = np.array([m.jnt_dofadr[j] for j in ids])
        self._sub_dof = {n: m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, a.mj("gripper_sub"))]
                         for n, a in self.arms.items()}
        self._hand_act = {n: np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, h)
                                        for h in a.hand_names])
                          for n, a in self.arms.items()}
        self._wrench: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._cf = np.zeros(6)
        self._qfrc = np.zeros(m.nv)
        self._nominal_friction = (m.dof_frictionloss.copy(), m.dof_damping.copy())
        self._vary_friction()
        mujoco.mj_forward(self.model, self.data)

    def set_sensing(self, sensing: Sensing | str) -> None:
        """Make this world's plant depart from the controller's model as `sensing` says (each bus's K_t,
        current noise and lag, the joints' friction), in place of what it was built with."""
        self.sensing = Sensing.named(sensing) if isinstance(sensing, str) else sensing
        for b in self._buses.values():
            b.set_sensing(self.sensing)
        self._vary_friction()

    def _vary_friction(self) -> None:
        """This unit's joint friction: the model's Coulomb and viscous terms scaled per joint (Sensing), so
        the friction the controller identified is not quite the plant's."""
        m = self.model
        m.dof_frictionloss[:], m.dof_damping[:] = self._nominal_friction
        spread = self.sensing.friction_spread
        if spread <= 0.0:
            return
        for name in self.arms:
            dofs = np.r_[self._dofs[name], self._sub_dof[name]]
            factors = self.sensing.draws(f"{name}/friction", len(dofs), spread)
            factors[-1] = factors[-2]  # the mirrored finger is the same gripper
            m.dof_frictionloss[dofs] *= factors
            m.dof_damping[dofs] *= factors

    # -- construction helpers --------
    @classmethod
    def omx(cls, pairs: tuple[str, ...] = ("arm",), **kw) -> SimWorld:  # noqa: ANN003
        """A bare OpenMANIPULATOR-X world with one pair per name (no objects)."""
        return cls(omx.build_scene(pairs), **kw)

    def arm_name(self, arm: str) -> str:
        """Resolve "leader"/"follower" to the only pair's arm, or check a full `<pair>_<role>` name."""
        if arm in self.arms:
            return arm
        matches = [n for n, a in self.arms.items() if a.role == arm]
        if len(matches) == 1:
            return matches[0]
        raise KeyError(f"no arm {arm!r} in this world (arms: {', '.join(self.arms)})")

    def bus(self, arm: str) -> SimBus:
        return self._buses[self.arm_name(arm)]

    # -- time --------
    @property
    def time_ns(self) -> int:
        return self.tick * self.dt_ns

    @property
    def qpos(self) -> np.ndarray:
        """The full MuJoCo qpos (a live view: copy it to keep it)."""
        return self.data.qpos

    def step(self, n: int = 1) -> None:
        """Advance n ticks (1 ms each by default): motor models, hand wrenches, then physics."""
        m, d = self.model, self.data
        sub_dt = m.opt.timestep
        for _ in range(n):
            for b in self._buses.values():
                b.apply(sub_dt)
            if self._wrench:
                self._apply_wrenches()
            for _ in range(self.substeps):
                mujoco.mj_step(m, d)
            self.tick += 1
            for monitor in self.monitors.values():
                monitor(self)

    def reset(self, seed: int | None = None, qpos: np.ndarray | None = None) -> None:
        """Back to the initial state (or the given qpos), tick 0, buses torque-off, a fresh random stream."""
        mujoco.mj_resetData(self.model, self.data)
        if qpos is not None:
            self.data.qpos[:] = qpos
        self.rng = np.random.default_rng(self._seed if seed is None else seed)
        self._wrench.clear()
        for b in self._buses.values():
            b.disable()
            b.goal_current[:] = 0.0
        self.tick = 0
        mujoco.mj_forward(self.model, self.data)

    # -- joint-space access (motor space: gripper in motor rad)
    # ---------------------------------------------------
    def joint_positions(self, arm: str) -> np.ndarray:
        """True (unquantized) motor-space positions of an arm."""
        b = self.bus(arm)
        return self.data.qpos[b.qpos_adr] * b.scale

    def set_arm_qpos(self, qpos: np.ndarray, arm: str, q: np.ndarray) -> np.ndarray:
        """Write arm `arm` at motor-space pose q into a full qpos vector (this world's or a scratch copy),
        the gripper's mirrored finger included; returns qpos. Nothing is recomputed."""
        name = self.arm_name(arm)
        b, a = self._buses[name], self.arms[name]
        qpos[b.qpos_adr] = np.asarray(q, dtype=np.float64) / b.scale
        sub = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, a.mj("gripper_sub"))
        qpos[self.model.jnt_qposadr[sub]] = qpos[b.qpos_adr[-1]]
        return qpos

    def set_joint_positions(self, arm: str, q: np.ndarray) -> None:
        """Teleport an arm (motor space), zero its velocity; the gripper's mirrored finger follows."""
        self.set_arm_qpos(self.data.qpos, arm, q)
        self.data.qvel[self.bus(arm).dof_adr] = 0.0
        mujoco.mj_forward(self.model, self.data)

    # -- the scripted operator's hand --------
    def set_hand_torque(self, arm: str, tau: np.ndarray) -> None:
        """Motor-space joint torques (N*m) the hand puts on an arm until changed."""
        self.data.ctrl[self._hand_act[self.arm_name(arm)]] = tau

    def set_hand_wrench(self, arm: str, force: np.ndarray, torque: np.ndarray | None = None) -> None:
        """World-frame force (N) and torque (N*m) at the arm's end-effector site until changed (zeros clear
        it). Clearing also zeroes qfrc_applied."""
        name = self.arm_name(arm)
        f = np.asarray(force, dtype=np.float64).copy()
        t = np.zeros(3) if torque is None else np.asarray(torque, dtype=np.float64).copy()
        if not f.any() and not t.any():
            self._wrench.pop(name, None)
            self.data.qfrc_applied[:] = 0.0
        else:
            self._wrench[name] = (f, t)

    def _apply_wrenches(self) -> None:
        m, d = self.model, self.data
        self._qfrc[:] = 0.0
        for name, (f, t) in self._wrench.items():
            a = self.arms[name]
            site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, a.ee_site)
            body = m.site_bodyid[site]
            mujoco.mj_applyFT(m, d, f, t, d.site_xpos[site], body, self._qfrc)
        d.qfrc_applied[:] = self._qfrc

    # -- ground truth --------
    def true_contact_torque(self, arm: str, out: np.ndarray | None = None) -> np.ndarray:
        """Joint-space reaction torque of all contacts on `arm` (not those between its own links), in motor
        space, with the RFOB's sign (see the module doc)."""
        m, d = self.model, self.data
        name = self.arm_name(arm)
        idx = self._arm_index[name]
        self._qfrc[:] = 0.0
        for c in range(d.ncon):
            con = d.contact[c]
            b1, b2 = m.geom_bodyid[con.geom1], m.geom_bodyid[con.geom2]
            s1, s2 = self._body_arm[b1] == idx, self._body_arm[b2] == idx
            if not (s1 or s2) or (s1 and s2):
                continue
            mujoco.mj_contactForce(m, d, c, self._cf)
            frame = con.frame.reshape(3, 3)  # rows: normal, tangent1, tangent2 (world frame)
            f_world = frame.T @ self._cf[:3]  # force geom1 exerts on geom2
            t_world = frame.T @ self._cf[3:]
            body = b2 if s2 else b1
            sign = 1.0 if s2 else -1.0
            mujoco.mj_jac(m, d, self._jacp, self._jacr, con.pos, body)
            self._qfrc += sign * (self._jacp.T @ f_world + self._jacr.T @ t_world)
        dofs = self._dofs[name]
        res = -self._qfrc[dofs] / self._buses[name].scale
        # the mirrored finger's share reaches the motor through the coupling (same motor-space scale)
        res[-1] += -self._qfrc[self._sub_dof[name]] / self._buses[name].scale[-1]
        if out is not None:
            out[:] = res
            return out
        return res
