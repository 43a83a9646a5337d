"""Tasks: what a scene holds beyond the robots, how an episode starts, and how it is scored from world state.

A task is built in two steps, because MuJoCo compiles once: `task.build(scene)` adds its objects and markers
to the uncompiled `sim.robots` Scene, then, after SimWorld compiled it, `task.reset(world, seed)` sets the
random start state and `task.stages(world)` scores the episode tick by tick (latched booleans, DESIGN.md 7).

The registry maps a task name to its class so CLIs and services pick tasks by name without importing them all.
"""

from __future__ import annotations

import importlib
from typing import Any, Protocol

from common.errors import ConfigError


class Task(Protocol):
    name: str
    robot: str
    stage_names: tuple[str, ...]

    def build(self, scene: Any) -> None: ...

    def reset(self, world: Any, seed: int) -> None: ...

    def stages(self, world: Any) -> dict[str, bool]: ...


# name -> (module, class, robot)
TASKS: dict[str, tuple[str, str, str]] = {
    "pick_place": ("sim.tasks.pick_place", "PickPlaceTask", "omx"),
    "put_cup_ball": ("sim.tasks.put_cup_ball", "PutCupBallTask", "alpha"),
    "egg_handling": ("sim.tasks.egg_handling", "EggHandlingTask", "alpha"),
    "open_cap": ("sim.tasks.open_cap", "OpenCapTask", "alpha"),
}
BIMANUAL_TASKS = tuple(n for n, (_m, _c, robot) in TASKS.items() if robot == "alpha")


def make_task(name: str, **kwargs: Any) -> Task:
    """Instantiate a registered task by name; kwargs go to its constructor (e.g. object_name=...)."""
    try:
        module, cls, _ = TASKS[name]
    except KeyError:
        raise ConfigError("--task", "task", f"unknown task '{name}'", ", ".join(TASKS)) from None
    return getattr(importlib.import_module(module), cls)(**kwargs)
