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
    c_over = Pose(
        np.array([place[0], place[1], c_lift.p[2]])
        + np.r_[
            u(
                -0.006,
                0.006,
            ),
            u(-0.006, 0.006),
            0,
        ],
        1.0,
    )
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
        Step(
            "settle", 0.3, {"left": Move(grip="open", width=cup_w), "right": Move(grip="open", width=ball_w)}
        ),
        Step(
            "approach",
            1.3,
            {
                "left": Move(c_above, "open", cup_w, arc=u(0, 0.03)),
                "right": Move(b_above, "open", ball_w, arc=u(0, 0.03)),
            },
        ),
        Step("descend", 0.7, {"left": Move(c_grasp, "open", cup_w), "right": Move(b_grasp, "open", ball_w)}),
        Step("close", 0.0, {"left": Move(grip="close"), "right": Move(grip="close")}),
        Step("settle_grasp", 0.25, {"left": hold, "right": hold}),
        Step("lift", 0.7, {"left": Move(c_lift, "hold"), "right": Move(b_lift, "hold")}),
        Step(
            "carry_cup",
            1.4,
            {"left": Move(c_over, "hold", arc=u(0, 0.02)), "right": Move(b_wait, "hold", arc=u(0, 0.02))},
        ),
        Step("lower_cup", 0.6, {"left": Move(c_down, "hold"), "right": hold}),
        Step("release_cup", 0.5, {"left": Move(grip="release", width=cup_w), "right": hold}),
        Step("left_away", 0.8, {"left": Move(c_away, "release", cup_w), "right": hold}),
        Step(
            "ball_over_cup", 1.0, {"left": Move(grip="keep"), "right": Move(b_over, "hold", arc=u(0, 0.02))}
        ),
        Step("lower_ball", 0.5, {"right": Move(b_drop, "hold")}),
        Step("release_ball", 0.5, {"right": Move(grip="release", width=ball_w)}),
        Step("right_away", 0.7, {"right": Move(b_away, "release", ball_w)}),
    ]


EGG_GRASP_THRESHOLD = 0.12  # N*m felt: the egg is in hand
EGG_GRASP_ABOVE = 0.004  # m above the egg's centre
# m between the egg's bottom and its seat when the hand lets go: lower, and the follower (a few mm below its
# leader under the egg's weight) wedges the egg between the fingers' V-grooves against the seat, a force spike
# near the break limit; a centimetre's drop into a seat is what a careful person does with an egg cup
EGG_RELEASE_CLEARANCE = 0.010
EGG_CLOSE_SPEED = 0.5  # of the usual closing speed
EGG_HOLD_LIMIT = 0.45  # N*m: the most the hand lets itself squeeze an egg (well under its break limit)


