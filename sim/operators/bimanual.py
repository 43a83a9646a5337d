"""A scripted person with two hands running ALPHA-alpha's two leaders through the bilateral loop.

The script is a list of steps that both hands go through together; in each step every hand moves the
FOLLOWER's grip centre on a minimum-jerk path (planned in task space, turned into joint targets by the
closed-form IK, sim.kinematics.alpha) and does one thing with its gripper. A step ends when its time is up
and every hand that was closing has a grip, so one hand waits for the other as people do ("hold the cup
still until the ball is in it"). Each hand drives its LEADER through a joint-space impedance (stiffness and
damping, the torque the world applies through the leader's "hand" actuators); the followers move only
because the bilateral controller makes them track the leaders.

Gripper actions, and what the hand feels (the leader's RFOB torque on its gripper, which bilateral control
makes the follower's contact torque):
- "open" / "release": open to the step's width at a comfortable speed;
- "close": close at a steady speed until the felt torque passes a threshold above what closing on nothing
  felt like, stop after a human reaction delay, and hold there (sim.operators.pick_place does the same);
- "hold": keep the grip; if the felt torque rises past the step's `limit` (an egg's safe squeeze, the
  bottle against the cap's reaction) ease off until it is back under it;
- "keep": leave the gripper where it is.

Steps, timings, waypoints, closing speed and reaction delay vary from episode to episode with a seed; the
task scripts are in sim.operators.bimanual_scripts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sim.kinematics.alpha import AlphaKinematics
from sim.operators.pick_place import min_jerk

GRIPPER = 6  # index of the gripper in an ALPHA-alpha arm's joints
GRIPPER_M_PER_RAD = 0.02  # sim.robots.omx: slide metres per motor radian
PAD_INNER_AT_ZERO = 0.016  # m from the centre line to a pad at slide 0 (sim.robots.omx.add_gripper)
GRIP_OPEN_MAX = 0.85  # motor rad: inside the controller's soft wall at 0.95 - margin
GRIP_CLOSED_MIN = -0.5
IK_PERIOD = 0.005  # s between IK solutions of a hand's path


def grip_for_width(width: float) -> float:
    """Motor angle (rad) at which the pads stand `width` apart, clipped to the gripper's range."""
    return float(np.clip((width / 2 - PAD_INNER_AT_ZERO) / GRIPPER_M_PER_RAD, GRIP_CLOSED_MIN, GRIP_OPEN_MAX))


@dataclass
class HandParams:
    """One person's habits (both hands alike). Gains are motor space: N*m/rad and N*m*s/rad."""

    kp: tuple[float, ...] = (8.0, 10.0, 10.0, 3.0, 5.0, 3.0, 1.5)
    kd: tuple[float, ...] = (0.3, 0.4, 0.4, 0.1, 0.2, 0.1, 0.1)
    grip_threshold: float = 0.04  # N*m felt beyond closing on nothing that says "I have it"
    grip_threshold_abs: float = 0.08  # and never less than this in total
    baseline_window: float = 0.15  # s at the start of closing: what "nothing" feels like
    close_speed: float = 0.6  # rad/s of motor angle
    open_speed: float = 1.5  # rad/s
    feel_tau: float = 0.03  # s: smoothing of the sensation
    reaction_delay: float = 0.12  # s from feeling it to stopping
    ease_rate: float = 0.4  # rad/s the hand opens while it feels more than a hold limit
    timeout_close: float = 2.0  # s: nothing felt, give up closing and go on
    timing_jitter: float = 0.15  # step durations vary by +-this fraction per episode


@dataclass
class Pose:
    """Where a hand puts the follower's grip centre: world position, pitch (rad, pi/2 = pointing down) and
    roll about the hand's axis."""

    p: np.ndarray
    pitch: float
    roll: float = 0.0

    def copy(self) -> Pose:
        return Pose(self.p.copy(), self.pitch, self.roll)


@dataclass
class Move:
    """What one hand does during one step. `to` None: stay where the last step left it."""

    to: Pose | None = None
    grip: str = "keep"  # "open" | "close" | "hold" | "release" | "keep"
    width: float = 0.0  # m between the pads for "open"/"release"
    limit: float | None = None  # N*m: the most a "hold" lets itself feel
    threshold: float | None = None  # N*m: this grasp's "I have it" (default: HandParams)
    speed: float = 1.0  # of the hand's closing speed: a careful hand closes slower on something fragile
    arc: float = 0.0  # m the path bows upward halfway (people do not move in straight lines)


@dataclass
class Step:
    name: str
    duration: float
    moves: dict[str, Move]
    # a look before the step: fresh observations (the task's `observe`) -> the moves, as a person glances at
    # where the thing now is (the cap after the bottle settled in the other hand)
    look: Callable[[dict[str, np.ndarray]], dict[str, Move]] | None = None


