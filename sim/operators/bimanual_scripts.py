"""The scripted person's plan for each ALPHA-alpha task: steps for both hands (sim.operators.bimanual) made
from what the person sees at the start (the task's `observe`: object positions), varied by a seed (grasp
heights, waypoints, arcs, a little of the pitch).

Home: both grip centres HOME_GRIP in front of their follower's base, the hand pitched down.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sim.kinematics.alpha import AlphaKinematics
from sim.operators.bimanual import Move, Pose, Step, grip_for_width

HOME_GRIP = (0.15, 0.0, 0.14)  # m in each follower's base frame
HOME_PITCH = 1.0
HOME_GRIPPER = 0.5  # motor rad, half open
OPEN_MARGIN = 0.007  # m of clearance per side when the fingers come down around an object


def home_q(kin: AlphaKinematics) -> np.ndarray:
    q = kin.ik(kin.to_world(np.array(HOME_GRIP)), HOME_PITCH)
    assert q is not None, "the home pose must be reachable"
    return np.r_[q, HOME_GRIPPER]


def _open(width: float) -> float:
    return width + 2 * OPEN_MARGIN


def put_cup_ball(obs: dict[str, np.ndarray], rng: np.random.Generator) -> list[Step]:
    from sim.tasks.bimanual import BALL, CUP
    from sim.tasks.put_cup_ball import CUP_HEIGHT

    u = lambda a, b: float(rng.uniform(a, b))  # noqa: E731
    cup, ball, place = obs["cup"], obs["ball"], obs["place"]
    cz = 0.034 + u(-0.003, 0.003)
    bz = ball[2] + BALL.width / 2 + u(-0.002, 0.002)
    lp, rp = 1.15 + u(-0.06, 0.06), 1.1 + u(-0.06, 0.06)
    cup_w, ball_w = _open(CUP.width) - 0.002, _open(BALL.width)
    c_grasp = Pose(np.array([cup[0], cup[1], cz]), lp)
    c_above = Pose(c_grasp.p + [0, 0, 0.07 + u(-0.01, 0.01)], lp)
    c_lift = Pose(c_grasp.p + [0, 0, 0.045 + u(-0.005, 0.01)], lp)
    c_over = Pose(np.array([place[0], place[1], c_lift.p[2]]) + np.r_[u(-0.006, 0.006, ), u(-0.006, 0.006), 0], 1.0)
    c_down = Pose(np.array([c_over.p[0], c_over.p[1], cz + 0.003]), 1.0)
    c_away = Pose(c_down.p + [-0.06, 0.12, 0.10], 1.0)
    b_grasp = Pose(np.array([ball[0], ball[1], bz]), rp)
    b_above = Pose(b_grasp.p + [0, 0, 0.06 + u(-0.01, 0.01)], rp)
    b_lift = Pose(b_grasp.p + [0, 0, 0.07 + u(-0.005, 0.01)], rp)
    b_wait = Pose(np.array([0.20, -0.10, 0.15]) + np.r_[u(-0.01, 0.01), u(-0.01, 0.01), 0], 1.0)
    over_z = CUP_HEIGHT + 0.025 + BALL.width / 2
    b_over = Pose(np.array([c_down.p[0], c_down.p[1], over_z + 0.03]), 1.0)
    b_drop = Pose(np.array([c_down.p[0], c_down.p[1], over_z - 0.012 + u(-0.003, 0.003)]), 1.0)
    b_away = Pose(b_drop.p + [-0.05, -0.10, 0.06], 1.0)
    hold = Move(grip="hold")
    return [
        Step("settle", 0.3, {"left": Move(grip="open", width=cup_w), "right": Move(grip="open", width=ball_w)}),
        Step("approach", 1.3, {"left": Move(c_above, "open", cup_w, arc=u(0, 0.03)),
                               "right": Move(b_above, "open", ball_w, arc=u(0, 0.03))}),
        Step("descend", 0.7, {"left": Move(c_grasp, "open", cup_w), "right": Move(b_grasp, "open", ball_w)}),
        Step("close", 0.0, {"left": Move(grip="close"), "right": Move(grip="close")}),
        Step("settle_grasp", 0.25, {"left": hold, "right": hold}),
        Step("lift", 0.7, {"left": Move(c_lift, "hold"), "right": Move(b_lift, "hold")}),
        Step("carry_cup", 1.4, {"left": Move(c_over, "hold", arc=u(0, 0.02)),
                                "right": Move(b_wait, "hold", arc=u(0, 0.02))}),
        Step("lower_cup", 0.6, {"left": Move(c_down, "hold"), "right": hold}),
        Step("release_cup", 0.5, {"left": Move(grip="release", width=cup_w), "right": hold}),
        Step("left_away", 0.8, {"left": Move(c_away, "release", cup_w), "right": hold}),
        Step("ball_over_cup", 1.0, {"left": Move(grip="keep"), "right": Move(b_over, "hold", arc=u(0, 0.02))}),
        Step("lower_ball", 0.5, {"right": Move(b_drop, "hold")}),
        Step("release_ball", 0.5, {"right": Move(grip="release", width=ball_w)}),
        Step("right_away", 0.7, {"right": Move(b_away, "release", ball_w)}),
    ]


SCRIPTS: dict[str, Callable[[dict[str, np.ndarray], np.random.Generator], list[Step]]] = {
    "put_cup_ball": put_cup_ball,
}

__all__ = ["HOME_GRIP", "SCRIPTS", "grip_for_width", "home_q"]
