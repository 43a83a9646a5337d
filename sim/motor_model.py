"""The one XM430-W350 model of the simulation: SimBus (MuJoCo) and the Protocol 2.0 emulator (sim/dynamixel)
both drive their plants through it.

What it models, all at the output shaft (the gripper in motor radians):

- the electrical side, from the e-manual's 12 V ratings: winding resistance R = 12 V / 2.3 A (stall) and
  back-EMF constant k_e = 12 V / 46 rpm (no load), so the current a voltage V drives is I = (V - k_e*w)/R;
- the firmware's loops, with the control table's gain registers converted by the e-manual's rules
  (KPP = Position_P_Gain/128, KPI = /65536, KPD = /16; KVP = Velocity_P_Gain/128, KVI = /65536):
    * Position (3), Extended Position (4): position PID -> a PWM duty (885 = 100 % of the supply) -> the
      motor, so the back-EMF damps it (no current loop in between);
    * Velocity (1): velocity PI -> PWM, likewise;
    * Current-based Position (5): the same PID computes a target current (in Goal_Current LSBs), capped by
      Goal_Current and Current_Limit, which the current loop then drives;
    * Current (0): Goal_Current (capped by Current_Limit) through the current loop;
  with the default registers (P 800, I 0, D 0; velocity P 100, I 1920) the position loop is about 10.6 A/rad
  at stall and the back-EMF adds 0.48 A/(rad/s) of damping;
- the current loop: it reaches its target within what the supply can push against the back-EMF
  (I in [-Is(1 + w/w0), Is(1 - w/w0)]), with an optional first-order lag;
- sensing: Present_Current in 2.69 mA LSBs with optional Gaussian noise, and a plant torque constant that
  may differ per motor from the nominal one the controller assumes (`Sensing`).

The firmware's control period is not documented; the I and D terms are taken per millisecond (its Realtime
Tick), an assumption that matters only when those registers are non-zero (the I of the velocity loop is).

Data plus small functions that work on floats and on numpy arrays alike (no allocation where the caller
passes `out`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common import xm430

SUPPLY_V = 12.0  # the e-manual's recommended supply; stall and no-load figures are quoted at it
STALL_CURRENT_A = 2.3  # at 12 V (e-manual)
PWM_FULL_LSB = 885  # Goal_PWM / PWM_Limit unit: 885 = 100 % duty (about 0.113 % per LSB)
FIRMWARE_PERIOD_S = 1e-3  # assumed period of the firmware loops for the I and D terms (see the module doc)
COUNTS_PER_RAD = xm430.COUNTS_PER_REV / (2.0 * math.pi)


@dataclass(frozen=True)
class FirmwareGains:
    """The gain registers of the control table (their defaults are the e-manual's initial values)."""

    position_p: int = 800  # Position_P_Gain (84)
    position_i: int = 0  # Position_I_Gain (82)
    position_d: int = 0  # Position_D_Gain (80)
    velocity_p: int = 100  # Velocity_P_Gain (78)
    velocity_i: int = 1920  # Velocity_I_Gain (76)


@dataclass(frozen=True)
class LoopGains:
    """The firmware loops in SI: what a register set means at the shaft for a given supply.

    Position loop, output in volts (PWM modes) per rad, per rad*s (integral), per rad/s (derivative); velocity
    loop in volts per rad/s and per rad; `pos_*_amps` are the current-based-position loop's gains in A (its
    PID output is a current, in Goal_Current LSBs)."""

    pos_p_volts: float
    pos_i_volts: float
    pos_d_volts: float
    vel_p_volts: float
    vel_i_volts: float
    pos_p_amps: float
    pos_i_amps: float
    pos_d_amps: float

    @classmethod
    def from_registers(cls, g: FirmwareGains, supply_v: float = SUPPLY_V) -> LoopGains:
        volt = supply_v / PWM_FULL_LSB  # one PWM LSB in volts
        amp = xm430.AMP_PER_LSB  # one current LSB in amperes
        kp, ki, kd = g.position_p / 128.0, g.position_i / 65536.0, g.position_d / 16.0  # per count (per tick)
        per_rad = COUNTS_PER_RAD
        per_rad_s = 1.0 / xm430.RAD_S_PER_LSB
        ticks = 1.0 / FIRMWARE_PERIOD_S
        kvp, kvi = g.velocity_p / 128.0, g.velocity_i / 65536.0
        return cls(
            pos_p_volts=kp * per_rad * volt, pos_i_volts=ki * per_rad * ticks * volt,
            pos_d_volts=kd * per_rad / ticks * volt,
            vel_p_volts=kvp * per_rad_s * volt, vel_i_volts=kvi * per_rad_s * ticks * volt,
            pos_p_amps=kp * per_rad * amp, pos_i_amps=ki * per_rad * ticks * amp,
            pos_d_amps=kd * per_rad / ticks * amp,
        )


@dataclass(frozen=True)
class Sensing:
    """How far the sim's motors are from the controller's idea of them.

    `ideal()`: the controller's nominal K_t is the plant's, Present_Current is exact (quantized only), the
    current loop follows within a tick. `xm430()`, the default of SimWorld: what a real arm gives a
    sensorless force observer (see docs/physics.md for the sources and the reasoning behind each value)."""

    name: str = "ideal"
    current_noise_lsb: float = 0.0  # std of Present_Current noise, in 2.69 mA LSBs
    current_tau: float = 0.0  # s, first-order lag of the current loop in the current-controlled modes
    k_t_spread: float = 0.0  # plant K_t = nominal * (1 + u), u uniform in +-spread, drawn per motor
    friction_spread: float = 0.0  # plant joint friction and damping times (1 + u), u in +-spread, per joint
    unit_seed: int = 0  # which physical robot: fixes the draws above (the same robot episode after episode)

    @classmethod
    def ideal(cls) -> Sensing:
        return cls()

    @classmethod
    def xm430(cls, unit_seed: int = 0) -> Sensing:
        return cls(name="xm430", current_noise_lsb=2.0, current_tau=1e-3, k_t_spread=0.10,
                   friction_spread=0.30, unit_seed=unit_seed)

    @classmethod
    def named(cls, name: str, unit_seed: int = 0) -> Sensing:
        if name == "ideal":
            return cls.ideal()
        if name == "xm430":
            return cls.xm430(unit_seed)
        raise ValueError(f"sensing {name!r} (allowed: ideal, xm430)")

    def draws(self, key: str, n: int, spread: float) -> np.ndarray:
        """n factors (1 + u), u uniform in +-spread, fixed by unit_seed and `key` (a motor or joint group)."""
        if spread <= 0.0:
            return np.ones(n)
        salt = sum((i + 1) * ord(c) for i, c in enumerate(key))
        rng = np.random.default_rng([self.unit_seed, salt])
        return 1.0 + rng.uniform(-spread, spread, n)


@dataclass
class MotorParams:
    """One XM430's plant constants (the controller's config holds its own, identified, estimates)."""

    k_t: float = xm430.TORQUE_CONSTANT_NM_PER_A  # N*m/A at the output shaft (nominal; Sensing may vary it)
    supply_v: float = SUPPLY_V
    stall_current: float = STALL_CURRENT_A  # A at supply_v: V/R
    no_load_speed: float = xm430.NO_LOAD_SPEED_RAD_S  # rad/s at supply_v: where the back-EMF eats the supply
    current_limit_lsb: int = xm430.CURRENT_LIMIT_DEFAULT_LSB
    pwm_limit_lsb: int = PWM_FULL_LSB
    gains: FirmwareGains = field(default_factory=FirmwareGains)

    @property
    def resistance(self) -> float:
        """Ohm: the winding (and driver) resistance implied by the stall current."""
        return self.supply_v / self.stall_current

    @property
    def back_emf(self) -> float:
        """V per rad/s at the shaft: the no-load speed is where it cancels the supply."""
        return self.supply_v / self.no_load_speed

    @property
    def max_volts(self) -> float:
        return self.supply_v * min(self.pwm_limit_lsb, PWM_FULL_LSB) / PWM_FULL_LSB

    def loop_gains(self, gains: FirmwareGains | None = None) -> LoopGains:
        return LoopGains.from_registers(gains or self.gains, self.supply_v)


def _clip(x, lo, hi):  # noqa: ANN001, ANN202 (floats or arrays)
    if isinstance(x, np.ndarray):
        return np.clip(x, lo, hi, out=x)
    return max(lo, min(hi, x))


def pwm_drive_current(volts, omega, p: MotorParams):  # noqa: ANN001, ANN201 (floats or arrays)
    """Current (A) that a voltage drives through the winding at shaft speed omega, the PWM modes' plant input.
    `volts` is clipped to the PWM limit first (in place for arrays)."""
    v = _clip(volts, -p.max_volts, p.max_volts)
    return (v - p.back_emf * omega) / p.resistance


def position_volts(err, err_int, derr, g: LoopGains):  # noqa: ANN001, ANN201
    """The position PID in Position mode: rad, rad*s, rad/s -> volts (before the PWM limit)."""
    return g.pos_p_volts * err + g.pos_i_volts * err_int + g.pos_d_volts * derr


def position_amps(err, err_int, derr, g: LoopGains):  # noqa: ANN001, ANN201
    """The position PID in Current-based Position mode: -> target current (A), before Goal_Current caps it."""
    return g.pos_p_amps * err + g.pos_i_amps * err_int + g.pos_d_amps * derr


def velocity_volts(err, err_int, g: LoopGains):  # noqa: ANN001, ANN201
    """The velocity PI: rad/s and rad -> volts (before the PWM limit)."""
    return g.vel_p_volts * err + g.vel_i_volts * err_int


def quantize(x: np.ndarray, lsb: float, out: np.ndarray) -> np.ndarray:
    """Round to the register's LSB, as the wire does, in place."""
    np.multiply(x, 1.0 / lsb, out=out)
    np.rint(out, out=out)
    out *= lsb
    return out


def voltage_limit(current: np.ndarray, speed: np.ndarray, p: MotorParams, out: np.ndarray,
                  work: np.ndarray) -> np.ndarray:
    """Clip a current target to what the supply can drive against back-EMF: I in [-Is(1+w/w0), Is(1-w/w0)]
    (the current loop's ceiling). `work` is a scratch array of the same shape (no allocation in the physics
    loop)."""
    k = p.stall_current / p.no_load_speed
    np.multiply(speed, -k, out=work)
    work += p.stall_current  # Is*(1 - w/w0)
    np.maximum(work, 0.0, out=work)
    np.minimum(current, work, out=out)
    np.multiply(speed, -k, out=work)
    work -= p.stall_current  # -Is*(1 + w/w0)
    np.minimum(work, 0.0, out=work)
    np.maximum(out, work, out=out)
    return out


def voltage_limit_scalar(current: float, speed: float, p: MotorParams) -> float:
    """voltage_limit for one motor (the emulator's plant)."""
    hi = max(0.0, p.stall_current * (1.0 - speed / p.no_load_speed))
    lo = min(0.0, -p.stall_current * (1.0 + speed / p.no_load_speed))
    return max(lo, min(hi, current))


def current_lag(target, current, dt: float, tau: float):  # noqa: ANN001, ANN201
    """One step of the current loop's first-order lag (tau 0: it arrives within the step)."""
    if tau <= 0.0:
        return target
    return current + (target - current) * (dt / (tau + dt))


__all__ = ["FIRMWARE_PERIOD_S", "FirmwareGains", "LoopGains", "MotorParams", "Sensing", "current_lag",
           "position_amps", "position_volts", "pwm_drive_current", "quantize", "velocity_volts",
           "voltage_limit", "voltage_limit_scalar"]
