"""SimBus: the MotorBus contract (common/motor_bus.py) on one arm of a MuJoCo SimWorld, quantized like
XM430-W350s.

What a caller sees is what DynamixelBus would give: positions in whole encoder counts (4096/rev), velocities
in 0.229 rpm LSBs, currents in 2.69 mA LSBs, Goal_Current clipped to Current_Limit and rounded to an LSB. The
motor applies tau = K_t * I through MuJoCo motor actuators (ctrl = output-shaft torque); armature, Coulomb
friction and viscous damping live on the MuJoCo joints. The XM430 itself is sim.motor_model, the model the
protocol emulator uses too: the current loop within what the 12 V supply can push against the back-EMF, and
in velocity, position and current-based-position modes the firmware's own loops (run here once per physics
step) turning the goal into a PWM voltage or a target current.

Sensing (sim.motor_model.Sensing) is where the plant departs from the controller's model: each motor's K_t is
drawn once around the nominal one, Present_Current carries noise, the current loop lags.

The bus never steps physics: SimWorld.step() calls `_apply()` on every bus and then advances MuJoCo.
"""

from __future__ import annotations

import numpy as np

from common import xm430
from common.motor_bus import BusFault, OperatingMode
from sim.motor_model import (
    MotorParams,
    Sensing,
    position_amps,
    position_volts,
    pwm_drive_current,
    quantize,
    velocity_volts,
    voltage_limit,
)

_SUPPORTED = {OperatingMode.CURRENT, OperatingMode.VELOCITY, OperatingMode.POSITION,
              OperatingMode.EXTENDED_POSITION, OperatingMode.CURRENT_BASED_POSITION}


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """A basic slice for evenly spaced ascending indices (so numpy returns a view), else the index array."""
    if len(idx) > 1:
        step = int(idx[1] - idx[0])
        if step > 0 and np.all(np.diff(idx) == step):
            return slice(int(idx[0]), int(idx[-1]) + 1, step)
    elif len(idx) == 1:
        return slice(int(idx[0]), int(idx[0]) + 1)
    return idx


