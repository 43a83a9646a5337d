"""ALPHA-alpha kinematics (sim.robots.alpha): base yaw j1, shoulder pitch j2, elbow pitch j3, forearm roll j4,
wrist pitch j5, wrist roll j6, then the gripper.

With the forearm roll at zero the three pitch axes are parallel, so the arm is the OpenMANIPULATOR-X's
structure (a yaw and a planar pitch chain) with a wrist roll at the end: the IK takes a position, the hand's
pitch (0 = horizontal, +pi/2 = pointing straight down) and its roll about its own axis, and returns the
elbow-up solution with j4 = 0. Holding j4 at zero throws away one DOF that pick-and-place, handing over and
turning a cap (a roll of j6 with the hand pointing down) do not need, and keeps the IK closed-form: the
scripted operators solve it every 5 ms.

Offsets (m, the zero pose: upper arm vertical, forearm and hand along +x), from sim.robots.alpha:
    j2 axis 0.07 above the base; j2 -> j3 (0.02, 0, 0.16); j3 -> j5 0.16 along x (j4 halfway);
    j5 -> j6 0.035; the grip centre 0.075 past j6 (so 0.11 past j5), 1 cm inside the fingertips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SHOULDER_Z = 0.07
UPPER = (0.02, 0.16)  # j2 -> j3 in the zero pose (x, z)
FOREARM = 0.16  # j3 -> j5
GRIP_OFFSET = 0.11  # j5 -> the grip centre site (`<arm>_grip_center`)

# j1, j2, j3, j5, j6 (j4 is held at zero); sim.robots.alpha.LIMITS
LIMITS = np.array(
    [[-0.9 * math.pi, 0.9 * math.pi], [-1.8, 1.6], [-1.6, 1.6], [-1.8, 1.8], [-0.9 * math.pi, 0.9 * math.pi]]
)

_L2 = math.hypot(*UPPER)
_L2_ELEV = math.atan2(UPPER[1], UPPER[0])
_L3 = FOREARM


def fk(q: np.ndarray, tool: float = GRIP_OFFSET) -> tuple[np.ndarray, float, float]:
    """Grip-centre position (base frame), hand pitch and roll for q = (j1..j6), valid for j4 = 0."""
    q1, q2, q3, _q4, q5, q6 = (float(v) for v in q[:6])
    e2 = _L2_ELEV - q2
    e3 = -(q2 + q3)
    e5 = -(q2 + q3 + q5)
    r = _L2 * math.cos(e2) + _L3 * math.cos(e3) + tool * math.cos(e5)
    z = SHOULDER_Z + _L2 * math.sin(e2) + _L3 * math.sin(e3) + tool * math.sin(e5)
    return np.array([r * math.cos(q1), r * math.sin(q1), z]), -e5, q6


def ik(p_base: np.ndarray, pitch: float, roll: float = 0.0, tool: float = GRIP_OFFSET) -> np.ndarray | None:
    """Elbow-up joints (j1..j6, j4 = 0) putting the grip centre at p_base with the given pitch and roll; None
    if out of reach or past a joint limit."""
    x, y, z = (float(v) for v in p_base)
    q1 = math.atan2(y, x)
    r = math.hypot(x, y)
    rw = r - tool * math.cos(pitch)
    zw = z - SHOULDER_Z + tool * math.sin(pitch)
    d = (rw * rw + zw * zw - _L2 * _L2 - _L3 * _L3) / (2.0 * _L2 * _L3)
    if not -1.0 <= d <= 1.0:
        return None
    gamma = math.acos(d)
    e2 = math.atan2(zw, rw) + math.atan2(_L3 * math.sin(gamma), _L2 + _L3 * math.cos(gamma))
    e3 = e2 - gamma
    q2 = _L2_ELEV - e2
    q3 = -e3 - q2
    q5 = pitch - q2 - q3
    q = np.array([q1, q2, q3, q5, roll])
    if np.any(q < LIMITS[:, 0] - 1e-9) or np.any(q > LIMITS[:, 1] + 1e-9):
        return None
    return np.array([q1, q2, q3, 0.0, q5, roll])


@dataclass(frozen=True)
class AlphaKinematics:
    """One ALPHA-alpha arm whose base stands at `base_pos` facing +x (the scene's followers do)."""

    base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tool: float = GRIP_OFFSET

    def to_base(self, p_world: np.ndarray) -> np.ndarray:
        return np.asarray(p_world, dtype=float) - np.asarray(self.base_pos)

    def to_world(self, p_base: np.ndarray) -> np.ndarray:
        return np.asarray(p_base, dtype=float) + np.asarray(self.base_pos)

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, float, float]:
        p, pitch, roll = fk(q, self.tool)
        return self.to_world(p), pitch, roll

    def ik(self, p_world: np.ndarray, pitch: float, roll: float = 0.0) -> np.ndarray | None:
        return ik(self.to_base(p_world), pitch, roll, self.tool)


__all__ = ["GRIP_OFFSET", "LIMITS", "AlphaKinematics", "fk", "ik"]
