"""Shared helpers for the control tests: one OpenMANIPULATOR-X pair of the arm driver's own sim rig
(services.arm_driver.rig: the same factory and tick the service runs) under its PairController, and a scripted
impedance "hand" on the leader (real MuJoCo physics throughout)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from services.arm_driver.control import load_robot_config
from services.arm_driver.rig import Rig, bare_sim_rig

HOME = np.array([0.0, -0.2, 0.3, 0.5, 0.2])
HAND_K = np.array([3.0, 4.0, 3.0, 1.5, 0.05])  # N*m/rad: a person's arm is a soft spring on the leader
HAND_D = np.array([0.1, 0.12, 0.1, 0.04, 0.002])


@pytest.fixture(scope="module")
def omx_cfg():
    return load_robot_config("omx")


class RigPair:
    """One pair of a sim rig, ticked in-process. `ctl` is the pair's live controller (the driver makes a
    fresh one after a reset or an estop), `set_mode` goes through the driver as a Command would."""

    def __init__(self, rig: Rig, arm: str) -> None:
        self.rig, self.driver = rig, rig.driver
        self.p = rig.driver.by_name[arm]

    @property
    def ctl(self) -> Any:
        return self.p.controller

    @property
    def fi_sent(self) -> np.ndarray:
        return self.p.f_sent

    def set_mode(self, mode: str) -> None:
        self.driver.set_mode(self.p, mode, reason="test")

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.rig.tick(self.rig.now_ns())
        self.rig.discard_output()


class _CtlView:
    """The pair's controller as it is now (attribute access follows a controller the driver replaced)."""

    def __init__(self, pair: RigPair) -> None:
        self._pair = pair

    def __getattr__(self, name: str) -> Any:
        return getattr(self._pair.ctl, name)


def make_rig(cfg, scene=None, pairs: tuple[str, ...] = ("arm",), robot: str = "omx") -> Rig:  # noqa: ANN001
    rig = bare_sim_rig(cfg, pairs=pairs, robot_name=robot, scene=scene)
    # the controller's own accuracy: a plant exactly as the controller models it (sim.motor_model.Sensing)
    rig.sim.world.set_sensing("ideal")
    return rig


def make_pair(cfg, scene=None, home=HOME, mode: str = "teleop"):  # noqa: ANN001, ANN201
    """(world, controller view, pair) with both arms at `home` and the pair in `mode`."""
    rig = make_rig(cfg, scene)
    world = rig.sim.world
    world.set_joint_positions("leader", home)
    world.set_joint_positions("follower", home)
    pair = RigPair(rig, "arm")
    pair.set_mode(mode)
    return world, _CtlView(pair), pair


def hand_torque(world, ctl, target: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """The operator's hand: a spring-damper pulling the leader toward `target` (motor space)."""
    q = world.joint_positions("leader")
    return HAND_K * (target - q) - HAND_D * ctl.leader.vel


class _Rig:
    HOME = HOME
    make_pair = staticmethod(make_pair)
    make_rig = staticmethod(make_rig)
    RigPair = RigPair
    hand_torque = staticmethod(hand_torque)


@pytest.fixture
def rig() -> type[_Rig]:
    """The helpers above, as a fixture (pytest's importlib mode cannot import conftest as a module)."""
    return _Rig
