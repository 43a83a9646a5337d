"""The safety layer of the controller: joint-limit walls that no law can push through, velocity limits and
current limits.

Shaped like ros2_control's joint limiter: `enforce(pos, vel, desired, dt)` adjusts the desired torque in
place. Walls and velocity limits act on the whole torque the controller asks for, the mode law's reference
plus its compensation (the DOB's disturbance estimate, or gravity), just before it becomes a current; the
current limit clips last, and nothing after it may exceed it. Not on the law's reference alone: a DOB
estimate lags the disturbance it cancels, and when a neighbouring joint's torque flips every few ticks (a
chunk of jumping angles) the inertial coupling it cancels flips too, so a late estimate pushes toward the
limit while the wall brakes; added after the walls and clipped with them to the current cap, it ate the
braking, and the worst-chunk test saw a joint braked at its cap carried past its limit. The observers read
the measured current, so they still see what the motor did.

Why the walls are more than a spring: a mode law's torque reference is unbounded (a position error of a few
radians times Kp, or a chunk's torque reference), and a DOB integrates whatever part of it the plant does not
follow, so a spring of a few N*m at the limit loses to a law that asks for the maximum current: the arm went
past its limits with the current at its cap. So near each limit the limiter, not the law, decides how hard
the joint may push toward it, and it brakes early enough to stop in the distance left.

The equations, per arm row and joint, with pos_min/pos_max the hard limits, m = walls.margin, and the nearest
limit found from mid = (pos_min + pos_max)/2, half = (pos_max - pos_min)/2:

    s     = sign(pos - mid)                        +1 toward pos_max, -1 toward pos_min
    d     = half - |pos - mid|                     distance to the nearest hard limit (< 0 past it)
    pen   = max(m - d, 0)                          depth into the soft wall (which starts m inside the limit)
    r     = min(pen / m, 1)                        0 at the wall's start, 1 at the limit and past it
    v_in  = s * vel                                speed toward that limit
    v_ok  = sqrt(2 * a_b * max(d - e, 0))          fastest approach that can still stop walls.reserve = e
                                                   inside the limit, with a_b = walls.brake * tau_cap / J_n,
                                                   tau_cap = K_t * I_limit
    over  = clip((v_in - v_ok) / walls.brake_band, 0, 1)    how far over that envelope (1: fully)
    t_in  = max(s * desired, 0)                    the law's push toward the limit
    sat   = min(t_in, tau_cap) if pen > 0 or over > 0 else t_in     a law's push is unbounded: where the
                                                   wall acts, a fraction of it must not be the full current
    kept  = sat * (1 - r) * (1 - over)             what the limiter lets through of it
    desired += s * (kept - t_in - walls.kp * pen - tau_cap * over) - walls.kd * vel * [pen > 0]

Before those (on the law's torque alone), over-speed: with sv = sign(vel),
    desired -= sv * max(sv * desired, 0) * clip((|vel| - vel_limit) / walls.brake_band, 0, 1)
so the law cannot drive a joint much past vel_limit (the braking envelope assumes a bounded speed), and after
them the over-speed damper: desired -= vel_limit_damping * max(|vel| - vel_limit, 0) * sv.
So: the law's push toward a limit fades out linearly across the soft wall (none is left at the limit, so
however hard the law pushes, it balances the wall's spring before the limit), the spring and damper of the
wall push back, and an approach faster than the braking envelope drops the push at once and brakes with the
full motor torque. Motion away from a
limit (t_in = 0, v_in < 0) is never touched. Far from the limits (pen = 0, over = 0) the law passes unchanged:
a tick with every joint outside its walls (d >= m), under vel_limit and with vel^2 <= 2*a_b*(d - e) (a
necessary condition for over > 0) returns after the distance check, so the common case costs a few operations.

Self-collision keep-out: the arm folded onto itself (the OMX's wrist and fingers onto its base) is outside
every joint's own range, so joint walls cannot stop it, and a contact the arm makes with itself at full
current pushes a finger open harder than the gripper's capped current resists. The robot config lists
keep-out planes (config.py [[keepout]]), the allowed side being N_k . q <= o_k with N_k a unit normal over the
joints; each plane is a wall of the same kind, on the distance d_k = o_k - N_k . q and the speed toward it
v_k = N_k . vel (per arm row, K planes):

    pen, r, over   as above with d_k, v_k, and a_b,k = walls.brake * min_j |N_kj| * tau_cap_j / J_n,j over
                   the joints it bounds (the deceleration along N_k that braking gives whichever of them
                   carries the approach)
    kept_k = (1 - r)(1 - over)
    per joint j, with s_kj = sign(N_kj):   t_in = max(s_kj * desired_j, 0)
    desired_j += s_kj * t_in * (kept_k - 1)                                     the law's push fades
    w_kj   = clip(s_kj * vel_j / walls.brake_band, 0, 1)                        joint j moving toward it
    desired_j -= (walls.kp * pen + walls.kd * v_k * [pen > 0]) * N_kj + over * w_kj * s_kj * tau_b,j
    tau_b,j = min(1, PLANE_BRAKE_MARGIN * walls.brake) * tau_cap_j                 the braking torque

The fade is per joint (every joint's push toward the plane, not the push along N_k), so the per-joint current
cap that clips last cannot turn a law pushing along the plane into a push through it; the braking torque is
per joint for the same reason, only on the joints that carry the approach, and a few times what the envelope
counts on rather than the full torque: the envelope counts on the weakest joint alone (a plane's normal may be
nearly along a joint whose brake moves it little), so it starts braking early, and a joint braked at its full
torque shoves its neighbours through their own limits by the links' inertia coupling (the worst-chunk test
showed j4 past its upper limit where the plane meets it, and j2 and j3 past their lower ones when the arm
swung up from there). The planes push before the joint walls so that the walls fade the planes' push as they
fade the law's: pushed after them, nothing held a plane's spring and braking (which move joints toward their
lower limits) back from a joint's limit. A plane whose wall and envelope are not reached (d_k >= m and
v_k^2 <= 2*a_b,k*d_k) changes nothing, and takes part in the early return like a joint.

Coupled joints (walls.coupled, groups of joints on parallel axes, C_jk = 1 between two of one group): a
joint's own full torque cannot brake it while a coupled neighbour accelerates at its full torque the other
way round the chain (the elbow's motor pushes the upper arm back as hard as the shoulder's pushes it
forward): the worst-chunk test saw the shoulder braked at its current cap and still carried past its lower
limit while the elbow swung up at its cap. So each joint's braking envelope also fades its group's pushes
in its braking direction:

    up_j  = over_j * [s_j < 0],  dn_j = over_j * [s_j > 0]       how hard joint j brakes up / down
    f+_k  = min(sum_j C_jk * up_j, 1),  f-_k = min(sum_j C_jk * dn_j, 1)
    desired_k -= max(desired_k, 0) * f+_k + min(desired_k, 0) * f-_k

before the joint walls, so a joint's own wall and braking (added after) are never faded.

Order within a tick: over-speed fade, keep-out fade, keep-out spring, damper and braking, the coupled fade,
then the joint walls and the over-speed damper (the compiled tick does the same).
"""

