"""One XM430 model (sim.motor_model) behind both SimBus and the Protocol 2.0 emulator: the firmware gains come
from the control table's registers by the e-manual's conversion rules, both plants drive the same current for
the same state, and the realistic sensing profile departs from the controller's model as documented."""

from __future__ import annotations

import numpy as np
import pytest

from common import xm430
from common.motor_bus import OperatingMode
from sim.dynamixel.motor import LoadParams, MotorModel
from sim.motor_model import FirmwareGains, MotorParams, Sensing
from sim.world import SimWorld


def test_default_registers_give_the_documented_loop_gains() -> None:
    p = MotorParams()
    g = p.loop_gains()
    # Position_P_Gain 800 -> KPP = 6.25 PWM LSB per count; 885 LSB = 12 V; R = 12 V / 2.3 A
    assert p.resistance == pytest.approx(12.0 / 2.3)
    assert g.pos_p_volts == pytest.approx(800 / 128 * 4096 / (2 * np.pi) * 12 / 885)  # V per rad
    assert 10.0 < g.pos_p_volts / p.resistance < 11.0  # A/rad at stall
    assert p.back_emf / p.resistance == pytest.approx(0.4775, rel=1e-3)  # A per rad/s of back-EMF damping
    assert g.pos_i_volts == g.pos_d_volts == 0.0  # their registers default to 0
    # current-based position: the PID's output is a current in Goal_Current LSBs
    assert g.pos_p_amps == pytest.approx(800 / 128 * 4096 / (2 * np.pi) * xm430.AMP_PER_LSB)
    # doubling the register doubles the gain
    assert p.loop_gains(FirmwareGains(position_p=1600)).pos_p_volts == pytest.approx(2 * g.pos_p_volts)


@pytest.mark.parametrize("mode", [OperatingMode.POSITION, OperatingMode.VELOCITY,
                                  OperatingMode.CURRENT_BASED_POSITION, OperatingMode.CURRENT])
def test_simbus_and_the_emulator_drive_the_same_current(mode: OperatingMode) -> None:
    """Same goal, same shaft position and speed: the MuJoCo bus and the emulator's motor ask the same
    current of the XM430 (one model, not two)."""
    world = SimWorld.omx(sensing="ideal")
    bus = world.bus("follower")
    bus.set_mode(mode)
    bus.enable()
    theta, omega = 0.1, 0.8
    q = world.joint_positions("follower")
    q[0] = theta
    world.set_joint_positions("follower", q)
    world.data.qvel[bus.dof_adr[0]] = omega
    goal_pos, goal_vel, goal_cur = 0.35, 1.5, 0.4
    bus.write_position(np.r_[goal_pos, q[1:]])
    bus.write_velocity(np.r_[goal_vel, np.zeros(4)])
    bus.write_current(np.full(5, goal_cur))
    bus.apply(1e-3)
    sim_current = float(bus.current[0])

    motor = MotorModel(LoadParams(), theta=theta)
    motor.omega = omega
    emu_current = motor.demand(int(mode), True, float(bus.goal_current[0]), float(bus.goal_velocity[0]),
                               float(bus.goal_position[0]), bus.current_limit[0], FirmwareGains(), 1e-3)
    assert emu_current == pytest.approx(sim_current, rel=1e-6, abs=1e-9)
    bus.disable()


def test_a_position_mode_motor_is_damped_by_its_back_emf() -> None:
    """At the goal but moving, a PWM-driven motor pulls current against its own speed: (0 - k_e*w)/R."""
    p = MotorParams()
    m = MotorModel(LoadParams(motor=p))
    m.omega = 1.0
    i = m.demand(int(OperatingMode.POSITION), True, 0.0, 0.0, 0.0, 3.2, FirmwareGains(), 1e-3)
    assert i == pytest.approx(-p.back_emf / p.resistance)


def test_realistic_sensing_departs_from_the_controllers_model() -> None:
    ideal, real = SimWorld.omx(sensing="ideal"), SimWorld.omx()
    assert real.sensing == Sensing.xm430()
    k_ideal, k_real = ideal.bus("follower").k_t, real.bus("follower").k_t
    assert np.all(k_ideal == xm430.TORQUE_CONSTANT_NM_PER_A)
    rel = k_real / xm430.TORQUE_CONSTANT_NM_PER_A - 1.0
    assert np.all(np.abs(rel) <= 0.10) and np.ptp(rel) > 0.02  # each motor its own, within +-10 %
    assert not np.allclose(real.bus("leader").k_t, k_real)
    # the same robot every time (the draws follow unit_seed, not the episode)
    np.testing.assert_array_equal(SimWorld.omx().bus("follower").k_t, k_real)
    assert not np.array_equal(SimWorld.omx(sensing=Sensing.xm430(unit_seed=1)).bus("follower").k_t, k_real)
    # joint friction differs from the identified one, within +-30 %
    f_rel = real.model.dof_frictionloss[:5] / ideal.model.dof_frictionloss[:5] - 1.0
    assert np.all(np.abs(f_rel) <= 0.30) and np.ptp(f_rel) > 0.05
    # Present_Current is noisy (whole LSBs), the current loop lags
    bus = real.bus("follower")
    bus.set_mode(OperatingMode.CURRENT)
    bus.enable()
    bus.write_current(np.full(5, 0.5))
    real.step(1)
    assert 0.0 < bus.current[0] < 0.5
    pos, vel, cur = np.zeros(5), np.zeros(5), np.zeros(5)
    reads = []
    for _ in range(400):
        real.step(1)
        bus.read(pos, vel, cur)
        reads.append((cur[0], bus.current[0]))
    got, true = (np.asarray(x) / xm430.AMP_PER_LSB for x in zip(*reads, strict=True))
    assert np.allclose(got, np.round(got))  # whole LSBs on the wire
    noise = got - true  # what the reading adds to the current the motor really drives
    assert 1.5 < noise.std() < 2.6 and abs(noise.mean()) < 0.5
    bus.disable()
