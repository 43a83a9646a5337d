"""Fixtures for the evaluation tests: one real scripted teleop episode written to MCAP by the recorder
(biact.experiments.collect), read back by the dataset, and two tiny checkpoints trained on it (Bi-ACT and the
position-only variant). Trained for a handful of steps: real checkpoints of the real pipeline, not good
policies; the tests check the execution path and the scoring, never a success rate."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from biact.experiments.collect import collect
from policy_server.dataset import load_episodes
from policy_server.train import TrainConfig, train

RECORD = (36, 64)  # recorded frames (H, W): the 640x360 aspect, small
IMAGE = (32, 56)  # what the tiny networks see
ARM = "main"

# One intra-op thread: on the shared 2-core VM two OpenMP threads spin against everybody else's load.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def teleop_files(tmp_path_factory) -> list:
    out = tmp_path_factory.mktemp("eval_data") / "episodes"
    got = collect(["foam_ball"], 1, out, arm=ARM, image_size=RECORD, fps=25, progress=False)
    assert len(got) == 1 and got[0].path.is_file()
    return got


@pytest.fixture(scope="session")
def teleop_episodes(teleop_files) -> list:
    return load_episodes([c.path for c in teleop_files], image_size=IMAGE)


def _train(episodes, out: Path, variant: str) -> Path:
    return train(TrainConfig(data=episodes, out=out, variant=variant, preset="tiny", steps=3,
                             image_size=IMAGE, progress=False, val_fraction=0.0,
                             overrides={"chunk_size": 10}))


@pytest.fixture(scope="session")
def ckpt_biact(tmp_path_factory, teleop_episodes) -> Path:
    return _train(teleop_episodes, tmp_path_factory.mktemp("ckpt") / "biact", "biact")


@pytest.fixture(scope="session")
def ckpt_noforce(tmp_path_factory, teleop_episodes) -> Path:
    return _train(teleop_episodes, tmp_path_factory.mktemp("ckpt") / "noforce", "biact-noforce")


@pytest.fixture(scope="session")
def ckpt_lstm(tmp_path_factory, teleop_episodes) -> Path:
    """The recurrent lstm baseline, trained for a few truncated-BPTT windows on the recorded episode."""
    out = tmp_path_factory.mktemp("ckpt") / "lstm"
    return train(TrainConfig(data=teleop_episodes, out=out, variant="lstm", preset="tiny", steps=3,
                             image_size=IMAGE, progress=False, val_fraction=0.0,
                             overrides={"batch_size": 2, "seq_len": 32}))
