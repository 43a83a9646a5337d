"""PairController: one leader/follower pair, from measured positions and currents to current commands.

Each tick runs named phases on both arms at once (row 0 leader, row 1 follower):
    observe (pseudo-differentiation, plant model, DOB, RFOB) -> mode law (torque reference) -> + compensation
    -> blend (mode changes) -> limits (walls, over-speed, on that whole torque) -> currents (/ K_t) -> current
    limit.

Mode laws (DESIGN 5), with tau_ref = J_n * acceleration reference and u = Kp*(th_f - th_l) + Kd*(v_f - v_l):
    teleop      leader  J_n/2*u - Kf/2*(tau_l + tau_f);  follower -J_n/2*u - Kf/2*(tau_l + tau_f);  + DOB
    autonomous  follower as teleop with the reference (th^, v^, tau^) in place of the leader;
                leader gravity compensation. Force-first joints (auto_band > 0, e.g. the gripper): the
                position error e = th_f - th^ enters u as e - (1 - auto_soft)*clip(e, +-auto_band), so within
                the band the position gain is auto_soft*Kp and beyond it the slope is Kp again (continuous).
                Why: with the leader replaced by a model, the plain law's J_n/2*Kp*e (about 1.7 N*m/rad on the
                OMX gripper) turns a few hundredths of a radian of predicted-angle error into as much torque
                as the whole predicted grip (~0.1-0.3 N*m), so the grip would follow the angle the model
                guessed, not the force it predicted. In the 4ch law the leader's position is itself
                force-driven; softening the coupling near the reference lets Kf/2*(tau^ + tau_f) set the
                squeeze, with position as a bound against a runaway close or open.
                Force joints (set_force_joints; default every joint, the paper's law): the joints left out
                run the unilateral law below toward (th^, v^) in place of the 4ch law, as position-only chunks
                run every joint. Why: a policy's arm angles are a position plan, and the 4ch follower law
                tracks them with half the position law's stiffness and a force channel that answers every
                regression error of tau^ on an arm joint; the grip is where the predicted force decides.
    replay      as autonomous (the reference comes from a recorded episode)
    unilateral  follower J_n*(Kp_h*(th_l - th_f) + Kd_h*(v_l - v_f)) + DOB; leader gravity compensation.
                With position_only=True in autonomous, the reference replaces th_l (position-only policies).
    hold        both arms J_n*(Kp_h*(th_entry - th) - Kd_h*v) + DOB, around the pose on entry
    idle        zero current;  estop: damping only, -D*v
A mode change never steps the current: the difference between the last command and the new law's first command
decays linearly to zero over blend_s (in torque, before the walls: a blend never pushes through one).
"""

from __future__ import annotations

import numpy as np

from services.arm_driver.control.config import RobotConfig
from services.arm_driver.control.limits import JointLimiter
from services.arm_driver.control.models import MujocoModel, ParametricModel
from services.arm_driver.control.observers import Observers

MODES = ("idle", "teleop", "autonomous", "unilateral", "hold", "replay", "estop")
LEADER, FOLLOWER = 0, 1

# per mode: what each row's current adds to its torque reference (dob, grav, none)
_COMP = {"idle": ("none", "none"), "teleop": ("dob", "dob"), "autonomous": ("grav", "dob"),
         "replay": ("grav", "dob"), "unilateral": ("grav", "dob"), "hold": ("dob", "dob"),
         "estop": ("none", "none")}


class ArmEstimate:
    """Live views of one arm's estimates (they update in place every tick; copy to keep)."""

    def __init__(self, obs: Observers, out: np.ndarray, row: int) -> None:
        self.pos = obs.pos[row]
        self.vel = obs.vel[row]
        self.tau = obs.tau_res[row]  # RFOB reaction torque: the logged "torque"
        self.tau_dis = obs.tau_dis[row]
        self.tau_m = obs.tau_m[row]
        self.i_cmd = out[row]


