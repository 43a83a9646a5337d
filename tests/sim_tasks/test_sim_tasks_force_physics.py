"""DESIGN.md 7, "What makes force matter in the simulation", on the real OMX model and its SimBus.

The follower's arm joints run the XM430 firmware position loop (POSITION mode) along a lift-and-carry path;
the gripper is either force controlled (CURRENT mode, a constant squeeze torque) or position controlled
(POSITION mode, a fixed width). That isolates the physics the experiment depends on from any controller
tuning:
- a 40 mm heavy object (honey bottle, 79 g) is not carried by a position-only grip at the width learned on the
  66 mm softball, but is carried by the same squeeze torque under force control;
- weight needs grip force: too weak a squeeze lets it slip while the arm accelerates;
- at the same torque the fingers travel much further into a soft ball than into a hard one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from common import xm430
from common.motor_bus import OperatingMode
from sim.kinematics.omx import OmxKinematics
from sim.objects import grasp_height
from sim.operators.pick_place import GRIP_CENTER_OFFSET, gripper_angle_for_width
from sim.robots import omx
from sim.tasks import make_task
from sim.world import SimWorld

PITCH = 1.25
LEARNED_TORQUE = 0.10  # N*m: about the steady grasp torque of the scripted softball demonstrations
FINGERTIP_CLEARANCE = 0.02  # m: lowest grip height at which the fingertips clear the table at PITCH
WEAK_TORQUE = 0.04  # N*m: just past the gripper's own friction (0.03 N*m), a squeeze of well under 1 N


@dataclass
class GripResult:
    contact_angle: float | None  # gripper motor angle at first two-finger contact
    steady_angle: float  # after squeezing
    lifted: bool  # object 4 cm up after the lift
    carried: bool  # still up after the sideways acceleration
    physics: dict = field(default_factory=dict)  # the task's grasp record (grip force, slip, damage)


def grip_and_carry(obj: str, mode: str, value: float, lift: bool = True) -> GripResult:
    """mode 'force': squeeze with `value` N*m; mode 'position': hold the gripper at `value` motor rad."""
    scene = omx.build_scene()
    task = make_task("pick_place", object_name=obj)
    task.build(scene)
    world = SimWorld(scene)
    task.reset(world, seed=0)
    kin = OmxKinematics(ee_offset=GRIP_CENTER_OFFSET)
    p0 = task.object_position(world)
    # the stiff firmware position loop would jam the fingertips into the table under a low grip; stay clear
    grasp = np.array([p0[0], p0[1], max(grasp_height(task.obj), FINGERTIP_CLEARANCE)])
    q = kin.ik(grasp, PITCH)
    assert q is not None
    open_angle = min(gripper_angle_for_width(task.obj.width + 0.012), 0.86)
    world.set_joint_positions("follower", np.r_[q, open_angle])
    bus = world.bus("follower")
    grip_mode = OperatingMode.CURRENT if mode == "force" else OperatingMode.POSITION
    bus.set_mode([OperatingMode.POSITION] * 4 + [grip_mode])
    bus.enable()
    goal = np.r_[q, open_angle]
    cur = np.zeros(5)
    pos, vel, i_meas = np.zeros(5), np.zeros(5), np.zeros(5)
    contact = None

    def run(seconds: float, path=None) -> None:  # noqa: ANN001
        nonlocal contact
        n = int(seconds * 1000)
        for k in range(n):
            if path is not None:
                qq = kin.ik(path((k + 1) / n), PITCH)
                if qq is not None:
                    goal[:4] = qq
            bus.write_position(goal)
            bus.write_current(cur)
            world.step()
            if contact is None:
                left, right, _, _ = task.contacts(world)
                if left and right:
                    bus.read(pos, vel, i_meas)
                    contact = float(pos[4])

    run(0.2)
    if mode == "force":
        cur[4] = -value / xm430.TORQUE_CONSTANT_NM_PER_A  # closing is the negative direction
    else:
        goal[4] = value
    run(0.8)
    bus.read(pos, vel, i_meas)
    steady = float(pos[4])
    if not lift:
        return GripResult(contact, steady, False, False, task.physics())
    up = grasp + [0, 0, 0.08]
    run(0.8, lambda s: grasp + (up - grasp) * (3 * s * s - 2 * s**3))
    lifted = task.object_position(world)[2] > 0.04
    side = up + [0, 0.12, 0]
    run(0.35, lambda s: up + (side - up) * s * s)  # accelerate sideways at about 2 m/s^2
    run(0.3)
    carried = task.object_position(world)[2] > 0.04
    return GripResult(contact, steady, lifted, carried, task.physics())


@pytest.fixture(scope="module")
def softball_grip() -> GripResult:
    r = grip_and_carry("softball", "force", LEARNED_TORQUE)
    assert r.contact_angle is not None and r.carried, "the softball must be carried at its learned torque"
    return r


def test_heavy_40mm_object_needs_force_not_the_learned_width(softball_grip: GripResult) -> None:
    learned_width = softball_grip.steady_angle  # what a position-only policy learned on the softball
    by_position = grip_and_carry("honey_bottle", "position", learned_width)
    by_force = grip_and_carry("honey_bottle", "force", LEARNED_TORQUE)
    assert not by_position.carried, "a position-only grip at the softball width must not carry the honey"
    assert by_force.lifted and by_force.carried, "the learned squeeze torque must carry the honey bottle"
    assert by_force.steady_angle < learned_width - 0.3  # closed 6 mm per finger past the learned width


def test_weight_needs_grip_force() -> None:
    """The heavy, slippery honey bottle (79 g, plastic on the fingers' plastic) slides out of a weak grip as
    the arm lifts and swings it; the learned squeeze carries it with barely any slip."""
    weak = grip_and_carry("honey_bottle", "force", WEAK_TORQUE)
    assert weak.contact_angle is not None, "the weak squeeze must still close on the bottle"
    assert weak.physics["held_s"] > 0.1, "it was between both fingers before it slipped"
    assert not weak.carried, f"79 g on a {WEAK_TORQUE} N*m squeeze must slip"
    strong = grip_and_carry("honey_bottle", "force", LEARNED_TORQUE)
    assert strong.carried and strong.physics["slip_mm"] < 3.0, strong.physics


def test_finger_travel_at_the_same_torque_depends_on_hardness(softball_grip: GripResult) -> None:
    hard = grip_and_carry("table_tennis_ball", "force", LEARNED_TORQUE, lift=False)
    assert hard.contact_angle is not None and softball_grip.contact_angle is not None
    soft_travel = softball_grip.contact_angle - softball_grip.steady_angle
    hard_travel = hard.contact_angle - hard.steady_angle
    # travel in motor rad; 0.1 rad is 2 mm per finger
    assert soft_travel > 0.15, soft_travel
    assert hard_travel < 0.05, hard_travel
    assert soft_travel > 4 * max(hard_travel, 0.005)
