"""SimBus speaks the MotorBus contract with XM430 quantization and firmware loops; SimWorld steps physics,
builds several pairs, resets by seed, and reports true contact torque (all on real MuJoCo physics)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common import xm430
from common.motor_bus import BusFault, MotorBus, OperatingMode
from sim.robots import omx
from sim.world import SimWorld


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld.omx(sensing="ideal")  # the bus contract, exactly (realism has its own test below)


def test_simbus_is_a_motorbus_and_quantizes_like_an_xm430(world):
    world.reset()
    bus = world.bus("follower")
    assert isinstance(bus, MotorBus) and bus.n_motors == 5
    world.set_joint_positions("follower", [0.1234567, -0.2, 0.3, 0.4, 0.5])
    pos, vel, cur = np.zeros(5), np.zeros(5), np.zeros(5)
    bus.set_mode(OperatingMode.CURRENT)
    bus.enable()
    sent = bus.write_current(np.array([0.01, -0.5, 9.0, -9.0, 0.0041]))
    counts = sent / xm430.AMP_PER_LSB
    assert np.allclose(counts, np.round(counts))  # whole LSBs
    limit = xm430.CURRENT_LIMIT_DEFAULT_LSB * xm430.AMP_PER_LSB
    assert sent[2] == pytest.approx(limit) and sent[3] == pytest.approx(-limit)  # clipped to Current_Limit
    world.step(5)
    bus.read(pos, vel, cur)
    for x, lsb in ((pos, xm430.RAD_PER_COUNT), (vel, xm430.RAD_S_PER_LSB), (cur, xm430.AMP_PER_LSB)):
        assert np.allclose(x / lsb, np.round(x / lsb), atol=1e-9)
    assert abs(pos[0] - 0.1234567) < 2 * xm430.RAD_PER_COUNT
    # the motor drives at most what a 12 V supply allows (2.3 A stall), whatever the limit register says
    assert np.abs(cur).max() <= 2.3 + 1e-9
    bus.disable()


def test_position_and_velocity_modes_run_the_firmware_loops(world):
    world.reset()
    bus = world.bus("arm_follower")
    bus.set_mode(OperatingMode.POSITION)
    bus.enable()
    goal = np.array([0.3, -0.2, 0.4, 0.2, 0.4])
    bus.write_position(goal)
    world.step(1500)
    pos, vel, cur = np.zeros(5), np.zeros(5), np.zeros(5)
    bus.read(pos, vel, cur)
    assert np.abs(pos - goal).max() < 0.05
    bus.set_mode([OperatingMode.VELOCITY] + [OperatingMode.POSITION] * 4)
    assert bus.enabled  # set_mode turned torque off and back on, as the backend must
    bus.write_velocity(np.array([1.0, 0, 0, 0, 0]))
    world.step(800)
    bus.read(pos, vel, cur)
    assert vel[0] == pytest.approx(1.0, abs=0.1)
    bus.disable()
    with pytest.raises(ValueError, match="PWM"):
        bus.set_mode(OperatingMode.PWM)


def test_dead_bus_raises_busfault(world):
    bus = world.bus("leader")
    bus.fault = "no status packet"
    with pytest.raises(BusFault, match="no status"):
        bus.read(np.zeros(5), np.zeros(5), np.zeros(5))
    bus.fault = None
    bus.disable()  # always safe, even after a fault


def test_torque_off_arm_falls_and_hand_wrench_pushes(world):
    world.reset()
    q0 = np.array([0.0, 0.0, 0.5, 0.0, 0.0])
    world.set_joint_positions("leader", q0)
    world.step(100)  # torque off: gravity beats the gearbox friction, the forearm drops
    assert world.joint_positions("leader")[2] > q0[2] + 0.05
    world.reset()
    world.set_joint_positions("leader", np.zeros(5))
    world.set_hand_wrench("leader", np.array([0.0, 3.0, 0.0]))  # push the tool sideways: joint 1 turns
    world.step(200)
    assert world.joint_positions("leader")[0] > 0.05
    world.set_hand_wrench("leader", np.zeros(3))


def test_two_pairs_reset_seed_and_model_hash():
    w2 = SimWorld.omx(pairs=("left", "right"))
    assert set(w2.arms) == {"left_leader", "left_follower", "right_leader", "right_follower"}
    with pytest.raises(KeyError, match="left_leader"):
        w2.bus("leader")  # ambiguous with two pairs
    assert w2.model_hash == SimWorld.omx(pairs=("left", "right")).model_hash
    assert w2.model_hash != SimWorld.omx().model_hash
    w2.set_joint_positions("right_follower", np.full(5, 0.2))
    w2.step(10)
    assert w2.tick == 10 and w2.time_ns == 10_000_000
    a = w2.rng.normal()
    w2.reset(seed=3)
    assert w2.tick == 0 and np.allclose(w2.joint_positions("right_follower"), 0.0)
    w2.reset(seed=3)
    assert w2.rng.normal() == np.random.default_rng(3).normal() and isinstance(a, float)
    names = [mujoco.mj_id2name(w2.model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(w2.model.ncam)]
    assert {"overhead", "side", "left_gripper", "right_gripper"} <= set(names)


def test_true_contact_torque_matches_a_static_push():
    scene = omx.build_scene()
    # a block beside the forearm; a hand torque on joint 1 swings the arm into it
    scene.spec.worldbody.add_geom(name="block", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.2, 0.09, 0.2],
                                  size=[0.1, 0.02, 0.1])
    w = SimWorld(scene)
    w.set_joint_positions("follower", np.zeros(5))
    tau = np.array([0.5, 0, 0, 0, 0])
    for _ in range(1500):
        w.set_hand_torque("follower", tau)
        w.step()
    truth = w.true_contact_torque("follower")
    # at rest against the block, the contact carries the hand's torque on joint 1 (less gearbox friction)
    assert w.data.ncon > 0
    assert truth[0] == pytest.approx(0.5, abs=omx.FRICTIONLOSS + 0.01)


def test_current_loop_lag_and_current_noise_options():
    from sim.motor_model import Sensing

    w = SimWorld.omx(sensing=Sensing(current_tau=0.005, current_noise_lsb=2.0), seed=4)
    bus = w.bus("follower")
    bus.set_mode(OperatingMode.CURRENT)
    bus.enable()
    bus.write_current(np.full(5, 0.5))
    w.step(1)
    assert 0.0 < bus.current[0] < 0.25  # a 5 ms lag: one tick gets about a sixth of the way
    w.step(40)
    assert bus.current[0] == pytest.approx(0.5 * 2.69e-3 * round(0.5 / 2.69e-3) / 0.5, rel=0.02)
    reads = []
    pos, vel, cur = np.zeros(5), np.zeros(5), np.zeros(5)
    for _ in range(50):
        bus.read(pos, vel, cur)
        reads.append(cur[0])
    assert np.std(reads) > 0  # Present_Current is noisy, in whole LSBs
    assert np.allclose(np.array(reads) / xm430.AMP_PER_LSB, np.round(np.array(reads) / xm430.AMP_PER_LSB))
    bus.disable()


def test_current_based_position_caps_the_current_at_goal_current():
    w = SimWorld.omx()
    bus = w.bus("follower")
    bus.set_mode(OperatingMode.CURRENT_BASED_POSITION)
    bus.enable()
    bus.write_current(np.full(5, 0.05))  # in this mode Goal_Current is the cap of the position loop
    bus.write_position(np.array([1.0, 0.0, 0.0, 0.0, 0.0]))  # far away: the loop wants far more than 50 mA
    w.step(20)
    pos, vel, cur = np.zeros(5), np.zeros(5), np.zeros(5)
    bus.read(pos, vel, cur)
    assert cur[0] == pytest.approx(0.05, abs=2 * xm430.AMP_PER_LSB)
    bus.write_current(np.full(5, 1.0))
    w.step(1500)
    bus.read(pos, vel, cur)
    assert pos[0] > 0.8  # with a useful cap it gets there
    bus.disable()
