"""An episode's start spread (episode meta "start_jitter_m"): the unimanual experiment randomizes the object's
start more widely than the demo's default, through the arm driver's own sim backend (the path the recording
services and the in-process evaluation share), and a bad value is refused before anything moves."""

from __future__ import annotations

import numpy as np
import pytest

from biact.experiments.sim_session import SimSession, sim_rig_config
from sim.tasks.pick_place import PICK_HALF, START_JITTER, start_jitter_from


@pytest.fixture(scope="module")
def session():
    s = SimSession(sim_rig_config(pace="lockstep"), object_name="foam_ball")
    yield s
    s.close()


def _start_offsets(session: SimSession, seeds: range, meta: dict | None) -> np.ndarray:
    out = []
    for seed in seeds:
        run = session.teleop_episode(f"spread_{seed}", seed, max_s=0.01, meta=meta)
        assert run.mark("rejected") is None, run.marks
        out.append(np.asarray(session.sim.episode_setup.object_start)[:2] - session.task.pick_center)
    return np.abs(np.array(out))


def test_the_start_spread_follows_the_episode_and_falls_back_to_the_default(session) -> None:
    wide = _start_offsets(session, range(12), {"start_jitter_m": 0.03})
    assert wide.max() <= 0.03 + 1e-9 and wide.max() > START_JITTER  # 24 uniform draws: past 15 mm surely
    default = _start_offsets(session, range(12), None)  # the next episodes ask for nothing: the default again
    assert default.max() <= START_JITTER + 1e-9
    same = _start_offsets(session, range(3), {"start_jitter_m": START_JITTER})
    assert np.allclose(same, default[:3])  # the seed decides the draw, the spread scales it


@pytest.mark.parametrize("bad", [-0.001, PICK_HALF + 0.001, float("nan"), "wide", True])
def test_a_bad_start_spread_is_refused_and_moves_nothing(session, bad) -> None:
    before_tick, before_episode = session.sim.episode_start_tick, session.sim.episode
    before_laws = [p.law for p in session.driver.pairs]
    run = session.teleop_episode("bad_spread", 5, max_s=0.01, meta={"start_jitter_m": bad})
    rejected = run.mark("rejected")
    assert rejected is not None and "start_jitter_m" in rejected["reason"], run.marks
    # no reset, no new episode, no mode change: the world and the arms were not touched
    assert session.sim.episode_start_tick == before_tick and session.sim.episode == before_episode
    assert [p.law for p in session.driver.pairs] == before_laws
    with pytest.raises(ValueError, match="start_jitter_m"):
        start_jitter_from(bad)
