"""ALPHA-alpha: two 6-DOF + gripper pairs in one world under bilateral teleop with model-based
compensation."""

from __future__ import annotations

import mujoco
import numpy as np

from services.arm_driver.control import load_robot_config


def test_alpha_bimanual_teleop_tracks_on_both_pairs(rig):
    cfg = load_robot_config("alpha")
    assert cfg.n == 7 and cfg.compensation == "model"
    r = rig.make_rig(cfg, pairs=("left", "right"), robot="alpha")
    world = r.sim.world
    assert set(world.arms) == {"left_leader", "left_follower", "right_leader", "right_follower"}
    cams = {mujoco.mj_id2name(world.model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(world.model.ncam)}
    assert cams == {"overhead", "side", "left_gripper", "right_gripper"}
    home = np.array([0.0, -0.2, 0.3, 0.0, 0.5, 0.0, 0.2])
    for arm in world.arms:
        world.set_joint_positions(arm, home)
    assert world.data.ncon == 0
    pairs = [rig.RigPair(r, p) for p in ("left", "right")]
    for p in pairs:
        p.set_mode("teleop")
    k_h = np.array([3.0, 4.0, 3.0, 1.0, 1.5, 1.0, 0.05])
    freq = np.array([0.2, 0.3, 0.35, 0.4, 0.45, 0.5, 0.3])
    err = np.zeros((2500, 14))
    for k in range(2500):
        t = k * 1e-3
        for phase, p in enumerate(pairs):
            target = home + min(1.0, t) * 0.3 * np.sin(2 * np.pi * freq * t + phase)
            q = world.joint_positions(f"{p.p.name}_leader")
            world.set_hand_torque(f"{p.p.name}_leader", k_h * (target - q) - 0.03 * k_h * p.ctl.leader.vel)
        pairs[0].tick()  # one tick of the rig runs both pairs
        err[k] = np.concatenate([world.joint_positions(f"{x}_leader") - world.joint_positions(f"{x}_follower")
                                 for x in ("left", "right")])
    assert np.sqrt((err[500:] ** 2).mean(axis=0)).max() < 0.02
    assert np.ptp(world.joint_positions("left_follower") - home) > 0.05  # the arms moved