class SimBus:
    """MotorBus for one simulated arm. Built by SimWorld.bus(arm); motor order is the arm's joint order."""

    def __init__(self, world, layout, params: MotorParams | None = None,  # noqa: ANN001 (avoid a cycle)
                 sensing: Sensing | None = None) -> None:
        import mujoco

        self._world = world
        self.layout = layout
        self.params = params or MotorParams()
        self.sensing = sensing or Sensing.ideal()
        self._gains = self.params.loop_gains()
        m = world.model
        n = len(layout.joints)
        self._n = n
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name) for name in layout.joint_names]
        self._qadr = np.array([m.jnt_qposadr[j] for j in jids])
        self._dadr = np.array([m.jnt_dofadr[j] for j in jids])
        # basic slices where the addresses are evenly spaced (they are in sim.robots): views, not copies
        self._qs = _as_slice(self._qadr)
        self._ds = _as_slice(self._dadr)
        self._act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
                              for a in layout.motor_names])
        self._as = _as_slice(self._act)
        self.scale = np.asarray(layout.scale, dtype=np.float64)
        self.set_sensing(self.sensing)
        self.pos_limits = layout.pos_limits  # [n, 2] motor space
        self.joint_names = list(layout.joints)
        self.enabled = False
        self.modes = np.full(n, int(OperatingMode.CURRENT))
        self.current_limit = np.full(n, self.params.current_limit_lsb * xm430.AMP_PER_LSB)
        self.goal_current = np.zeros(n)
        self.goal_position = np.zeros(n)
        self.goal_velocity = np.zeros(n)
        self.current = np.zeros(n)  # the current the motor actually drives now
        self._pos_int = np.zeros(n)  # firmware integrators (rad*s, rad)
        self._vel_int = np.zeros(n)
        self._sent = np.zeros(n)
        self._tmp = np.zeros(n)
        self._pos = np.zeros(n)
        self._vel = np.zeros(n)
        self._work = np.zeros(n)
        self._noise = np.zeros(n)
        self._neg_limit = -self.current_limit
        self._all_current = True
        self._voltage_mode = np.zeros(n, dtype=bool)
        self.fault: str | None = None  # set by a test to make every call raise BusFault (a dead bus)
        self.counters = {"reads": 0, "writes": 0}

    def set_sensing(self, sensing: Sensing) -> None:
        """How this bus's motors depart from the controller's model (see sim.motor_model.Sensing)."""
        self.sensing = sensing
        # the plant's torque constant per motor: this unit's, not the datasheet's (the controller has its own)
        self.k_t = self.params.k_t * sensing.draws(f"{self.layout.name}/k_t", self._n, sensing.k_t_spread)

    # -- MotorBus --------
    @property
    def qpos_adr(self) -> np.ndarray:
        """Where this arm's joints sit in the world's qpos (model order of the motors)."""
        return self._qadr

    @property
    def dof_adr(self) -> np.ndarray:
        """Where this arm's joints sit in the world's qvel."""
        return self._dadr

    @property
    def n_motors(self) -> int:
        return self._n

    def read(self, pos_out: np.ndarray, vel_out: np.ndarray, cur_out: np.ndarray) -> None:
        self._check()
        d = self._world.data
        np.multiply(d.qpos[self._qs], self.scale, out=self._tmp)
        quantize(self._tmp, xm430.RAD_PER_COUNT, pos_out)
        np.multiply(d.qvel[self._ds], self.scale, out=self._tmp)
        quantize(self._tmp, xm430.RAD_S_PER_LSB, vel_out)
        if self.sensing.current_noise_lsb > 0.0:  # drawn into a buffer: a tick allocates nothing
            self._world.rng.standard_normal(out=self._noise)
            self._noise *= self.sensing.current_noise_lsb * xm430.AMP_PER_LSB
            np.add(self.current, self._noise, out=self._tmp)
            quantize(self._tmp, xm430.AMP_PER_LSB, cur_out)
        else:
            quantize(self.current, xm430.AMP_PER_LSB, cur_out)
        self.counters["reads"] += 1

    def write_current(self, current: np.ndarray) -> np.ndarray:
        self._check()
        np.maximum(current, self._neg_limit, out=self._sent)
        np.minimum(self._sent, self.current_limit, out=self._sent)
        quantize(self._sent, xm430.AMP_PER_LSB, self._sent)
        np.copyto(self.goal_current, self._sent)
        self.counters["writes"] += 1
        return self._sent

    def write_position(self, position: np.ndarray) -> np.ndarray:
        self._check()
        np.clip(position, self.pos_limits[:, 0], self.pos_limits[:, 1], out=self._sent)
        quantize(self._sent, xm430.RAD_PER_COUNT, self._sent)
        self.goal_position[:] = self._sent
        return self._sent

    def write_velocity(self, velocity: np.ndarray) -> np.ndarray:
        self._check()
        quantize(np.asarray(velocity, dtype=np.float64), xm430.RAD_S_PER_LSB, self._sent)
        self.goal_velocity[:] = self._sent
        return self._sent

    def set_mode(self, modes: OperatingMode | list[OperatingMode]) -> None:
        self._check()
        ms = [modes] * self._n if isinstance(modes, (OperatingMode, int)) else list(modes)
        if len(ms) != self._n:
            raise ValueError(f"set_mode: {len(ms)} modes for {self._n} motors")
        for mode in ms:
            if OperatingMode(mode) not in _SUPPORTED:
                raise ValueError(f"set_mode: {OperatingMode(mode).name} is not simulated")
        was = self.enabled
        self.disable()  # the firmware only accepts Operating_Mode with torque off
        self.modes[:] = [int(mm) for mm in ms]
        self._all_current = bool(np.all(self.modes == OperatingMode.CURRENT))
        self._voltage_mode = np.isin(self.modes, _VOLTAGE_MODES)
        self._pos_int[:] = 0.0
        self._vel_int[:] = 0.0
        if was:
            self.enable()

    def enable(self) -> None:
        self._check()
        # like the firmware: goal position starts at the present position so torque-on does not jump
        d = self._world.data
        self.goal_position[:] = d.qpos[self._qadr] * self.scale
        self.goal_velocity[:] = 0.0
        self.goal_current[:] = 0.0
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False
        self.current[:] = 0.0
        self._world.data.ctrl[self._as] = 0.0

    def close(self) -> None:
        self.disable()

    # -- physics side --------
    def _check(self) -> None:
        if self.fault is not None:
            raise BusFault(f"sim bus {self.layout.name}: {self.fault}")

    def apply(self, dt: float) -> None:
        """Turn the goals into motor current and joint torque for the next physics step."""
        d = self._world.data
        ctrl = d.ctrl[self._as]  # a view where the actuators are evenly spaced
        if not self.enabled:
            ctrl[...] = 0.0
            if not isinstance(self._as, slice):
                d.ctrl[self._as] = ctrl
            return
        p = self.params
        np.multiply(d.qvel[self._ds], self.scale, out=self._vel)
        want = self._tmp
        np.copyto(want, self.goal_current)
        if not self._all_current:
            np.multiply(d.qpos[self._qs], self.scale, out=self._pos)
            self._firmware_loops(want, dt)
        # the current loop: its target within what the supply can push, reached with a lag; PWM-driven motors
        # (position, velocity modes) have no current loop: their current is the winding's (V - k_e*w)/R
        voltage_limit(want, self._vel, p, want, self._work)
        tau = self.sensing.current_tau
        if tau > 0.0:
            np.subtract(want, self.current, out=self._work)
            self._work *= dt / (tau + dt)
            if self._voltage_mode.any():
                self._work[self._voltage_mode] = (want - self.current)[self._voltage_mode]
            self.current += self._work
        else:
            np.copyto(self.current, want)
        # ctrl is output-shaft torque; the actuator gear maps it onto the joint (the gripper's rack included)
        np.multiply(self.current, self.k_t, out=ctrl)
        if not isinstance(self._as, slice):
            d.ctrl[self._as] = ctrl

    def _firmware_loops(self, want: np.ndarray, dt: float) -> None:
        """The XM430's own loops (sim.motor_model) for the motors not in current mode; `want` comes in as
        Goal_Current and leaves as each motor's current target."""
        p, g = self.params, self._gains
        modes = self.modes
        pos_mode = np.isin(modes, (OperatingMode.POSITION, OperatingMode.EXTENDED_POSITION))
        cbp = modes == OperatingMode.CURRENT_BASED_POSITION
        vel_mode = modes == OperatingMode.VELOCITY
        err = self.goal_position - self._pos
        if pos_mode.any() or cbp.any():
            self._pos_int += np.where(pos_mode | cbp, err * dt, 0.0)
        if pos_mode.any():
            volts = position_volts(err, self._pos_int, -self._vel, g)
            want[pos_mode] = pwm_drive_current(volts, self._vel, p)[pos_mode]
        if cbp.any():
            amps = position_amps(err, self._pos_int, -self._vel, g)
            lim = np.minimum(np.abs(self.goal_current), self.current_limit)
            want[cbp] = np.clip(amps, -lim, lim)[cbp]
        if vel_mode.any():
            verr = self.goal_velocity - self._vel
            self._vel_int += np.where(vel_mode, verr * dt, 0.0)
            volts = velocity_volts(verr, self._vel_int, g)
            want[vel_mode] = pwm_drive_current(volts, self._vel, p)[vel_mode]


_VOLTAGE_MODES = (OperatingMode.POSITION, OperatingMode.EXTENDED_POSITION, OperatingMode.VELOCITY)