from __future__ import annotations

import numpy as np

from services.arm_driver.control.config import RobotConfig

# How many times the deceleration its envelope counts on (walls.brake of the full torque) a keep-out plane's
# braking asks for: enough to hold the envelope with a heavier arm and gravity, short of the full torque.
PLANE_BRAKE_MARGIN = 3.0


class JointLimiter:
    """Vectorized over a stack of arms [R, J]; allocation-free."""

    def __init__(self, cfg: RobotConfig, rows: int) -> None:
        shape = (rows, cfg.n)
        w = cfg.walls

        def rows_of(values: np.ndarray) -> np.ndarray:
            return np.broadcast_to(values, shape).copy()

        pos_min, pos_max = cfg.array("pos_min"), cfg.array("pos_max")
        self.lo = rows_of(pos_min + w.margin)  # where the soft walls start
        self.hi = rows_of(pos_max - w.margin)
        self.mid = rows_of(0.5 * (pos_min + pos_max))
        self.half = rows_of(0.5 * (pos_max - pos_min))
        self.margin = w.margin
        self.wall_kp, self.wall_kd = w.kp, w.kd
        self.tau_cap = rows_of(cfg.array("k_t") * cfg.array("current_limit"))  # N*m at the current limit
        self.two_a_brake = rows_of(2.0 * w.brake * cfg.array("k_t") * cfg.array("current_limit")
                                   / cfg.array("j_n"))
        self.inv_band = 1.0 / w.brake_band
        self.reserve = rows_of(np.full(cfg.n, w.reserve))  # the envelope stops this far inside the limit
        self.vel_limit = rows_of(cfg.array("vel_limit"))
        self.vel_damping = cfg.vel_limit_damping
        self.current_limit = rows_of(cfg.array("current_limit"))
        self._neg_current_limit = -self.current_limit
        self._s = np.zeros(shape)
        self._d = np.zeros(shape)
        self._pen = np.zeros(shape)
        self._keep = np.zeros(shape)
        self._over = np.zeros(shape)
        self._tin = np.zeros(shape)
        self._t = np.zeros(shape)
        self._in_wall = np.zeros(shape)  # 1.0 inside a wall (float: a bool multiply needs a buffer)
        self._fast = np.zeros(shape)
        self.active = np.zeros(shape)  # 1.0 where a wall, the braking envelope or a velocity limit acted
        self.braking = np.zeros(shape)  # `over` of the module docstring: 0..1, how hard the envelope brakes
        self._need = np.zeros(shape, dtype=bool)
        # coupled groups (walls.coupled): C [J, J], 1 between two joints of one group
        self.coupling = w.coupling(cfg.joints)
        self.n_coupled = int(np.count_nonzero(self.coupling))
        self._cbrake_up = np.zeros(shape)  # how hard each joint brakes upward (away from its lower limit)
        self._cbrake_dn = np.zeros(shape)
        self._cfade_up = np.zeros(shape)  # the fade of each joint's upward push its group asks for
        self._cfade_dn = np.zeros(shape)
        self._engaged = False  # whether the last tick took the full path (active/braking may be non-zero)
        # keep-out planes (module docstring, "Self-collision keep-out"): unit normals N [K, J], offsets [K]
        normals, offsets = cfg.keepout_planes()
        planes = (rows, len(offsets))
        self.n_planes = len(offsets)
        self.plane_names = tuple(p.name for p in cfg.keepout)
        self.normals = normals
        self._normals_t = np.ascontiguousarray(normals.T)
        self.plane_sign = np.sign(normals)  # which way each joint moves toward the plane
        # [K, J] the braking torque per joint: PLANE_BRAKE_MARGIN times what the envelope counts on, not the
        # full torque (a joint braked at its full torque shoves its neighbours through their own limits)
        self.plane_brake = self.plane_sign * self.tau_cap[0] * min(1.0, PLANE_BRAKE_MARGIN * w.brake)
        self.plane_off = np.broadcast_to(offsets, planes).copy()
        # the deceleration along the normal that braking gives when any one of its joints carries the
        # approach: min_j |N_kj| * tau_cap_j / J_n_j over the joints it bounds (walls.brake of it is what
        # the envelope counts on)
        per_joint = np.abs(normals) * (self.tau_cap[0] / cfg.array("j_n"))
        decel = np.where(normals != 0, per_joint, np.inf).min(axis=1, initial=np.inf)
        decel[~np.isfinite(decel)] = 0.0
        self.plane_two_a = np.broadcast_to(2.0 * w.brake * decel, planes).copy()
        self._plane_floor = -self.plane_two_a * w.margin  # the early-return test's threshold (enforce)
        self.plane_dist = np.zeros(planes)  # distance (rad) to each plane, < 0 past it
        self.plane_speed = np.zeros(planes)  # speed toward it, rad/s along the normal
        self.plane_active = np.zeros(planes)  # 1.0 where a plane's wall or its braking envelope acted
        self.plane_braking = np.zeros(planes)  # 0..1: how hard its envelope brakes
        self._pt = np.zeros(planes)
        self._ppen = np.zeros(planes)
        self._pkeep = np.zeros(planes)
        self._pwall = np.zeros(planes)
        self._pneed = np.zeros(planes, dtype=bool)
        # column views made once (a slice builds a view object, and the tick must not allocate)
        self._pcols = [tuple(a[:, k:k + 1] for a in (self._pkeep, self._pt, self.plane_braking))
                       for k in range(self.n_planes)]
        self._prows = [(self.plane_sign[k], self.normals[k], self.plane_brake[k])
                       for k in range(self.n_planes)]

    def enforce(self, pos: np.ndarray, vel: np.ndarray, desired: np.ndarray, dt: float) -> np.ndarray:  # noqa: ARG002
        """Apply the walls, the braking envelope and the over-speed damper to `desired` (N*m) in place."""
        s, d, pen, keep, over, tin, t = (self._s, self._d, self._pen, self._keep, self._over, self._tin,
                                         self._t)
        # distance d to the nearest limit
        np.subtract(pos, self.mid, out=t)
        np.abs(t, out=d)
        np.subtract(self.half, d, out=d)
        # Nothing acts unless a joint is inside a wall, over vel_limit or possibly over the envelope
        # (vel^2 > 2*a_b*d is necessary for that): most ticks leave here, at a third of the full cost.
        # (count_nonzero of a bool buffer: numpy's min/max/any reductions allocate on every call.)
        np.multiply(vel, vel, out=tin)
        np.subtract(d, self.reserve, out=keep)
        keep *= self.two_a_brake
        tin -= keep
        np.abs(vel, out=over)
        over -= self.vel_limit
        np.maximum(tin, over, out=t)
        np.subtract(self.margin, d, out=pen)
        np.maximum(t, pen, out=t)
        np.greater(t, 0.0, out=self._need)
        need = np.count_nonzero(self._need)
        if self.n_planes:  # along each plane's normal: v^2 - 2*a_b*d > -2*a_b*m, implied by d < m and by
            # v^2 > 2*a_b*d, so the full path never misses a plane it must act on (where the looser test
            # takes it for nothing, that path adds exact zeros)
            pd, pv, pt, ppen = self.plane_dist, self.plane_speed, self._pt, self._ppen
            np.dot(pos, self._normals_t, out=pt)
            np.subtract(self.plane_off, pt, out=pd)
            np.dot(vel, self._normals_t, out=pv)
            np.multiply(pv, pv, out=pt)
            np.multiply(self.plane_two_a, pd, out=ppen)
            pt -= ppen
            np.greater(pt, self._plane_floor, out=self._pneed)
            need += np.count_nonzero(self._pneed)
        if not need:
            if self._engaged:
                self.active.fill(0.0)
                self.braking.fill(0.0)
                self.plane_active.fill(0.0)
                self.plane_braking.fill(0.0)
                self._engaged = False
            return desired
        self._engaged = True
        # over-speed: the law's push along the motion fades out past vel_limit (over brake_band)
        np.multiply(over, self.inv_band, out=keep)
        np.maximum(keep, 0.0, out=keep)  # clip in two ufuncs: np.clip allocates
        np.minimum(keep, 1.0, out=keep)
        np.sign(vel, out=s)
        np.multiply(s, desired, out=tin)
        np.maximum(tin, 0.0, out=tin)
        tin *= keep
        tin *= s
        desired -= tin
        if self.n_planes:
            # the planes' own push first, so the joint walls below fade it like the law's: a keep-out must
            # never shove a joint through its limit (pushed after the walls, it did, by a few mrad)
            self._plane_fade(desired)
            self._plane_push(vel, desired)
        if self.n_coupled:
            self._coupled_fade(pos, vel, desired)
        # direction s of the nearest limit; depth into its soft wall, and the fraction of the law kept: 1 - r
        np.subtract(pos, self.mid, out=t)
        np.sign(t, out=s)
        np.subtract(self.margin, d, out=pen)
        np.maximum(pen, 0.0, out=pen)
        np.sign(pen, out=self._in_wall)
        np.multiply(pen, -1.0 / self.margin, out=keep)
        keep += 1.0
        np.maximum(keep, 0.0, out=keep)
        self._envelope(s, vel, over)
        np.copyto(self.braking, over)
        np.subtract(1.0, over, out=t)
        keep *= t
        # the law's push toward the limit, t_in, saturated at tau_cap where the wall or the envelope acts (a
        # law's push is unbounded, and a fraction of it was still the full current a few mrad from the limit),
        # and what is kept of it: sat(t_in) * keep - t_in
        np.multiply(s, desired, out=tin)
        np.maximum(tin, 0.0, out=tin)
        np.sign(over, out=self._fast)
        np.maximum(self._fast, self._in_wall, out=self._fast)
        np.subtract(tin, self.tau_cap, out=t)
        np.maximum(t, 0.0, out=t)
        t *= self._fast
        np.subtract(tin, t, out=t)
        t *= keep
        t -= tin
        # wall spring, full braking torque
        pen *= self.wall_kp
        t -= pen
        np.multiply(self.tau_cap, over, out=tin)
        t -= tin
        t *= s
        desired += t
        # wall damper, only while inside the wall
        np.multiply(vel, -self.wall_kd, out=t)
        t *= self._in_wall
        desired += t
        # over-speed: a damper on the part of |v| beyond the limit
        np.abs(vel, out=t)
        t -= self.vel_limit
        np.maximum(t, 0.0, out=t)
        np.sign(t, out=self._fast)
        np.maximum(self._in_wall, self._fast, out=self.active)
        np.sign(over, out=self._fast)
        np.maximum(self.active, self._fast, out=self.active)
        np.copysign(t, vel, out=t)
        t *= -self.vel_damping
        desired += t
        return desired

    def _plane_fade(self, desired: np.ndarray) -> None:
        """Keep-out, first half: per plane its depth, braking and the fraction of the law kept; then every
        joint's push toward the plane (sign(N_kj) * desired_j > 0) fades by that fraction. Per joint and not
        along the normal, so that the current cap, which clips joint by joint, cannot turn a law pushing
        along the plane into a push through it."""
        pd, pt, pen, keep, wall = self.plane_dist, self._pt, self._ppen, self._pkeep, self._pwall
        np.subtract(self.margin, pd, out=pen)
        np.maximum(pen, 0.0, out=pen)
        np.sign(pen, out=wall)
        np.multiply(pen, -1.0 / self.margin, out=keep)
        keep += 1.0
        np.maximum(keep, 0.0, out=keep)
        np.maximum(pd, 0.0, out=pt)
        pt *= self.plane_two_a
        np.sqrt(pt, out=pt)
        over = self.plane_braking
        np.subtract(self.plane_speed, pt, out=over)
        over *= self.inv_band
        np.maximum(over, 0.0, out=over)
        np.minimum(over, 1.0, out=over)
        np.subtract(1.0, over, out=pt)
        keep *= pt
        keep -= 1.0  # now kept - 1: what the law's push toward the plane is multiplied by and added
        np.sign(over, out=pt)
        np.maximum(wall, pt, out=self.plane_active)
        tin = self._tin
        for k in range(self.n_planes):
            keep_k, sign_k = self._pcols[k][0], self._prows[k][0]
            np.multiply(sign_k, desired, out=tin)
            np.maximum(tin, 0.0, out=tin)
            tin *= keep_k
            tin *= sign_k
            desired += tin

    def _plane_push(self, vel: np.ndarray, desired: np.ndarray) -> None:
        """Keep-out, second half: each plane's spring (kp * depth) and damper (kd * speed, inside the wall)
        along its normal, and the braking torque of every joint it bounds that moves toward it."""
        pt, t = self._pt, self._t
        np.multiply(self._ppen, self.wall_kp, out=pt)
        np.multiply(self.plane_speed, self.wall_kd, out=self._pkeep)
        self._pkeep *= self._pwall
        pt += self._pkeep
        for k in range(self.n_planes):
            _, push_k, over_k = self._pcols[k]
            sign_k, normal_k, brake_k = self._prows[k]
            np.multiply(push_k, normal_k, out=t)
            desired -= t
            np.multiply(vel, sign_k, out=t)
            t *= self.inv_band
            np.maximum(t, 0.0, out=t)
            np.minimum(t, 1.0, out=t)
            t *= brake_k
            t *= over_k
            desired -= t

    def _envelope(self, s: np.ndarray, vel: np.ndarray, over: np.ndarray) -> np.ndarray:
        """The braking envelope into `over`: clip((s*vel - sqrt(2*a_b*max(d - reserve, 0))) / band, 0, 1),
        with this tick's distances d (uses the scratch buffer _t)."""
        t = self._t
        np.subtract(self._d, self.reserve, out=t)
        np.maximum(t, 0.0, out=t)
        t *= self.two_a_brake
        np.sqrt(t, out=t)
        np.multiply(s, vel, out=over)
        over -= t
        over *= self.inv_band
        np.maximum(over, 0.0, out=over)
        np.minimum(over, 1.0, out=over)
        return over

    def _coupled_fade(self, pos: np.ndarray, vel: np.ndarray, desired: np.ndarray) -> None:
        """Each joint's braking envelope (`over`, computed as the joint walls below compute it) fades the
        pushes of its coupled group in its braking direction (module docstring, "Coupled joints")."""
        s, t, over = self._s, self._t, self._over
        np.subtract(pos, self.mid, out=t)
        np.sign(t, out=s)
        self._envelope(s, vel, over)
        up, dn, fup, fdn = self._cbrake_up, self._cbrake_dn, self._cfade_up, self._cfade_dn
        np.negative(s, out=up)  # nearest limit below (s = -1): the brake pushes up
        np.maximum(up, 0.0, out=up)
        up *= over
        np.maximum(s, 0.0, out=dn)
        dn *= over
        np.dot(up, self.coupling, out=fup)
        np.minimum(fup, 1.0, out=fup)
        np.dot(dn, self.coupling, out=fdn)
        np.minimum(fdn, 1.0, out=fdn)
        np.maximum(desired, 0.0, out=t)
        t *= fup
        desired -= t
        np.minimum(desired, 0.0, out=t)
        t *= fdn
        desired -= t

    def clip_current(self, current: np.ndarray) -> np.ndarray:
        np.maximum(current, self._neg_current_limit, out=current)
        np.minimum(current, self.current_limit, out=current)
        return current
