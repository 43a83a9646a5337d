"""Training that scales out: `torchrun --nproc_per_node 2` (gloo on this CPU) on the tiny preset gives the
same losses, step by step, as one process with the combined batch; only rank 0 writes the checkpoint; and a
resumed two-process run continues exactly as a resumed one-process run does."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# The run: synthetic episodes (deterministic), the tiny preset at a small image size, validation only at
# the end of each leg so the legs are short. Each process uses one thread (two processes on two cores).
_SCRIPT = """
import json, sys
from pathlib import Path
import torch
torch.set_num_threads(1)
from policy_server.synthetic import make_episodes
from policy_server.train import TrainConfig, train
out, steps, batch, resume = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "resume"
eps = make_episodes(4, steps=40, image_size=(32, 56))
train(TrainConfig(data=eps, out=out, preset="tiny", steps=steps, image_size=(32, 56), progress=False,
                  val_fraction=0.25, val_every=steps, resume=resume, cache_dir=False, per_sample_noise=True,
                  overrides={"chunk_size": 10, "batch_size": batch, "frame_lag_max": 0}))
"""
BATCH = 4  # per process; the one-process run uses 2 * BATCH
FIRST, TOTAL = 3, 5  # steps of the first leg, then of the resumed run in total


def _run(script: Path, out: Path, steps: int, batch: int, resume: bool, world: int) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env.update(GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1", MASTER_ADDR="127.0.0.1")
    args = [str(out), str(steps), str(batch), "resume" if resume else "fresh"]
    if world == 1:
        cmd = [sys.executable, str(script), *args]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={world}",
               str(script), *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, f"{' '.join(cmd)} failed:\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"


def _train_losses(out: Path) -> list[float]:
    hist = json.loads((out / "train_log.json").read_text())
    return [h["loss"] for h in hist if "loss" in h]


@pytest.mark.slow
def test_torchrun_two_processes_match_one_with_the_combined_batch(tmp_path):
    script = tmp_path / "train_leg.py"
    script.write_text(_SCRIPT)
    one, two = tmp_path / "one", tmp_path / "two"
    _run(script, one, FIRST, 2 * BATCH, False, 1)
    _run(script, two, FIRST, BATCH, False, 2)
    a, b = _train_losses(one), _train_losses(two)
    assert len(a) == len(b) == FIRST
    # same samples, noise and normalization; only the float32 summation order of the all-reduce differs
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)

    # one checkpoint, written by rank 0 alone: the files of a single save, a training record that says two
    # processes, and validation entries once per validation step (not once per rank)
    from policy_server.checkpoint import load_policy

    p_two, body = load_policy(two, device="cpu")
    p_one, _ = load_policy(one, device="cpu")
    assert body["training"]["world_size"] == 2 and body["training"]["step"] == FIRST
    # the same model after the same steps, judged by what it predicts (not weight by weight: the attention
    # key bias has a zero gradient in exact arithmetic, so Adam turns its rounding noise into lr-sized steps
    # that differ between any two summation orders and change no output)
    import torch

    rng = np.random.default_rng(0)
    cfg = p_one.cfg
    state = torch.from_numpy(rng.normal(size=(2, cfg.state_dim)).astype(np.float32))
    images = torch.from_numpy(rng.integers(0, 256, (2, len(cfg.cameras), 32, 56, 3), dtype=np.uint8))
    with torch.no_grad():
        y1, y2 = p_one.predict_chunk(state, images).numpy(), p_two.predict_chunk(state, images).numpy()
    assert np.abs(y1 - y2).max() <= 1e-3 * np.abs(y1).max(), np.abs(y1 - y2).max()
    assert sorted(p.name for p in two.iterdir()) == sorted(p.name for p in one.iterdir())
    hist = json.loads((two / "train_log.json").read_text())
    assert sum(1 for h in hist if "val_loss" in h) == 1

    # resume both to TOTAL steps: the two-process run continues as the one-process run does
    shutil.copytree(two, tmp_path / "two_first_leg")
    _run(script, one, TOTAL, 2 * BATCH, True, 1)
    _run(script, two, TOTAL, BATCH, True, 2)
    a, b = _train_losses(one), _train_losses(two)
    assert len(a) == len(b) == TOTAL
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)
    assert json.loads((two / "train_log.json").read_text())[0] == hist[0]  # the first leg's history is kept
