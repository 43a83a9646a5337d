"""The gripper's end stops against pushes the motor cannot resist (issue 12, finding 1: whatever a chunk says,
the follower stays within its position limits).

A worst valid chunk could fold the arm onto its own base; the base then pushed a finger open harder than the
gripper's current cap resists, and only the rack's mechanical stop kept the finger inside its range. The
limiter's self-collision keep-out (control/limits.py) now keeps the arm out of its base; the stop stays the
last line of defence. These reproduce it deterministically: the stop alone under a steady push, then the
driver (in-process, real MuJoCo, the realistic XM430 sensing) with the arm folded onto its base under the
torque-at-its-bound chunk of the chunk-safety test: without the keep-out the base presses a finger harder
than the motor can pull and the stop holds it; with the keep-out the arm is pushed out of its base and the
base never presses a finger that hard.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from biact.experiments.sim_session import SimSession, sim_rig_config
from common import xm430
from common.messages import ActionChunk
from services.arm_driver.config import ChunkConfig
from services.arm_driver.control import load_robot_config
from sim.robots.omx import GRIPPER_M_PER_RAD
from sim.world import SimWorld

ROBOT = load_robot_config("omx")
LO, HI = ROBOT.array("pos_min"), ROBOT.array("pos_max")
CURRENT_LIMIT = ROBOT.array("current_limit")
GRIPPER = 4
# the largest force the gripper's motor exerts on a finger at its current cap (N)
MOTOR_FORCE = ROBOT.array("k_t")[GRIPPER] * CURRENT_LIMIT[GRIPPER] / GRIPPER_M_PER_RAD


def test_the_gripper_stop_holds_a_finger_pushed_open_harder_than_the_motor_can_resist() -> None:
    world = SimWorld.omx()
    m, d = world.model, world.data
    bus = world.bus("arm_follower")
    bus.enable()
    main, sub = (m.joint(f"arm_follower_{n}") for n in ("gripper", "gripper_sub"))
    for j in (main, sub):  # both fingers at the open stop
        d.qpos[j.qposadr[0]] = HI[GRIPPER] * GRIPPER_M_PER_RAD
    close = np.zeros(5)
    close[GRIPPER] = -CURRENT_LIMIT[GRIPPER]  # the motor pulls the fingers closed at its cap
    pos, vel, cur = np.zeros(5), np.zeros(5), np.zeros(5)
    for finger in (sub, main):
        worst = -np.inf
        for t in range(1500):  # from just over the motor's force to three times it, then held
            bus.write_current(close)
            d.qfrc_applied[:] = 0.0
            d.qfrc_applied[finger.dofadr[0]] = MOTOR_FORCE * (1.05 + 1.95 * min(t / 500, 1.0))
            world.step()
            bus.read(pos, vel, cur)
            worst = max(worst, pos[GRIPPER] - HI[GRIPPER])
        true_pos = d.qpos[main.qposadr[0]] / GRIPPER_M_PER_RAD
        assert true_pos >= HI[GRIPPER] - 0.01, f"{finger.name}: the push did not hold the finger at the stop"
        # the reading: whole encoder counts, so inside means within half a count of the limit
        assert worst <= 0.0, f"{finger.name}: read {worst * 1e3:.2f} mrad past pos_max"
        print(f"{finger.name}: true {(true_pos - HI[GRIPPER]) * 1e3:+.3f} mrad, read {worst * 1e3:+.3f} mrad")
        assert true_pos - HI[GRIPPER] < 0.5 * xm430.RAD_PER_COUNT, f"{finger.name}: sank into the stop"
    d.qfrc_applied[:] = 0.0


def _base_push_on_fingers(m: mujoco.MjModel, d: mujoco.MjData, base: int, fingers: set[int]) -> float:
    """The largest normal force (N) of a contact between the follower's base and one of its fingers."""
    f = np.zeros(6)
    largest = 0.0
    for i in range(d.ncon):
        c = d.contact[i]
        bodies = {int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])}
        if base in bodies and bodies & fingers:
            mujoco.mj_contactForce(m, d, i, f)
            largest = max(largest, f[0])
    return largest


@pytest.mark.parametrize("keepout", [False, True], ids=["without_keepout", "with_keepout"])
def test_a_chunk_that_folds_the_arm_onto_its_base_keeps_the_gripper_within_its_limits(keepout: bool) -> None:
    chunks = ChunkConfig(timeout_s=0.2, blend_s=0.02)  # as the chunk-safety test's deployment
    robot = ROBOT if keepout else dataclasses.replace(ROBOT, keepout=())
    normals, offsets = ROBOT.keepout_planes()
    session = SimSession(sim_rig_config(pace="realtime", chunks=chunks), robot=robot)
    try:
        m, d = session.world.model, session.world.data
        base = m.body("main_follower_base").id
        fingers = {m.body(f"main_follower_finger_{s}").id for s in ("l", "r")}
        driver = session.driver
        pair = driver.pairs[0]
        # wrist folded back over the base, gripper nearly open: where the service test's swing left the arm
        session.world.set_joint_positions("main_follower", np.array([-1.18, 0.03, 0.78, 1.44, 0.9]))
        driver.set_mode(pair, "autonomous", reason="end-stop test")
        session.run(max_ticks=500)
        tau = 0.999 * (1 + chunks.ref_tolerance) * ROBOT.array("k_t") * CURRENT_LIMIT
        excursion, peak_current, push = np.full(5, -np.inf), np.zeros(5), 0.0
        for seq in range(20):  # the chunk-safety test's tau_up: hold here, torque at its bound upward
            now = session.rig.now_ns() - 10_000_000  # planned on the last state block, as a policy does
            ref = np.zeros((100, 3, 5))
            ref[:, 0, :] = pair.controller.follower.pos
            ref[:, 2, :] = -tau  # a negative leader torque pulls the follower toward pos_max
            chunk = ActionChunk(t_ns=now, rig=driver.rig, arm=pair.name, seq=seq, obs_t_ns=now, t0_ns=now,
                                dt_ns=10_000_000, fields=["pos", "vel", "tau"], joints=pair.joint_list,
                                model="worst", ref=ref)
            assert driver.offer_chunk(pair, chunk, session.rig.now_ns()) is None
            for _ in range(100):
                session.run(max_ticks=1)
                f = pair.controller.follower
                excursion = np.maximum(excursion, np.maximum(f.pos - HI, LO - f.pos))
                peak_current = np.maximum(peak_current, np.abs(f.i_cmd))
                push = max(push, _base_push_on_fingers(m, d, base, fingers))
        out_of_it = float((offsets - normals @ session.world.joint_positions("main_follower")).min())
    finally:
        session.close()
    print(f"keep-out {keepout}: base push on a finger up to {push:.0f} N (motor {MOTOR_FORCE:.0f} N), "
          f"plane distance at the end {out_of_it:+.3f} rad")
    if keepout:  # pushed out of its base, the arm never presses a finger harder than the motor can pull
        assert push < MOTOR_FORCE and out_of_it >= 0.0, (push, out_of_it)
    else:  # the scenario happened: the base pushed a finger harder than the gripper's motor can pull back
        assert push > MOTOR_FORCE, f"the base pressed a finger with {push:.0f} N only"
    assert np.all(excursion <= 0.0), f"past a limit by {np.round(excursion * 1e3, 2)} mrad"
    assert np.all(peak_current <= CURRENT_LIMIT + xm430.AMP_PER_LSB / 2), "current over the cap"
