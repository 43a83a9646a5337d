"""Fixtures for the policy tests: synthetic episodes (policy_server.synthetic: smooth reaches with a tracking
follower, gravity-like torques and images that show the target; plausible, not recorded) and one tiny
checkpoint trained once per session."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from policy_server.synthetic import make_episodes
from policy_server.train import TrainConfig, train

IMAGE = (32, 56)

# One intra-op thread: on this shared 2-core VM, two OpenMP threads spin against the other engineers' load and
# a training step gets ~10x slower (65 ms vs 650 ms measured). Single-threaded is also more reproducible.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def episodes():
    return make_episodes(3, steps=50, image_size=IMAGE)


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory, episodes) -> Path:
    """A tiny biact checkpoint (20 steps: enough to be a real trained model, not to be good)."""
    out = tmp_path_factory.mktemp("ckpt") / "tiny"
    return train(
        TrainConfig(
            data=episodes,
            out=out,
            preset="tiny",
            steps=20,
            image_size=IMAGE,
            progress=False,
            val_fraction=0.34,
            overrides={"chunk_size": 10},
        )
    )


@pytest.fixture(scope="session")
def tiny_residual_ckpt(tmp_path_factory, episodes) -> Path:
    """tiny_ckpt with chunk_residual (every chunk row a correction to the follower's state)."""
    out = tmp_path_factory.mktemp("ckpt") / "tiny_residual"
    return train(TrainConfig(data=episodes, out=out, preset="tiny", steps=5, image_size=IMAGE, progress=False,
                             val_fraction=0.34, overrides={"chunk_size": 10, "chunk_residual": True}))


@pytest.fixture(scope="session")
def lstm_cfg(episodes):
    """The recurrent lstm variant's config, sized from the synthetic episodes."""
    from policy_server.configuration_biact import BiActConfig

    return BiActConfig.from_preset("tiny", variant="lstm", image_size=IMAGE).with_robot(
        arms=episodes[0].arms, joints=episodes[0].joints, cameras=sorted(episodes[0].images))


@pytest.fixture(scope="session")
def lstm_ckpt(tmp_path_factory, episodes) -> Path:
    """A tiny recurrent lstm checkpoint (a few truncated-BPTT steps: a real trained model, not a good one)."""
    out = tmp_path_factory.mktemp("ckpt") / "lstm"
    return train(TrainConfig(data=episodes, out=out, variant="lstm", preset="tiny", steps=6, image_size=IMAGE,
                             progress=False, val_fraction=0.34, overrides={"seq_len": 16, "batch_size": 2}))
