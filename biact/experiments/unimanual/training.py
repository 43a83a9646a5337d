"""Stage 2: train every variant on the recorded demonstrations, with `train_seeds` training seeds each.

Each (variant, seed) is one `biact train` run (policy_server.train.train) on DIR/demos, written to
DIR/checkpoints/<variant>/seed<k>: the best checkpoint by validation loss (its validation split is episodes
of the demonstrations, never an evaluation seed), the train state, the loss curve. Runs go to `workers`
processes side by side, one torch thread each. Resume: a run with a DONE.json is finished; one with a train
state continues from its last saved step (`biact train --resume`); the others start.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from biact.experiments.unimanual.protocol import write_json

log = logging.getLogger("biact.unimanual")

DONE = "DONE.json"


class TrainingPlan(Protocol):
    """What training reads of a preset (biact.experiments.unimanual.presets.Preset, and the bimanual
    experiment's biact.experiments.bimanual.presets.BimanualPreset)."""

    model_preset: str
    image_size: tuple[int, int]
    steps: dict[str, int]
    train_seeds: int
    overrides: dict[str, dict[str, object]]
    device: str


@dataclass(frozen=True)
class TrainJob:
    variant: str
    seed: int
    out: Path
    data: Path
    preset: str
    steps: int
    image_size: tuple[int, int]
    overrides: dict[str, Any]
    device: str

    @property
    def label(self) -> str:
        return f"{self.variant} seed {self.seed}"


def checkpoint_dir(out: Path, variant: str, seed: int) -> Path:
    return out / "checkpoints" / variant / f"seed{seed}"


def jobs(out: Path, preset: TrainingPlan, variants: tuple[str, ...],
         seeds: Sequence[int] | None = None) -> list[TrainJob]:
    """Every (variant, training seed) run on out/demos; `seeds` (default 0..train_seeds-1) picks some."""
    chosen = range(preset.train_seeds) if seeds is None else seeds
    return [TrainJob(v, s, checkpoint_dir(out, v, s), out / "demos", preset.model_preset, preset.steps[v],
                     preset.image_size, dict(preset.overrides.get(v, {})), preset.device)
            for s in chosen for v in variants]


def is_done(job: TrainJob) -> bool:
    return (job.out / DONE).is_file() and (job.out / "config.json").is_file()


def _step_of(job: TrainJob) -> int:
    try:
        return int(json.loads((job.out / "train_state" / "state.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        return 0


def _run_job(job: TrainJob) -> dict[str, Any]:
    """In a worker process: one training run, resumed where its train state left off."""
    import torch

    from policy_server.train import TrainConfig, train

    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)
    t = time.perf_counter()
    resume = (job.out / "train_state" / "state.json").is_file()
    train(TrainConfig(data=job.data, out=job.out, variant=job.variant, preset=job.preset, steps=job.steps,
                      seed=job.seed, device=job.device, image_size=job.image_size, overrides=job.overrides,
                      resume=resume, progress=False))
    hist = json.loads((job.out / "train_log.json").read_text())
    best = min((h["val_loss"] for h in hist if "val_loss" in h), default=float("nan"))
    info = {"variant": job.variant, "seed": job.seed, "steps": job.steps, "wall_s": time.perf_counter() - t,
            "resumed": resume, "best_val_loss": best}
    write_json(job.out / DONE, info)
    return info


def train_all(out: Path, preset: TrainingPlan, variants: tuple[str, ...], *, workers: int,
              say: Any = print, seeds: Sequence[int] | None = None, desc: str = "train") -> list[TrainJob]:
    """Run every missing training job (of `seeds`, default all); returns all those jobs (finished)."""
    from tqdm import tqdm

    every = jobs(out, preset, variants, seeds)
    todo = [j for j in every if not is_done(j)]
    if not todo:
        say(f"training: {len(every)} checkpoints present, nothing to do")
        return every
    _warm_cache(out / "demos", preset)
    total = sum(j.steps for j in todo)
    say(f"training: {len(todo)} runs ({', '.join(j.label for j in todo)}) on {workers} worker(s); "
        f"per-run logs and loss curves in {out / 'checkpoints'}")
    bar = tqdm(total=total, unit="step", desc=desc, dynamic_ncols=True)
    t0 = time.monotonic()
    env_threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # workers inherit it: no OpenMP threads spinning against each other
    import multiprocessing as mp

    try:
        if workers <= 1:  # in this process, one after another (no process start-up: the CI smoke run)
            for j in todo:
                before = _step_of(j)
                _report(bar, j, _run_job(j), j.steps - before, say)
        else:
            _in_workers(todo, workers, bar, mp.get_context("spawn"), say)
    finally:
        bar.close()
        if env_threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = env_threads
    say(f"training done in {(time.monotonic() - t0) / 60:.1f} min")
    return every


def _report(bar: Any, job: TrainJob, info: dict[str, Any], steps: int, say: Any) -> None:
    bar.update(max(0, steps))
    line = (f"  {job.label}: done in {info['wall_s'] / 60:.1f} min, best validation loss "
            f"{info['best_val_loss']:.4f}")
    bar.write(line)
    if hasattr(say, "quiet"):
        say.quiet(line)


def _in_workers(todo: list[TrainJob], workers: int, bar: Any, ctx: Any, say: Any) -> None:
    """The jobs on `workers` processes; the bar follows each job's saved train state."""
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        running: dict[Future, TrainJob] = {}
        queue = list(todo)
        progress = {j.label: _step_of(j) for j in todo}
        bar.update(sum(progress.values()))
        while queue or running:
            while queue and len(running) < workers:
                j = queue.pop(0)
                running[pool.submit(_run_job, j)] = j
            finished, _ = wait(list(running), timeout=10.0, return_when=FIRST_COMPLETED)
            for j in running.values():  # the train state is saved at every validation
                s = _step_of(j)
                bar.update(max(0, s - progress[j.label]))
                progress[j.label] = max(progress[j.label], s)
            for f in finished:
                j = running.pop(f)
                _report(bar, j, f.result(), j.steps - progress[j.label], say)  # a failed run raises here
                progress[j.label] = j.steps


def _warm_cache(data: Path, preset: TrainingPlan) -> None:
    """Decode the demonstrations once into the episode cache before the workers start, so they do not both
    decode every JPEG at the same time."""
    from policy_server.dataset import load_episodes
    from policy_server.train import default_cache_dir

    files = sorted(data.rglob("*.mcap"))
    cache = default_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    list(load_episodes(files, image_size=preset.image_size, cache_dir=cache))
