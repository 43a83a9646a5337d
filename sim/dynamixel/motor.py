"""The emulator's plant: one XM430-W350 on a one-joint load, driven by the shared motor model.

    J·dω/dt = K_t·I − b·ω − τ_c·sign(ω) + τ_load

The motor itself (electrical constants, the firmware's loops, the current loop against the back-EMF) is
sim.motor_model, the same model SimBus runs on MuJoCo joints; what lives here is only the rigid load the
emulator has instead of a MuJoCo arm. Current-controlled modes (Current, Current-based Position) drive the
current loop's target; PWM-driven modes (Position, Velocity, PWM) drive a voltage, so the current is
(V − k_e·ω)/R and the back-EMF damps the motion.

Integration is semi-implicit (viscous term implicit), stable at the emulator's 1 ms step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.motor_bus import OperatingMode
from sim.motor_model import (
    PWM_FULL_LSB,
    FirmwareGains,
    LoopGains,
    MotorParams,
    position_amps,
    position_volts,
    pwm_drive_current,
    velocity_volts,
    voltage_limit_scalar,
)

_POSITION_MODES = (OperatingMode.POSITION, OperatingMode.EXTENDED_POSITION)
_CURRENT = int(OperatingMode.CURRENT)  # a plain int: compared every physics step


@dataclass(slots=True)
class LoadParams:
    """The rigid load on the emulated shaft, and the XM430 that drives it."""

    inertia: float = 0.01  # kg·m² at the output shaft (rotor inertia × gear ratio², plus a small arm)
    viscous: float = 0.1  # N·m·s/rad
    coulomb: float = 0.05  # N·m
    motor: MotorParams = field(default_factory=MotorParams)


class MotorModel:
    """State in SI at the output shaft: `theta` (rad, 0 = 2048 counts before homing), `omega`, `current`."""

    def __init__(self, params: LoadParams | None = None, theta: float = 0.0) -> None:
        self.p = params or LoadParams()
        self.theta = theta
        self.omega = 0.0
        self.current = 0.0
        self.load_torque = 0.0  # external torque (gravity, a hand), N·m; tests set it
        self._pos_integral = 0.0
        self._vel_integral = 0.0
        self._gains_key: FirmwareGains | None = None
        self._gains: LoopGains | None = None

    def _loop_gains(self, registers: FirmwareGains) -> LoopGains:
        # the host rarely writes the gain registers: convert once per change (the emulator passes the same
        # object until then, so identity settles it without comparing fields)
        if registers is not self._gains_key and registers != self._gains_key:
            self._gains_key, self._gains = registers, self.p.motor.loop_gains(registers)
        assert self._gains is not None
        return self._gains

    def demand(self, mode: int, torque_on: bool, goal_current: float, goal_velocity: float,
               goal_position: float, current_limit: float, registers: FirmwareGains, dt: float = 1e-3,
               goal_pwm: float = 0.0) -> float:
        """The current (A) the motor drives in `mode` for the next step: the current loop's target within the
        supply (current modes) or what the PWM voltage drives against the back-EMF (voltage modes)."""
        if not torque_on:
            self._pos_integral = self._vel_integral = 0.0
            return 0.0
        m = self.p.motor
        if mode == _CURRENT:  # no firmware loop but the current loop's
            target = max(-current_limit, min(current_limit, goal_current))
            return voltage_limit_scalar(target, self.omega, m)
        g = self._loop_gains(registers)
        if mode == OperatingMode.CURRENT_BASED_POSITION:
            err = goal_position - self.theta
            self._pos_integral += err * dt
            lim = min(current_limit, abs(goal_current))
            target = max(-lim, min(lim, position_amps(err, self._pos_integral, -self.omega, g)))
            return voltage_limit_scalar(target, self.omega, m)
        if mode in _POSITION_MODES:
            err = goal_position - self.theta
            self._pos_integral += err * dt
            volts = position_volts(err, self._pos_integral, -self.omega, g)
        elif mode == OperatingMode.VELOCITY:
            err = goal_velocity - self.omega
            # the firmware's anti-windup, here a bound on the integral (Ka is not documented)
            self._vel_integral = max(-1.0, min(1.0, self._vel_integral + err * dt))
            volts = velocity_volts(err, self._vel_integral, g)
        elif mode == OperatingMode.PWM:
            volts = goal_pwm / PWM_FULL_LSB * m.supply_v
        else:
            return 0.0
        return float(pwm_drive_current(volts, self.omega, m))

    def step(self, dt: float, current: float) -> None:
        p = self.p
        self.current = current
        tau = p.motor.k_t * current + self.load_torque
        if self.omega == 0.0 and abs(tau) <= p.coulomb:
            return  # static friction holds
        friction = math.copysign(p.coulomb, self.omega if self.omega != 0.0 else tau)
        omega_new = (self.omega + dt * (tau - friction) / p.inertia) / (1.0 + dt * p.viscous / p.inertia)
        if self.omega != 0.0 and omega_new * self.omega < 0.0 and abs(tau) <= p.coulomb:
            omega_new = 0.0  # friction stops the shaft; it does not reverse it
        self.omega = omega_new
        self.theta += dt * omega_new
