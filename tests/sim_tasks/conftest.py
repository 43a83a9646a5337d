"""Shared scripted-teleop episodes for the sim_tasks tests: the arm driver's own sim rig and tick in-process
(biact.experiments.sim_session), real MuJoCo, the real PairController."""

from __future__ import annotations

import pytest

from biact.experiments.sim_session import SimSession, sim_rig_config
from sim.episode import EpisodeData

# one object per hardness class (two for 'very_high'), the grasps the RFOB and hardness tests look at
GRASP_OBJECTS = ("softball", "canele", "glue_jar", "foam_ball", "table_tennis_ball", "eye_cream")


def run_episode(obj: str, seed: int = 0, true_torque: bool = True,
                sensing: str = "xm430") -> tuple[EpisodeData, dict[str, bool], object]:
    """(episode data, final stages, the task) of the scripted teleop episode of obj with seed; `sensing` as
    in sim.motor_model.Sensing (the default is the realistic XM430 the experiments use)."""
    session = SimSession(sim_rig_config(pace="realtime"), object_name=obj)
    session.world.set_sensing(sensing)
    try:
        run = session.teleop_episode(f"{obj}_{seed}", seed, record=True, true_torque=true_torque)
        return run.data, run.stages, session.task
    finally:
        session.close()


@pytest.fixture(scope="session")
def grasp_episodes() -> dict[str, tuple[EpisodeData, dict[str, bool]]]:
    """The grasps on a plant the controller models exactly (quantization only): what the observer itself
    gets right, apart from what a real motor hides from it."""
    return {obj: run_episode(obj, seed=1, sensing="ideal")[:2] for obj in GRASP_OBJECTS}


@pytest.fixture(scope="session")
def grasp_episodes_xm430() -> dict[str, tuple[EpisodeData, dict[str, bool]]]:
    """The same grasps with realistic sensing: current noise and lag, plant K_t and friction off the model."""
    return {obj: run_episode(obj, seed=1, sensing="xm430")[:2] for obj in GRASP_OBJECTS}