class PairController:
    """4-channel bilateral controller and its modes for one leader/follower pair; no array is allocated per
    tick (the compiled tick allocates nothing at all; this numpy one boxes a few Python floats).

    This numpy code is the reference. `PairController(cfg)` returns the compiled tick (fast.py,
    CompiledPairController, a subclass with the same API and buffers) when its extension is built; backend=
    "numpy" or BIACT_CONTROLLER=numpy keeps this one. `.backend` and `.backend_reason` say which runs."""

    backend = "numpy"

    def __new__(cls, cfg: RobotConfig, dt: float = 1e-3, *, backend: str | None = None):  # noqa: ANN204
        if cls is PairController:
            from services.arm_driver.control import fast

            chosen, reason = fast.resolve_backend(backend)
            if chosen == "c":
                cls = fast.CompiledPairController
            self = super().__new__(cls)
            self.backend_reason = reason
            return self
        self = super().__new__(cls)
        self.backend_reason = f"{cls.__name__} constructed directly"
        return self

    def __init__(self, cfg: RobotConfig, dt: float = 1e-3, *, backend: str | None = None) -> None:  # noqa: ARG002
        self.cfg = cfg
        self.dt = dt
        n = cfg.n
        shape = (2, n)

        def rows(name: str) -> np.ndarray:
            return np.broadcast_to(cfg.array(name), shape).copy()

        self.obs = Observers(rows("g_v"), rows("g_dob"), rows("g_rfob"), rows("j_n"), rows("k_t"),
                             dt, cfg.dt_max)
        self.model = MujocoModel(cfg, 2) if cfg.compensation == "model" else ParametricModel(cfg, 2)
        self.limiter = JointLimiter(cfg, 2)
        self.kp, self.kd, self.kf = cfg.array("kp"), cfg.array("kd"), cfg.array("kf")
        self.auto_band = cfg.array("auto_band")
        self._auto_lo = -self.auto_band  # made once: the tick must not allocate
        self._auto_give = 1.0 - cfg.array("auto_soft")  # fraction of the in-band error the law ignores
        self._auto_any = bool(np.any((self.auto_band > 0) & (self._auto_give > 0)))
        # 1.0 on joints that run the position law in place of the 4ch law (set_force_joints); float64 for the
        # C tick, the bool twin for np.putmask, which does not allocate (np.copyto(where=) does)
        self.position_law = np.zeros(n)
        self._position_law_b = np.zeros(n, dtype=bool)
        self._position_law_any = False
        self._t_pd = np.zeros(n)
        self.hold_kp, self.hold_kd = rows("hold_kp"), rows("hold_kd")
        self.k_t = rows("k_t")
        self.mode = "idle"
        self.position_only = False
        self.ref_pos, self.ref_vel, self.ref_tau = np.zeros(n), np.zeros(n), np.zeros(n)
        self.hold_pos = np.zeros(shape)
        self._pos = np.zeros(shape)
        self._cur = np.zeros(shape)
        self.tau_ref = np.zeros(shape)
        self._comp = np.zeros(shape)
        self._out = np.zeros(shape)
        self._blend_from = np.zeros(shape)
        self._blend_off = np.zeros(shape)
        self._blend_pending = False
        self._blend_t = 0.0
        self._u = np.zeros(n)
        self._w = np.zeros(n)
        self._f = np.zeros(n)
        self._t2 = np.zeros(shape)
        self.ticks = 0
        # row views made once: indexing a row builds a new view object, and the tick must not allocate
        o = self.obs
        self._rv = {name: (arr[LEADER], arr[FOLLOWER]) for name, arr in (
            ("pos", o.pos), ("vel", o.vel), ("res", o.tau_res), ("dis", o.tau_dis), ("jn", o.j_n),
            ("ref", self.tau_ref), ("comp", self._comp), ("out", self._out), ("hold", self.hold_pos),
            ("hkp", self.hold_kp), ("hkd", self.hold_kd), ("grav", self.model.grav), ("in_pos", self._pos),
            ("in_cur", self._cur))}
        self._zeros = np.zeros(n)
        self.leader = ArmEstimate(self.obs, self._out, LEADER)
        self.follower = ArmEstimate(self.obs, self._out, FOLLOWER)

    # -- commands --------
    def set_mode(self, mode: str, *, position_only: bool = False) -> None:
        """Switch the law. Phase 1 (here): check and capture what the new law needs (hold pose, a neutral
        reference); phase 2 happens on the next step: the current blends from the last command."""
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r} (allowed: {', '.join(MODES)})")
        if mode == self.mode and position_only == self.position_only:
            return
        self.hold_pos[:] = self.obs.pos
        if mode in ("autonomous", "replay") and mode != self.mode:
            # until a reference arrives, the follower is asked to stay where it is with no force
            self.ref_pos[:] = self.obs.pos[FOLLOWER]
            self.ref_vel[:] = 0.0
            np.negative(self.obs.tau_res[FOLLOWER], out=self.ref_tau)
        np.multiply(self._out, self.k_t, out=self._blend_from)  # the last command, as a torque
        self._blend_pending = self.ticks > 0
        self.mode = mode
        self.position_only = position_only

    def set_force_joints(self, joints: tuple[str, ...] | list[str] | None) -> None:
        """The joints a full (pos, vel, tau) reference drives with the 4ch law in autonomous and replay; the
        others run the position law toward its angles and velocities. None or empty: every joint (the paper's
        law). Raises ValueError naming an unknown joint."""
        names = tuple(self.cfg.joints)
        chosen = tuple(joints or ())
        unknown = [j for j in chosen if j not in names]
        if unknown:
            raise ValueError(f"force_joints: unknown joint(s) {', '.join(map(repr, unknown))} "
                             f"(allowed: {', '.join(names)})")
        for i, name in enumerate(names):
            self.position_law[i] = 1.0 if chosen and name not in chosen else 0.0
        np.not_equal(self.position_law, 0.0, out=self._position_law_b)
        self._position_law_any = bool(self._position_law_b.any())

    @property
    def force_joints(self) -> tuple[str, ...]:
        """The joints the 4ch law drives in autonomous and replay with a full reference."""
        return tuple(j for j, p in zip(self.cfg.joints, self._position_law_b, strict=True) if not p)

    def set_reference(self, pos: np.ndarray, vel: np.ndarray, tau: np.ndarray) -> None:
        """The predicted (autonomous) or recorded (replay) leader state for this tick; copied, not kept."""
        self.ref_pos[:] = pos
        self.ref_vel[:] = vel
        self.ref_tau[:] = tau

    def reset(self) -> None:
        """Forget the filter state; the next step starts the observers from rest."""
        self.obs.started = False
        self.ticks = 0
        self._out[:] = 0.0

    # -- the tick --------
    def step(self, leader_pos: np.ndarray, leader_cur: np.ndarray, follower_pos: np.ndarray,
             follower_cur: np.ndarray, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One control tick. Returns (i_leader_cmd, i_follower_cmd): views of internal buffers, valid until
        the next step. dt is the measured period (None: the nominal one)."""
        dt = self.dt if dt is None else dt
        pos, cur, obs = self._pos, self._cur, self.obs
        rv = self._rv
        np.copyto(rv["in_pos"][LEADER], leader_pos)
        np.copyto(rv["in_pos"][FOLLOWER], follower_pos)
        np.copyto(rv["in_cur"][LEADER], leader_cur)
        np.copyto(rv["in_cur"][FOLLOWER], follower_cur)

        # observe
        if not obs.started:
            obs.pos[:] = pos
            obs.vel[:] = 0.0
            self.model.update(pos, obs.vel, obs.j_n)
            obs.reset(pos, cur, self.model.total)
            self.hold_pos[:] = pos
        obs.update_velocity(pos, dt)
        self.model.update(obs.pos, obs.vel, obs.j_n, dt)
        obs.update_torque(cur, self.model.total, dt, self.model.momentum)

        out = self._out
        idle = self.mode == "idle"
        if idle:
            np.multiply(out, 0.0, out=out)
        else:
            self._law()
            np.add(self.tau_ref, self._comp, out=out)
        self._blend(dt)
        if not idle:
            # the walls act on everything the motors will be asked for: the law, its compensation (a lagging
            # DOB estimate that pushes toward a limit must fade with the law, or it eats the braking) and a
            # mode change's blend from the last command (which would carry a push through a wall for
            # blend_s); limits.py
            self.limiter.enforce(obs.pos, obs.vel, out, dt)
        np.divide(out, self.k_t, out=out)
        self.limiter.clip_current(out)
        self.ticks += 1
        return rv["out"]

    # -- phases --------
    def _bilateral(self, lp: np.ndarray, lv: np.ndarray, lt: np.ndarray, force_first: bool = False) -> None:
        """4ch law into both rows of tau_ref, with (lp, lv, lt) as the leader's state. force_first (a
        predicted leader): soften the position error inside each joint's auto_band (module docstring)."""
        rv, u, w, f = self._rv, self._u, self._w, self._f
        np.subtract(rv["pos"][FOLLOWER], lp, out=u)
        if force_first and self._auto_any:
            np.minimum(u, self.auto_band, out=w)  # clip(u, -band, band) in two ufuncs: np.clip allocates
            np.maximum(w, self._auto_lo, out=w)
            w *= self._auto_give
            u -= w
        u *= self.kp
        np.subtract(rv["vel"][FOLLOWER], lv, out=w)
        w *= self.kd
        u += w
        u *= 0.5
        np.add(lt, rv["res"][FOLLOWER], out=f)
        f *= self.kf
        f *= 0.5
        ref_l, ref_f = rv["ref"]
        np.multiply(rv["jn"][LEADER], u, out=ref_l)
        ref_l -= f
        np.multiply(rv["jn"][FOLLOWER], u, out=ref_f)
        np.negative(ref_f, out=ref_f)
        ref_f -= f

    def _pd(self, row: int, target: np.ndarray, target_vel: np.ndarray | None,
            out: np.ndarray | None = None) -> None:
        """Position PD in the acceleration domain: tau_ref = J_n*(Kp_h*(target - th) + Kd_h*(v_t - v)), into
        `out` (default: the row of tau_ref)."""
        rv, u, w = self._rv, self._u, self._w
        np.subtract(target, rv["pos"][row], out=u)
        u *= rv["hkp"][row]
        if target_vel is None:
            np.negative(rv["vel"][row], out=w)
        else:
            np.subtract(target_vel, rv["vel"][row], out=w)
        w *= rv["hkd"][row]
        u += w
        np.multiply(rv["jn"][row], u, out=rv["ref"][row] if out is None else out)

    def _law(self) -> None:
        rv, mode = self._rv, self.mode
        if mode == "teleop":
            self._bilateral(rv["pos"][LEADER], rv["vel"][LEADER], rv["res"][LEADER])
        elif mode in ("autonomous", "replay"):
            if self.position_only:
                self._pd(FOLLOWER, self.ref_pos, self.ref_vel)
            else:
                self._bilateral(self.ref_pos, self.ref_vel, self.ref_tau, force_first=True)
                if self._position_law_any:
                    self._pd(FOLLOWER, self.ref_pos, self.ref_vel, out=self._t_pd)
                    np.putmask(rv["ref"][FOLLOWER], self._position_law_b, self._t_pd)
            np.copyto(rv["ref"][LEADER], self._zeros)
        elif mode == "unilateral":
            self._pd(FOLLOWER, rv["pos"][LEADER], rv["vel"][LEADER])
            np.copyto(rv["ref"][LEADER], self._zeros)
        elif mode == "hold":
            self._pd(LEADER, rv["hold"][LEADER], None)
            self._pd(FOLLOWER, rv["hold"][FOLLOWER], None)
        elif mode == "estop":
            np.multiply(self.obs.vel, -self.cfg.estop_damping, out=self.tau_ref)
        comp = _COMP[mode]
        for row in (LEADER, FOLLOWER):
            kind = comp[row]
            src = rv["dis"][row] if kind == "dob" else rv["grav"][row] if kind == "grav" else self._zeros
            np.copyto(rv["comp"][row], src)

    def _blend(self, dt: float) -> None:
        out = self._out
        if self._blend_pending:
            np.subtract(self._blend_from, out, out=self._blend_off)
            self._blend_pending = False
            self._blend_t = 0.0
        if self._blend_t < self.cfg.blend_s:
            k = 1.0 - self._blend_t / self.cfg.blend_s
            np.multiply(self._blend_off, k, out=self._t2)
            out += self._t2
            self._blend_t += min(max(dt, 1e-6), self.cfg.dt_max)
