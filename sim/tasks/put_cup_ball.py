"""Put-Cup-Ball on ALPHA-alpha (the paper's first bimanual task): the left arm carries a cup from its left to
the middle of the table, the right arm picks a ball off a stand and puts it in the cup. Stages, from world
state, latched in order:

- #1 `pick`: the left gripper holds the cup and the right gripper the ball, both off their supports, at once;
- #2 `place_move`: the cup stands upright in the place area, let go, while the right gripper holds the ball
  over its mouth;
- #3 `ball_in_cup`: the ball rests in the cup, touched by no gripper, the cup still upright in the area.

Failures end the episode: the ball dropped (it touches the table, or anything but the cup, the stand or the
right gripper after the pick), the cup knocked over, the cup set down outside the place area, anything off
the table.

Start state: cup and ball stand each at a seeded offset within START_JITTER of their nominal spot (in front of
their arm), the cup at a random yaw.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from sim.objects import add_object
from sim.tasks.bimanual import (
    BALL,
    CUP,
    FALLEN_Z,
    LIFT_MIN,
    REST_SPEED,
    BimanualTask,
    FreeBody,
    Stages,
    add_stand,
)

CUP_START = (0.21, 0.20)
BALL_START = (0.21, -0.20)
START_JITTER = 0.02  # m, uniform per axis
PLACE_CENTER = (0.22, 0.0)  # the cup's place area: a disc marked on the table
PLACE_RADIUS = 0.04
BALL_STAND_RING = 0.011  # m: seat radius under the ball
CUP_INNER = 0.018  # m from the cup's axis to the inside of its wall
CUP_HEIGHT = 0.064
UPRIGHT = 0.35  # rad of tilt a standing cup may have
TIPPED = 0.9  # rad: the cup has fallen over


class PutCupBallTask(BimanualTask):
    name = "put_cup_ball"
    stage_names = ("pick", "place_move", "ball_in_cup")
    object_name = "cup_ball"
    monitored = (("cup", "left", CUP), ("ball", "right", BALL))

    def build_objects(self, spec: mujoco.MjSpec) -> None:
        ts = spec.option.timestep
        add_object(spec, CUP, (*CUP_START, 0.0), body_name="cup", timestep=ts)
        add_stand(spec, "ball_stand", BALL_START, BALL_STAND_RING)
        add_object(spec, BALL, (*BALL_START, 0.01), body_name="ball", timestep=ts)
        spec.worldbody.add_geom(
            name="place_area",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            pos=[*PLACE_CENTER, 0.0004],
            size=[PLACE_RADIUS, 0.0004, 0],
            rgba=[0.2, 0.8, 0.3, 0.6],
            contype=0,
            conaffinity=0,
            group=2,
        )

    def bind(self, m: mujoco.MjModel) -> None:
        self.cup, self.ball, self.stand = (FreeBody.bind(m, n) for n in ("cup", "ball", "ball_stand"))
        # the ball's resting height on its stand's seat (sim.tasks.bimanual.seat_height)
        from sim.tasks.bimanual import SEAT_BALL_R, seat_height

        r = BALL.width / 2
        self._ball_z = seat_height(r, r, BALL_STAND_RING, SEAT_BALL_R, 0.006 + SEAT_BALL_R) - r

    def place_objects(self, d: mujoco.MjData, rng: np.random.Generator) -> dict[str, Any]:
        cup_xy = np.asarray(CUP_START) + rng.uniform(-START_JITTER, START_JITTER, 2)
        ball_xy = np.asarray(BALL_START) + rng.uniform(-START_JITTER, START_JITTER, 2)
        yaw = float(rng.uniform(-np.pi, np.pi))
        self.cup.place(d, np.r_[cup_xy, 0.0005], yaw)
        self.stand.place(d, np.r_[ball_xy, 0.0])
        self.ball.place(d, np.r_[ball_xy, self._ball_z + 0.0005])
        self.cup_start_z, self.ball_start_z = 0.0005, self._ball_z
        return {
            "cup_x": float(cup_xy[0]),
            "cup_y": float(cup_xy[1]),
            "cup_yaw": yaw,
            "ball_x": float(ball_xy[0]),
            "ball_y": float(ball_xy[1]),
        }

    # -- what the operator looks at ----------------------------------------------------------------------
    def observe(self, world: Any) -> dict[str, np.ndarray]:
        d = world.data
        return {
            "cup": self.cup.pos(d).copy(),
            "ball": self.ball.pos(d).copy(),
            "place": np.r_[PLACE_CENTER, 0.0],
        }

    # -- scoring ---------------------------------------------------------------------------------------------
    def score(self, world: Any, s: Stages) -> None:
        d = world.data
        cup_p, ball_p = self.cup.pos(d), self.ball.com(d) - [0.0, 0.0, BALL.width / 2]  # the ball's bottom
        if min(cup_p[2], ball_p[2]) < FALLEN_Z:
            s.fail("fell off the table")
            return
        tc, tb = self.touching(world, self.cup.body), self.touching(world, self.ball.body)
        cup_held, ball_held = self.held_by(tc, "left"), self.held_by(tb, "right")
        tilt = self.cup.tilt(d)
        if tilt > TIPPED:
            s.fail(f"cup knocked over (tilted {np.degrees(tilt):.0f} deg)")
            return
        in_area = float(np.hypot(*(cup_p[:2] - np.asarray(PLACE_CENTER)))) < PLACE_RADIUS
        cup_on_table = -1 in tc
        ball_over = float(np.hypot(*(ball_p[:2] - cup_p[:2])))
        if not s.done["pick"]:
            if (
                cup_held
                and ball_held
                and not cup_on_table
                and cup_p[2] > self.cup_start_z + LIFT_MIN
                and self.stand.body not in tb
                and ball_p[2] > self.ball_start_z + LIFT_MIN
            ):
                s.latch("pick")
            return
        if -1 in tb or (self.stand.body in tb and not ball_held):  # on the table, or back on its stand
            s.fail("dropped the ball")
            return
        if cup_on_table and not cup_held and not in_area:
            s.fail("cup set down outside the place area")
            return
        if not s.done["place_move"]:
            cup_placed = (
                cup_on_table
                and not cup_held
                and in_area
                and tilt < UPRIGHT
                and not (self.touched_by_any_gripper(tc))
            )
            if cup_placed and ball_held and ball_over < CUP_INNER and ball_p[2] > cup_p[2] + CUP_HEIGHT:
                s.latch("place_move")
            return
        ball_in = ball_over < CUP_INNER and self.cup.body in tb and ball_p[2] > cup_p[2]
        if (
            ball_in
            and not self.touched_by_any_gripper(tb)
            and self.ball.speed(d) < REST_SPEED
            and in_area
            and tilt < UPRIGHT
            and not cup_held
        ):
            s.latch("ball_in_cup")

    def extra_physics(self) -> dict[str, float | str]:
        return {}