def egg_handling(obs: dict[str, np.ndarray], rng: np.random.Generator) -> list[Step]:
    from sim.tasks.bimanual import EGG

    u = lambda a, b: float(rng.uniform(a, b))  # noqa: E731
    half = EGG.parts[0].size[2]
    w = _open(EGG.width)
    grasp, above, lift, over, down, away = {}, {}, {}, {}, {}, {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        egg, seat = obs[f"egg_{side}"], obs[f"seat_{side}"]
        pitch = 1.15 + u(-0.06, 0.06)
        # a little above its middle: an egg held below its centre of mass tips over between the fingers
        z = egg[2] + half + EGG_GRASP_ABOVE + u(-0.002, 0.002)
        grasp[side] = Pose(np.array([egg[0], egg[1], z]), pitch)
        above[side] = Pose(grasp[side].p + [0, 0, 0.06 + u(-0.01, 0.01)], pitch)
        lift[side] = Pose(grasp[side].p + [0, 0, 0.05 + u(-0.005, 0.01)], pitch)
        sz = seat[2] + half
        over[side] = Pose(
            np.array([seat[0] + u(-0.004, 0.004), seat[1] + u(-0.004, 0.004), lift[side].p[2]]), 1.1
        )
        down[side] = Pose(
            np.array(
                [over[side].p[0], over[side].p[1], sz + EGG_GRASP_ABOVE + EGG_RELEASE_CLEARANCE + u(0, 0.002)]
            ),
            1.1,
        )
        away[side] = Pose(down[side].p + [-0.05, sign * 0.06, 0.07], 1.1)
    hold = Move(grip="hold", limit=EGG_HOLD_LIMIT)

    def both(**kw) -> dict[str, Move]:  # noqa: ANN003
        return {
            side: Move(**{k: (v[side] if isinstance(v, dict) else v) for k, v in kw.items()})
            for side in ("left", "right")
        }

    return [
        Step("settle", 0.3, both(grip="open", width=w)),
        Step("approach", 1.3, both(to=above, grip="open", width=w, arc=u(0, 0.03))),
        Step("descend", 0.7, both(to=grasp, grip="open", width=w)),
        Step("close", 0.0, both(grip="close", threshold=EGG_GRASP_THRESHOLD, speed=EGG_CLOSE_SPEED)),
        Step("settle_grasp", 0.25, {"left": hold, "right": hold}),
        Step("lift", 0.7, both(to=lift, grip="hold", limit=EGG_HOLD_LIMIT)),
        Step("carry", 1.4, both(to=over, grip="hold", limit=EGG_HOLD_LIMIT, arc=u(0, 0.02))),
        Step("lower", 0.7, both(to=down, grip="hold", limit=EGG_HOLD_LIMIT)),
        Step("release", 0.5, both(grip="release", width=w)),
        Step("away", 0.8, both(to=away, grip="release", width=w)),
    ]


HANDOVER = (0.16, -0.075)  # m, world: where the bottle changes hands and its cap is turned
HANDOVER_BOTTOM = 0.02  # m: the bottle's bottom above the table there
BOTTLE_GRASP_RIGHT = 0.058  # m above the bottle's bottom: the right hand takes it high
BOTTLE_GRASP_LEFT = 0.022  # the left hand low, below the right's fingers
BOTTLE_THRESHOLD = 0.12  # N*m felt: the right hand has the bottle
HOLD_THRESHOLD = 0.25  # N*m: the left hand grips firmly, against the cap's reaction torque
CAP_THRESHOLD = 0.22  # N*m: the right hand's grip on the cap
CAP_GRIP = 0.0935  # m above the bottle's bottom: the middle of the cap, the fingertips clear of the neck
ROLL_FROM, ROLL_TO = 1.3, -1.3  # wrist roll of one stroke: j6 down turns the cap counter-clockwise (off)
STROKES = 3  # two would do; the third makes up for a stroke whose grip slipped


def open_cap(obs: dict[str, np.ndarray], rng: np.random.Generator) -> list[Step]:
    from sim.tasks.bimanual import BOTTLE, CAP
    from sim.tasks.open_cap import NECK_TOP

    u = lambda a, b: float(rng.uniform(a, b))  # noqa: E731
    bottle = obs["bottle"]
    bw, cw = _open(BOTTLE.width), _open(CAP.width)
    rp = 1.1 + u(-0.05, 0.05)
    hx, hy = HANDOVER[0] + u(-0.008, 0.008), HANDOVER[1] + u(-0.008, 0.008)
    zb = HANDOVER_BOTTOM + u(-0.003, 0.003)
    r_grasp = Pose(np.array([bottle[0], bottle[1], bottle[2] + BOTTLE_GRASP_RIGHT + u(-0.003, 0.003)]), rp)
    r_above = Pose(r_grasp.p + [0, 0, 0.05 + u(-0.01, 0.01)], rp)
    r_lift = Pose(r_grasp.p + [0, 0, 0.05 + u(0, 0.01)], rp)
    r_hand = Pose(np.array([hx, hy, zb + r_grasp.p[2] - bottle[2]]), rp)
    r_out = Pose(np.array([hx - 0.02, hy - 0.07, zb + 0.13]), 1.3)
    cz = zb + CAP_GRIP
    r_over_cap = Pose(np.array([hx, hy, cz + 0.035]), np.pi / 2, ROLL_FROM)

    def cap_poses(o: dict[str, np.ndarray]) -> dict[str, Pose]:
        """Where the cap is now (the bottle sits in the left hand where the handover left it)."""
        c = o["cap"] + [0.0, 0.0, CAP_GRIP - NECK_TOP]
        return {
            "cap": Pose(c.copy(), np.pi / 2, ROLL_FROM),
            "turned": Pose(c.copy(), np.pi / 2, ROLL_TO),
            "lifted": Pose(c + [0, 0, 0.02], np.pi / 2, ROLL_TO),
            "back": Pose(c + [0, 0, 0.02], np.pi / 2, ROLL_FROM),
        }

    r_done = Pose(np.array([hx - 0.03, hy - 0.08, cz + 0.06]), 1.2)
    lp = 0.7 + u(-0.05, 0.05)
    l_grasp = Pose(np.array([hx, hy, zb + BOTTLE_GRASP_LEFT + u(-0.002, 0.002)]), lp)
    to_left = np.array([0.0, 0.2, 0.0]) - l_grasp.p
    to_left[2] = 0.0
    to_left /= np.linalg.norm(to_left)
    l_ready = Pose(l_grasp.p + 0.07 * to_left + [0, 0, 0.01], lp)
    l_wait = Pose(np.array([0.13, 0.15, 0.12]) + np.r_[u(-0.01, 0.01), u(-0.01, 0.01), 0], 1.0)
    hold_r, hold_l = Move(grip="hold"), Move(grip="hold")
    steps = [
        Step("settle", 0.3, {"left": Move(grip="open", width=bw), "right": Move(grip="open", width=bw)}),
        Step(
            "approach",
            1.3,
            {"left": Move(l_wait, "open", bw), "right": Move(r_above, "open", bw, arc=u(0, 0.03))},
        ),
        Step("descend", 0.7, {"right": Move(r_grasp, "open", bw)}),
        Step("grasp", 0.0, {"right": Move(grip="close", threshold=BOTTLE_THRESHOLD)}),
        Step("settle_grasp", 0.25, {"right": hold_r}),
        Step("lift", 0.7, {"right": Move(r_lift, "hold")}),
        Step(
            "to_handover",
            1.3,
            {
                "left": Move(l_ready, "open", bw, arc=u(0, 0.02)),
                "right": Move(r_hand, "hold", arc=u(0, 0.02)),
            },
        ),
        Step("left_in", 0.8, {"left": Move(l_grasp, "open", bw), "right": hold_r}),
        Step("left_grasp", 0.0, {"left": Move(grip="close", threshold=HOLD_THRESHOLD), "right": hold_r}),
        Step("settle_handover", 0.3, {"left": hold_l, "right": hold_r}),
        Step("right_release", 0.5, {"left": hold_l, "right": Move(grip="release", width=bw)}),
        Step("right_out", 0.7, {"left": hold_l, "right": Move(r_out, "release", cw)}),
        Step("over_cap", 1.0, {"left": hold_l, "right": Move(r_over_cap, "open", cw)}),
    ]
    for k in range(STROKES):
        # each stroke looks at the cap first: its moves are made from where the cap is at that moment
        steps += [
            Step(
                f"down_{k}",
                0.6,
                {"left": hold_l},
                look=lambda o: {"right": Move(cap_poses(o)["cap"], "open", cw)},
            ),
            Step(
                f"grip_cap_{k}", 0.0, {"left": hold_l, "right": Move(grip="close", threshold=CAP_THRESHOLD)}
            ),
            Step(f"settle_cap_{k}", 0.2, {"left": hold_l, "right": hold_r}),
            Step(
                f"turn_{k}",
                1.6,
                {"left": hold_l},
                look=lambda o: {"right": Move(cap_poses(o)["turned"], "hold")},
            ),
            Step(f"let_go_{k}", 0.4, {"left": hold_l, "right": Move(grip="release", width=cw)}),
            Step(
                f"up_{k}",
                0.4,
                {"left": hold_l},
                look=lambda o: {"right": Move(cap_poses(o)["lifted"], "open", cw)},
            ),
        ]
        if k + 1 < STROKES:
            steps.append(
                Step(
                    f"back_{k}",
                    0.8,
                    {"left": hold_l},
                    look=lambda o: {"right": Move(cap_poses(o)["back"], "open", cw)},
                )
            )
    steps.append(Step("right_done", 0.8, {"left": hold_l, "right": Move(r_done, "open", cw)}))
    return steps


SCRIPTS: dict[str, Callable[[dict[str, np.ndarray], np.random.Generator], list[Step]]] = {
    "put_cup_ball": put_cup_ball,
    "egg_handling": egg_handling,
    "open_cap": open_cap,
}

__all__ = ["HOME_GRIP", "SCRIPTS", "grip_for_width", "home_q"]
