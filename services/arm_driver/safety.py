"""Checks that decide whether an incoming message may ever reach the controller (DESIGN.md 5 "Safety", 11).

The controller's own limiter (joint walls with a braking envelope, the self-collision keep-out, velocity and
current caps) is the last word on every current sent; nothing here overrides it. This module is the gate in
front of it: a chunk that is non-finite, has the wrong joints or shape, asks for positions past the joint
limits or inside the robot's self-collision keep-out (the arm folded onto itself, control/limits.py),
velocities past the joints' vel_limit or torques past what the motors give at their current limit (K_t *
current_limit), or is stamped absurdly far from now is rejected and counted by reason, never applied. Every
field of a chunk that carries meaning is bounded (a position-only chunk's vel and tau rows carry none): a
chunk whose positions were fine but whose velocity and torque references were 1e4 used to be accepted and
drove the arm past its limits at full current. Pure functions over plain data so they are tested without
Zenoh.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

ALLOWED_FIELDS = (("pos", "vel", "tau"), ("pos",))


@dataclass(frozen=True, slots=True)
class ArmLimits:
    """What a chunk for one arm must satisfy."""

    rig: str
    arm: str
    joints: tuple[str, ...]
    pos_min: np.ndarray  # [J] rad (or m for a prismatic gripper)
    pos_max: np.ndarray
    margin: float = 0.02  # tolerance beyond the limits for regression noise
    max_rows: int = 2000
    min_dt_ns: int = 1_000_000
    max_dt_ns: int = 1_000_000_000
    max_future_ns: int = 5_000_000_000  # t0 later than this after now is absurd
    max_past_ns: int = 10_000_000_000  # chunk ending this long before now is absurd
    vel_max: np.ndarray | None = None  # [J] rad/s a velocity reference may reach (None: not checked)
    tau_max: np.ndarray | None = None  # [J] N*m a torque reference may reach
    # self-collision keep-out (RobotConfig.keepout_planes): unit normals [K, J] and offsets [K]; a position
    # row with normals @ pos > offsets + margin lies inside it (None: no keep-out)
    keepout_normals: np.ndarray | None = None
    keepout_offsets: np.ndarray | None = None

    @classmethod
    def for_robot(cls, rig: str, arm: str, robot: Any, chunks: Any) -> ArmLimits:
        """The limits of one arm from its robot config (a control.RobotConfig) and the rig's chunk settings
        (a config.ChunkConfig): positions within pos_min/pos_max + limit_margin, velocities within vel_limit
        and torques within K_t * current_limit, both times (1 + ref_tolerance)."""
        slack = 1.0 + float(getattr(chunks, "ref_tolerance", 0.0))
        return cls(
            rig=rig,
            arm=arm,
            joints=tuple(robot.joints),
            pos_min=robot.array("pos_min"),
            pos_max=robot.array("pos_max"),
            margin=chunks.limit_margin,
            max_future_ns=int(chunks.max_future_s * 1e9),
            max_past_ns=int(chunks.max_past_s * 1e9),
            vel_max=robot.array("vel_limit") * slack,
            tau_max=robot.array("k_t") * robot.array("current_limit") * slack,
            **_keepout(robot),
        )


def _keepout(robot: Any) -> dict[str, np.ndarray]:
    planes = getattr(robot, "keepout_planes", None)
    if planes is None or not robot.keepout:
        return {}
    normals, offsets = planes()
    return {"keepout_normals": normals, "keepout_offsets": offsets}


def check_chunk(msg, lim: ArmLimits, now_ns: int) -> str | None:
    """None when the chunk may be executed, else a short reason (used as a counter name)."""
    if msg.rig != lim.rig or msg.arm != lim.arm:
        return "wrong_arm"
    if tuple(msg.joints) != lim.joints:
        return "wrong_joints"
    if tuple(msg.fields) not in ALLOWED_FIELDS:
        return "wrong_fields"
    ref = msg.ref
    if not isinstance(ref, np.ndarray) or ref.ndim != 3 or ref.shape[1:] != (3, len(lim.joints)):
        return "wrong_shape"
    k = ref.shape[0]
    if k < 1 or k > lim.max_rows:
        return "wrong_shape"
    if not np.isfinite(ref).all():
        return "non_finite"
    dt = int(msg.dt_ns)
    if dt < lim.min_dt_ns or dt > lim.max_dt_ns:
        return "bad_dt"
    t0 = int(msg.t0_ns)
    if t0 - now_ns > lim.max_future_ns or now_ns - (t0 + (k - 1) * dt) > lim.max_past_ns:
        return "bad_time"
    pos = ref[:, 0, :]
    if (pos < lim.pos_min - lim.margin).any() or (pos > lim.pos_max + lim.margin).any():
        return "out_of_limits"
    # the same margin past a keep-out plane as past a joint limit: the limiter holds the follower out of it
    # whatever the chunk says, but a policy that asks to fold the arm into itself is wrong, not noisy
    if lim.keepout_normals is not None:
        past = pos @ lim.keepout_normals.T - lim.keepout_offsets  # [K rows, planes] rad past each plane
        if (past > lim.margin).any():
            return "self_collision"
    # A position-only chunk's vel and tau rows carry no meaning (the executor derives its velocity from the
    # path). Its path speed is not bounded here: a jittery model would lose whole chunks to it, and the
    # controller's limiter holds the follower within its limits and near vel_limit against any path.
    if tuple(msg.fields) == ("pos",):
        return None
    if lim.vel_max is not None and (np.abs(ref[:, 1, :]) > lim.vel_max).any():
        return "vel_out_of_limits"
    if lim.tau_max is not None and (np.abs(ref[:, 2, :]) > lim.tau_max).any():
        return "tau_out_of_limits"
    return None


def check_command_arms(arms: Sequence[str], known: Sequence[str]) -> str | None:
    """A command naming an arm this driver does not own is rejected whole: a typo moves nothing."""
    unknown = [a for a in arms if a not in known]
    return "unknown_arm" if unknown else None


