"""OpenMANIPULATOR-X kinematics: base yaw j1, then a planar pitch chain j2-j3-j4 and the end effector.

Link offsets and limits come from ROBOTIS' open_manipulator.urdf.xacro (ROBOTIS' open_manipulator repository).
Every pitch joint turns about +y, so a positive angle tips the next link downward (x toward -z). At zero the
arm stands upright with the forearm and the hand horizontal: the end effector is at (0.286, 0, 0.2045) in the
base frame.

The IK takes a position and the hand's pitch (0 = horizontal, +pi/2 = pointing straight down) and returns the
elbow-up solution; the pick-and-place operator asks for a pitched-down hand above the table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Joint origins relative to the parent (m), in the zero configuration.
J1_ORIGIN = np.array([0.012, 0.0, 0.017])
J2_ORIGIN = np.array([0.0, 0.0, 0.0595])
J3_ORIGIN = np.array([0.024, 0.0, 0.128])
J4_ORIGIN = np.array([0.124, 0.0, 0.0])
EE_OFFSET = 0.126  # along the hand's x from j4
GRIPPER_OFFSET = 0.0817

# Joint limits (rad) for j1..j4.
OMX_LIMITS = np.array(
    [
        [-0.9 * math.pi, 0.9 * math.pi],
        [-0.57 * math.pi, 0.5 * math.pi],
        [-0.3 * math.pi, 0.44 * math.pi],
        [-0.57 * math.pi, 0.65 * math.pi],
    ]
)

_SHOULDER_Z = J1_ORIGIN[2] + J2_ORIGIN[2]  # height of the j2 axis above the base
_L2 = math.hypot(J3_ORIGIN[0], J3_ORIGIN[2])  # j2 -> j3, a bent upper arm
_L2_ELEV = math.atan2(J3_ORIGIN[2], J3_ORIGIN[0])  # its elevation at q2 = 0
_L3 = float(J4_ORIGIN[0])


@dataclass(frozen=True)
class OmxKinematics:
    """Kinematics of one OMX arm whose base sits at `base_pos` with yaw `base_yaw` in the world frame."""

    base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_yaw: float = 0.0
    ee_offset: float = EE_OFFSET

    def to_base(self, p_world: np.ndarray) -> np.ndarray:
        d = np.asarray(p_world, dtype=float) - np.asarray(self.base_pos)
        c, s = math.cos(self.base_yaw), math.sin(self.base_yaw)
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])

    def to_world(self, p_base: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.base_yaw), math.sin(self.base_yaw)
        p = np.asarray(p_base, dtype=float)
        return np.array([c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]]) + np.asarray(self.base_pos)

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, float]:
        """End-effector position in the world frame and the hand's pitch for joints q[0:4]."""
        p, pitch = fk(q, self.ee_offset)
        return self.to_world(p), pitch

    def ik(self, p_world: np.ndarray, pitch: float) -> np.ndarray | None:
        return ik(self.to_base(p_world), pitch, self.ee_offset)


def fk(q: np.ndarray, ee_offset: float = EE_OFFSET) -> tuple[np.ndarray, float]:
    """End-effector position in the base frame and hand pitch (rad, positive down) for q = (j1, j2, j3, j4).
    """
    q1, q2, q3, q4 = (float(v) for v in q[:4])
    e2 = _L2_ELEV - q2  # elevation of the upper arm
    e3 = -(q2 + q3)  # elevation of the forearm
    e4 = -(q2 + q3 + q4)  # elevation of the hand
    r = _L2 * math.cos(e2) + _L3 * math.cos(e3) + ee_offset * math.cos(e4)
    z = _SHOULDER_Z + _L2 * math.sin(e2) + _L3 * math.sin(e3) + ee_offset * math.sin(e4)
    x = J1_ORIGIN[0] + r * math.cos(q1)
    y = r * math.sin(q1)
    return np.array([x, y, z]), -e4


def ik(p_base: np.ndarray, pitch: float, ee_offset: float = EE_OFFSET) -> np.ndarray | None:
    """Elbow-up joints (j1..j4) that put the end effector at p_base with the given pitch; None if unreachable
    or outside the joint limits."""
    x, y, z = (float(v) for v in p_base)
    dx = x - J1_ORIGIN[0]
    q1 = math.atan2(y, dx)
    r = math.hypot(dx, y)
    rw = r - ee_offset * math.cos(pitch)
    zw = z - _SHOULDER_Z + ee_offset * math.sin(pitch)
    d = (rw * rw + zw * zw - _L2 * _L2 - _L3 * _L3) / (2.0 * _L2 * _L3)
    if not -1.0 <= d <= 1.0:
        return None
    gamma = math.acos(d)  # how far the forearm bends down from the upper arm
    e2 = math.atan2(zw, rw) + math.atan2(_L3 * math.sin(gamma), _L2 + _L3 * math.cos(gamma))
    e3 = e2 - gamma
    q2 = _L2_ELEV - e2
    q3 = -e3 - q2
    q4 = pitch - q2 - q3
    q = np.array([q1, q2, q3, q4])
    if np.any(q < OMX_LIMITS[:, 0] - 1e-9) or np.any(q > OMX_LIMITS[:, 1] + 1e-9):
        return None
    return q