@dataclass
class _Hand:
    """One hand's state during an episode."""

    kin: AlphaKinematics
    pose: Pose  # where the current step started
    target: Pose
    g_target: float = 0.0
    phase: str = "idle"  # "idle" | "closing" | "closed"
    close_started: float | None = None
    felt_at: float | None = None
    baseline: float = 0.0
    felt_lp: float = 0.0
    grasp_tau: float = 0.0
    q_last: np.ndarray = field(default_factory=lambda: np.zeros(6))
    peak_felt: float = 0.0
    # the joint target on an IK_PERIOD grid (IK at both ends, linear in between): smooth, and IK runs on a
    # fraction of the ticks
    ik_key: tuple[int, float] = (-1, 0.0)
    ik_q0: np.ndarray = field(default_factory=lambda: np.zeros(6))
    ik_q1: np.ndarray = field(default_factory=lambda: np.zeros(6))
    q_now: np.ndarray = field(default_factory=lambda: np.zeros(6))


class BimanualOperator:
    """step_pairs({pair: (pos, vel, tau)}, t) -> {pair: hand torque [7]} for both leaders."""

    def __init__(
        self, pairs: tuple[str, ...], kinematics: dict[str, AlphaKinematics], params: HandParams | None = None
    ) -> None:
        self.pairs = tuple(pairs)
        self.kin = kinematics
        self.params = params or HandParams()
        self.steps: list[Step] = []
        self.hands: dict[str, _Hand] = {}
        self.step_index = 0
        self.step_t0 = 0.0
        self.finished_at: float | None = None
        self.log: list[tuple[str, float]] = []  # (step name, start time) as executed
        self.close_speed = self.params.close_speed
        self.reaction_delay = self.params.reaction_delay
        self._tau = {p: np.zeros(7) for p in pairs}
        self.observe: Callable[[], dict[str, np.ndarray]] | None = None  # the person's eyes (set per episode)

    # -- planning ------------------------------------------------------------------------------------------
    def plan(self, steps: list[Step], start_q: dict[str, np.ndarray], rng: np.random.Generator) -> None:
        """Take a script (sim.operators.bimanual_scripts) and the leaders' start poses; jitter the timing."""
        p = self.params
        j = p.timing_jitter
        self.steps = [
            Step(s.name, s.duration * float(rng.uniform(1 - j, 1 + j)), dict(s.moves), s.look) for s in steps
        ]
        self.close_speed = p.close_speed * float(rng.uniform(0.85, 1.15))
        self.reaction_delay = p.reaction_delay * float(rng.uniform(0.7, 1.3))
        self.hands = {}
        for pair in self.pairs:
            q = np.asarray(start_q[pair], float)
            pos, pitch, roll = self.kin[pair].fk(q)
            pose = Pose(pos, pitch, roll)
            self.hands[pair] = _Hand(
                self.kin[pair], pose.copy(), pose.copy(), g_target=float(q[GRIPPER]), q_last=q[:6].copy()
            )
        self.step_index, self.step_t0, self.finished_at = 0, 0.0, None
        self.log = [(self.steps[0].name, 0.0)] if self.steps else []
        self._enter(0)

    def _enter(self, i: int) -> None:
        if i >= len(self.steps):
            return
        step = self.steps[i]
        if step.look is not None and self.observe is not None:
            step.moves.update(step.look(self.observe()))
        for pair, h in self.hands.items():
            h.pose = h.target.copy()
            mv = self.steps[i].moves.get(pair)
            if mv is not None and mv.to is not None:
                h.target = mv.to.copy()
            if mv is not None and mv.grip == "close":
                h.phase, h.close_started, h.felt_at = "closing", None, None
            elif mv is not None and mv.grip in ("open", "release"):
                h.phase = "idle"

    @property
    def duration(self) -> float:
        """The script's planned length (closing can add to it)."""
        return sum(s.duration for s in self.steps)

    def done(self, t: float) -> bool:
        return self.finished_at is not None and t >= self.finished_at

    def current_step(self) -> str:
        return self.steps[min(self.step_index, len(self.steps) - 1)].name if self.steps else ""

    def phase_times(self) -> dict[str, tuple[float, float]]:
        out: dict[str, tuple[float, float]] = {}
        for k, (name, t0) in enumerate(self.log):
            t1 = self.log[k + 1][1] if k + 1 < len(self.log) else (self.finished_at or t0)
            out[f"{k:02d}_{name}"] = (t0, t1)
        return out

    @property
    def grasp_tau(self) -> float:
        """The largest torque a hand felt when it stopped closing (reported like the unimanual one's)."""
        return max((h.grasp_tau for h in self.hands.values()), default=0.0)

    # -- tick ----------------------------------------------------------------------------------------------
    def step_pairs(
        self, states: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]], t: float
    ) -> dict[str, np.ndarray]:
        """One tick: states[pair] = the leader's (pos, vel, tau) as the controller sees them."""
        p = self.params
        if self.step_index < len(self.steps):
            step = self.steps[self.step_index]
            closing = any(h.phase == "closing" for h in self.hands.values())
            if t - self.step_t0 >= step.duration and not closing:
                self.step_index += 1
                self.step_t0 = t
                if self.step_index < len(self.steps):
                    self.log.append((self.steps[self.step_index].name, t))
                    self._enter(self.step_index)
                else:
                    self.finished_at = t
        k = min(self.step_index, len(self.steps) - 1)
        step = self.steps[k] if self.steps else None
        a = 1e-3 / (p.feel_tau + 1e-3)
        out = {}
        for pair, h in self.hands.items():
            pos, vel, tau_l = states[pair]
            mv = step.moves.get(pair, Move()) if step is not None else Move()
            felt = float(tau_l[GRIPPER]) if tau_l is not None else 0.0
            h.felt_lp += a * (felt - h.felt_lp)
            h.peak_felt = max(h.peak_felt, h.felt_lp)
            q_des = self._joint_target(h, mv, t, step.duration if step is not None else 0.0)
            g = self._gripper(h, mv, t, float(pos[GRIPPER]))
            tau = self._tau[pair]
            for j in range(6):
                tau[j] = p.kp[j] * (q_des[j] - pos[j]) - p.kd[j] * vel[j]
            tau[GRIPPER] = p.kp[GRIPPER] * (g - pos[GRIPPER]) - p.kd[GRIPPER] * vel[GRIPPER]
            out[pair] = tau
        return out

    def _joint_target(self, h: _Hand, mv: Move, t: float, duration: float) -> np.ndarray:
        """The hand's joint target at t: the step's path solved by IK every IK_PERIOD, linear in between."""
        k = int((t - self.step_t0) / IK_PERIOD + 1e-9)
        key = (self.step_index, self.step_t0 + k * IK_PERIOD)
        if key != h.ik_key:
            t0 = key[1]
            if h.ik_key == (self.step_index, t0 - IK_PERIOD):
                h.ik_q0[:] = h.ik_q1
            else:
                h.ik_q0[:] = self._solve(h, mv, self._progress(t0, duration))
            h.ik_q1[:] = self._solve(h, mv, self._progress(t0 + IK_PERIOD, duration))
            h.ik_key = key
        a = (t - key[1]) / IK_PERIOD
        np.subtract(h.ik_q1, h.ik_q0, out=h.q_now)
        h.q_now *= a
        h.q_now += h.ik_q0
        return h.q_now

    def _progress(self, t: float, duration: float) -> float:
        if self.step_index >= len(self.steps):
            return 1.0
        return min(1.0, (t - self.step_t0) / max(duration, 1e-9))

    def _solve(self, h: _Hand, mv: Move, s: float) -> np.ndarray:
        m = min_jerk(s)
        p = h.pose.p + (h.target.p - h.pose.p) * m
        if mv.arc:
            p = p.copy()
            p[2] += mv.arc * math.sin(math.pi * m)
        pitch = h.pose.pitch + (h.target.pitch - h.pose.pitch) * m
        roll = h.pose.roll + (h.target.roll - h.pose.roll) * m
        q = h.kin.ik(p, pitch, roll)
        if q is not None:  # an unreachable point keeps the last good target
            h.q_last = q
        return h.q_last.copy()

    def _gripper(self, h: _Hand, mv: Move, t: float, g_now: float) -> float:
        p, dt = self.params, 1e-3
        felt = h.felt_lp
        if mv.grip in ("open", "release"):
            goal = grip_for_width(mv.width)
            step = p.open_speed * dt
            h.g_target += float(np.clip(goal - h.g_target, -step, step))
        elif mv.grip == "close" and h.phase == "closing":
            if h.close_started is None:
                h.close_started, h.baseline = t, -1e9
                h.g_target = min(h.g_target, g_now + 0.05)
            since = t - h.close_started
            threshold = mv.threshold if mv.threshold is not None else p.grip_threshold_abs
            if since < p.baseline_window:
                h.baseline = max(h.baseline, felt)
            elif h.felt_at is None and felt >= max(h.baseline + p.grip_threshold, threshold):
                h.felt_at = t
            if (h.felt_at is not None and t >= h.felt_at + self.reaction_delay) or since > p.timeout_close:
                h.phase, h.grasp_tau = "closed", felt
            else:
                ramp = min(1.0, since / 0.1)
                h.g_target = max(h.g_target - ramp * mv.speed * self.close_speed * dt, GRIP_CLOSED_MIN)
        elif mv.grip == "hold" and mv.limit is not None and felt > mv.limit:
            h.g_target += p.ease_rate * dt
        return h.g_target


__all__ = ["BimanualOperator", "HandParams", "Move", "Pose", "Step", "grip_for_width"]
