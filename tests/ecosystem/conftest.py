"""A real recorded sim episode for the ecosystem tests (LeRobot export, replay, viz): one scripted bilateral
teleop episode of the pick-and-place task, written by the recorder's own writer (biact.experiments.collect),
with two 64x36 cameras at 25 fps. Session-scoped: recorded once (a few seconds), read by every test."""

from __future__ import annotations

from pathlib import Path

import pytest

from biact.experiments.collect import collect


@pytest.fixture(scope="session")
def sim_episode(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ecosystem") / "episodes"
    got = collect(["foam_ball"], 1, out, image_size=(36, 64), fps=25, progress=False)
    assert len(got) == 1 and got[0].path.is_file()
    return got[0].path
