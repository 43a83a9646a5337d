"""Egg Handling on ALPHA-alpha (the paper's second bimanual task): each arm picks an egg off its stand and
sets it in its seat of the egg tray in the middle of the table. Stages, from world state, latched in order:

- #1 `pick`: both eggs held (each by its own arm's gripper), off their stands, at once;
- #2 `move`: both still held, each over its seat in the place area;
- #3 `place`: both eggs rest in their seats, touched by no gripper.

An egg breaks when the force of one finger (or the table) on it passes its limit (sim.tasks.bimanual.EGG,
watched at 1 kHz by a grasp monitor per egg); a broken egg fails the episode with the force in the reason.
An egg set down carelessly (released too high or off its seat) rolls: it ends on the table, and the
episode fails ("egg rolled off"). So does one dropped after the pick.

Start state: each stand at a seeded offset within START_JITTER of its nominal spot in front of its arm.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from sim.objects import add_object
from sim.tasks.bimanual import (
    EGG,
    FALLEN_Z,
    LIFT_MIN,
    REST_SPEED,
    SEAT_BALL_R,
    BimanualTask,
    FreeBody,
    Stages,
    add_seat,
    add_stand,
    seat_height,
)

EGG_START = {"left": (0.20, 0.20), "right": (0.20, -0.20)}
START_JITTER = 0.02  # m, uniform per axis
SEATS = {"left": (0.24, 0.06), "right": (0.24, -0.06)}  # the tray's two seats (the place area)
SEAT_RING = 0.016  # m: radius of a seat's ring of spheres
TRAY_TOP = 0.006  # m: the tray plate's top (stands have the same height)
EGG_HALF = EGG.parts[0].size[2]  # its centre above its bottom
OVER_SEAT = 0.02  # m: an egg's axis this close to its seat's counts as over it
IN_SEAT = 0.008  # and this close as in it


class EggHandlingTask(BimanualTask):
    name = "egg_handling"
    stage_names = ("pick", "move", "place")
    object_name = "eggs"
    monitored = (("egg_left", "left", EGG), ("egg_right", "right", EGG))

    def build_objects(self, spec: mujoco.MjSpec) -> None:
        ts = spec.option.timestep
        tray = spec.worldbody.add_geom(
            name="egg_tray",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[SEATS["left"][0], 0.0, TRAY_TOP / 2],
            size=[0.035, 0.11, TRAY_TOP / 2],
            rgba=[0.35, 0.6, 0.35, 1],
        )
        tray.friction = [1.0, 0.01, 0.001]
        for pair, (x, y) in SEATS.items():
            seat = spec.worldbody.add_body(name=f"seat_{pair}", pos=[x, y, 0.0])
            add_seat(seat, f"seat_{pair}", SEAT_RING, TRAY_TOP + SEAT_BALL_R, rgba=(0.3, 0.5, 0.3, 1))
        for pair, xy in EGG_START.items():
            add_stand(spec, f"stand_{pair}", xy, SEAT_RING)
            add_object(spec, EGG, (*xy, 0.02), body_name=f"egg_{pair}", timestep=ts)

    def bind(self, m: mujoco.MjModel) -> None:
        self.eggs = {p: FreeBody.bind(m, f"egg_{p}") for p in self.pairs}
        self.stands = {p: FreeBody.bind(m, f"stand_{p}") for p in self.pairs}
        self.seat_body = {p: m.body(f"seat_{p}").id for p in self.pairs}
        a, c = EGG.parts[0].size[0], EGG.parts[0].size[2]
        self.rest_z = seat_height(a, c, SEAT_RING, SEAT_BALL_R, TRAY_TOP + SEAT_BALL_R) - c  # egg bottom

    def place_objects(self, d: mujoco.MjData, rng: np.random.Generator) -> dict[str, Any]:
        out: dict[str, Any] = {}
        self.start_z = {}
        for p in self.pairs:
            xy = np.asarray(EGG_START[p]) + rng.uniform(-START_JITTER, START_JITTER, 2)
            self.stands[p].place(d, np.r_[xy, 0.0])
            self.eggs[p].place(d, np.r_[xy, self.rest_z + 0.0003], float(rng.uniform(-np.pi, np.pi)))
            self.start_z[p] = self.rest_z
            out[f"egg_{p}_x"], out[f"egg_{p}_y"] = float(xy[0]), float(xy[1])
        return out

    def observe(self, world: Any) -> dict[str, np.ndarray]:
        d = world.data
        out = {f"egg_{p}": self.eggs[p].pos(d).copy() for p in self.pairs}
        out.update({f"seat_{p}": np.r_[SEATS[p], self.rest_z] for p in self.pairs})
        return out

    def score(self, world: Any, s: Stages) -> None:
        d = world.data
        held, over, rested = {}, {}, {}
        for p in self.pairs:
            egg = self.eggs[p]
            pos = egg.com(d)
            if pos[2] < FALLEN_Z:
                s.fail(f"egg {p} fell off the table")
                return
            touch = self.touching(world, egg.body)
            held[p] = self.held_by(touch, p)
            dist = float(np.hypot(*(pos[:2] - np.asarray(SEATS[p]))))
            over[p] = dist < OVER_SEAT
            rested[p] = (
                dist < IN_SEAT
                and self.seat_body[p] in touch
                and not self.touched_by_any_gripper(touch)
                and egg.speed(d) < REST_SPEED
            )
            if s.done["pick"] and -1 in touch:
                s.fail(f"egg {p} " + ("rolled off its seat" if s.done["move"] and not held[p] else "dropped"))
                return
            if not s.done["pick"]:
                off = self.stands[p].body not in touch and pos[2] > self.start_z[p] + EGG_HALF + LIFT_MIN
                held[p] = held[p] and off
        if not s.done["pick"]:
            if all(held.values()):
                s.latch("pick")
        elif not s.done["move"]:
            if all(held.values()) and all(over.values()):
                s.latch("move")
        elif all(rested.values()):
            s.latch("place")
