"""`biact train`: train Bi-ACT or a baseline on recorded episodes, and the `train(cfg)` API behind it.

    from policy_server.train import TrainConfig, train
    ckpt = train(TrainConfig(data=episodes_or_dir, out=Path("runs/ckpt"), variant="biact", preset="tiny",
                             steps=500))

Steps: load episodes (MCAP dir through policy_server.dataset, or Episode100 objects) -> split by episode ->
size the model from the data -> normalization stats from the training split -> (random backbone: calibrate the
frozen batch norm) -> AdamW loop with masked L1 + kl * KL (lr warmup and decay per the preset: lr_factor),
bf16 autocast on CUDA, DDP under torchrun -> validate (L1 per signal, z = 0 angle error), keep the best
checkpoint by validation loss, save the train state for --resume -> loss curve PNG.
Decoded episodes are cached (default_cache_dir) so a second run on the same files skips the JPEG decoding.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.entry import hw_size, standalone_main
from common.errors import BiactError
from policy_server.configuration_biact import PRESETS, BiActConfig
from policy_server.variants import VARIANTS, get_variant

log = logging.getLogger("policy_server.train")

CheckpointPath = Path  # a checkpoint folder (policy_server.checkpoint)


@dataclass
class TrainConfig:
    """What `train()` needs. `data` is a folder of episode MCAP files or a list of Episode100."""

    data: Path | Sequence[Any]
    out: Path
    variant: str = "biact"
    preset: str = "tiny"
    steps: int | None = None  # total optimizer steps; default: `epochs` epochs
    epochs: int | None = None  # default 20 when neither is given
    resume: bool = False
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    image_size: tuple[int, int] | None = None  # default: the preset's
    cameras: list[str] | None = None  # default: every camera of the episodes
    val_fraction: float = 0.2
    val_every: int | None = None  # steps between validations; default ~10 per run
    max_val_batches: int = 20
    overrides: dict[str, Any] = field(
        default_factory=dict
    )  # BiActConfig fields (batch_size, lr, chunk_size ...)
    progress: bool = True
    dabi: bool = True
    # decoded episodes (1 kHz signals + resized frames) are cached per file content and load options, so a
    # second run on the same recordings skips the JPEG decoding; None -> default_cache_dir(), False -> off
    cache_dir: Path | None | bool = None
    # the CVAE noise drawn per sample (from seed, epoch, index) rather than from the process's generator: on
    # by itself under DDP, so N processes give the losses of one; set it for that one-process reference
    per_sample_noise: bool = False


def default_cache_dir() -> Path:
    """$BIACT_CACHE_DIR, else $XDG_CACHE_HOME/biact/episodes, else ~/.cache/biact/episodes. Not next to the
    recordings: their folder may be read-only or shared, and the cache key is the file content, so one
    cache serves every copy of a recording wherever it lies."""
    if os.environ.get("BIACT_CACHE_DIR"):
        return Path(os.environ["BIACT_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "biact" / "episodes"


# --- setup helpers ---


def _seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.backends.cudnn.benchmark = False
    torch.backends.cudnn.deterministic = True


def _pick_device(name: str, local_rank: int) -> str:
    import torch

    if name == "auto":
        return f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise BiactError(f"--device {name}: CUDA is not available on this machine")
    if name == "cuda":
        return f"cuda:{local_rank}"
    return name


def _ddp_init() -> tuple[int, int, int]:
    """(rank, world_size, local_rank); initializes torch.distributed from torchrun's env vars when
    WORLD_SIZE>1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    import torch
    import torch.distributed as dist

    local = int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
    dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world, local


def _load_data(cfg: TrainConfig, image_size: tuple[int, int]) -> list[Any]:
    if isinstance(cfg.data, str | Path):
        root = Path(cfg.data)
        files = sorted(root.rglob("*.mcap")) if root.is_dir() else [root]
        if not files:
            raise BiactError(f"--data {root}: no .mcap episode files found")
        from policy_server.dataset import load_episodes

        cache: Path | None = None
        if cfg.cache_dir is not False:
            cache = Path(cfg.cache_dir) if cfg.cache_dir not in (None, True) else default_cache_dir()
            try:
                cache.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                log.warning("episode cache %s unusable (%s): decoding without a cache", cache, exc)
                cache = None
        log.info("loading %d episode files from %s (cache %s)", len(files), root, cache or "off")
        return list(
            load_episodes(files, cameras=cfg.cameras, image_size=image_size, dabi=cfg.dabi, cache_dir=cache)
        )
    return list(cfg.data)


def _split(episodes: list[Any], val_fraction: float, seed: int) -> tuple[list[Any], list[Any]]:
    try:
        from policy_server.dataset import split_by_episode
    except (
        ImportError
    ):  # the dataset package is built in parallel; same rule: all phases of a file on one side
        split_by_episode = None
    if split_by_episode is not None:
        train, val = split_by_episode(episodes, val_fraction, seed)
        return list(train), list(val)
    sources = sorted({str(getattr(e, "source", e.name)) for e in episodes})
    rng = random.Random(seed)
    rng.shuffle(sources)
    n_val = int(round(len(sources) * val_fraction)) if len(sources) > 1 else 0
    val_src = set(sources[:n_val])
    return (
        [e for e in episodes if str(getattr(e, "source", e.name)) not in val_src],
        [e for e in episodes if str(getattr(e, "source", e.name)) in val_src],
    )


def build_policy_config(cfg: TrainConfig, episodes: Sequence[Any]) -> BiActConfig:
    """The model config for these episodes: preset + overrides, sized from the data."""
    over = dict(cfg.overrides)
    if cfg.image_size is not None:
        over["image_size"] = tuple(cfg.image_size)
    base = BiActConfig.from_preset(cfg.preset, variant=cfg.variant, **over)
    first = episodes[0]
    cams = list(cfg.cameras) if cfg.cameras is not None else sorted(first.images)
    return base.with_robot(arms=list(first.arms), joints=list(first.joints), cameras=cams)


def _plot(history: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    tr = [(h["step"], h["loss"]) for h in history if "loss" in h]
    va = [(h["step"], h["val_loss"]) for h in history if "val_loss" in h]
    if tr:
        ax.plot(*zip(*tr, strict=True), label="train loss", lw=1)
    if va:
        ax.plot(*zip(*va, strict=True), "o-", label="validation loss")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("L1 + kl * KL")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def make_optimizer(policy: Any) -> Any:
    """AdamW with the backbone at lr_backbone and the rest at lr (ACT: both 1e-5 in the paper preset)."""
    import torch

    cfg = policy.cfg
    bb = policy.backbone
    bb_params = {id(p) for p in (bb.parameters() if bb is not None else [])}
    groups = [
        {"params": [p for p in policy.parameters() if id(p) not in bb_params], "lr": cfg.lr},
        {"params": [p for p in policy.parameters() if id(p) in bb_params], "lr": cfg.lr_backbone},
    ]
    groups = [g for g in groups if g["params"]]
    try:  # the fused kernel: one pass over all parameters, not a Python loop (docs/choices.md)
        return torch.optim.AdamW(groups, weight_decay=cfg.weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(groups, weight_decay=cfg.weight_decay)


def lr_factor(cfg: BiActConfig, step: int, total: int) -> float:
    """Multiplier of the configured lr for optimizer step `step` (0-based) of `total`: linear warmup from
    1/warmup to 1 over cfg.warmup_steps, then constant or a cosine down to cfg.lr_min_ratio at the last
    step. A pure function of the step, so --resume continues the same schedule without scheduler state."""
    warm = min(cfg.warmup_steps, max(total - 1, 0))
    if step < warm:
        return (step + 1) / warm
    if cfg.lr_schedule == "constant" or total - warm <= 1:
        return 1.0
    frac = min(1.0, (step - warm) / (total - warm - 1))
    return cfg.lr_min_ratio + (1.0 - cfg.lr_min_ratio) * 0.5 * (1.0 + math.cos(math.pi * frac))


# --- the loop ---


def train(cfg: TrainConfig) -> CheckpointPath:
    """Train and return the best checkpoint folder (cfg.out). See the module docstring for the steps."""
    import torch
    from torch.utils.data.distributed import DistributedSampler
    from tqdm import tqdm

    from policy_server.checkpoint import load_train_state, save_checkpoint, save_train_state
    from policy_server.samples import ChunkDataset, to_torch

    get_variant(cfg.variant)
    if cfg.preset not in PRESETS:
        raise BiactError(f"--preset {cfg.preset!r}: allowed {', '.join(PRESETS)}")
    rank, world, local = _ddp_init()
    if rank != 0:
        log.setLevel(logging.WARNING)  # one set of progress lines, from rank 0
    if world > 1:
        # 1x1 convs produce channels-last weight grads; DDP copies them into its buckets correctly and warns
        warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
    device = _pick_device(cfg.device, local)
    if device.startswith("cuda"):
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    _seed_everything(cfg.seed + rank)
    out = Path(cfg.out)
    size = tuple(cfg.image_size) if cfg.image_size else BiActConfig.from_preset(cfg.preset).image_size

    # 1. data, split by episode, model sized from it
    episodes = _load_data(cfg, size)
    if not episodes:
        raise BiactError("no episodes to train on")
    train_eps, val_eps = _split(episodes, cfg.val_fraction, cfg.seed)
    if not val_eps:
        log.warning(
            "no validation episodes (%d source file(s)): selecting the best checkpoint by training loss",
            len({str(getattr(e, "source", e.name)) for e in episodes}),
        )
    try:
        pcfg = build_policy_config(cfg, episodes)
        recurrent = get_variant(pcfg.variant).recurrent
        if recurrent:
            # whole episodes, streamed for truncated BPTT (policy_server.sequences); validation runs every
            # validation file once, through its first DABI phase only (the others are the same motion)
            from policy_server.sequences import SequenceStreams

            train_ds = SequenceStreams(train_eps, pcfg, n_streams=pcfg.batch_size, seed=cfg.seed + rank)
            src = val_eps or train_eps  # no validation split: the training files, as chunk models do
            val_one = [e for e in src if getattr(e, "phase", 0) == 0] or src
            val_ds = SequenceStreams(val_one, pcfg, n_streams=len(val_one), seed=0)
        else:
            train_ds = ChunkDataset(train_eps, pcfg, augment=True, seed=cfg.seed + rank)
            val_ds = ChunkDataset(val_eps, pcfg) if val_eps else None
    except ValueError as exc:
        raise BiactError(f"training data: {exc}") from exc
    log.info(
        "variant %s, preset %s: %d arms, %d joints, state %d -> action %d x %d, cameras %s at %dx%d",
        pcfg.variant,
        pcfg.preset,
        len(pcfg.arms),
        len(pcfg.joints),
        pcfg.state_dim,
        pcfg.chunk_size,
        pcfg.action_dim,
        pcfg.cameras,
        pcfg.image_size[1],
        pcfg.image_size[0],
    )
    if recurrent:
        log.info(
            "%d training steps in %d episodes, as %d streams of %d-step windows (truncated BPTT); "
            "%d validation episodes%s",
            sum(train_ds.lengths), len(train_eps), train_ds.n_streams, pcfg.seq_len,
            len(val_ds.lengths), "" if val_eps else " (training files: there is no validation split)",
        )
    else:
        log.info(
            "%d training samples from %d episodes, %d validation samples from %d episodes",
            len(train_ds),
            len(train_eps),
            len(val_ds) if val_ds else 0,
            len(val_eps),
        )

    # 2. policy, normalization, backbone init
    from policy_server.normalize import compute_stats

    policy = get_variant(pcfg.variant).load_class()(pcfg)
    policy.state_norm.set_stats(compute_stats(train_ds.all_states()))
    policy.action_norm.set_stats(compute_stats(train_ds.all_actions()))
    policy.to(device)
    bb = policy.backbone
    if bb is not None and not getattr(bb, "pretrained", False) and not cfg.resume:
        imgs = torch.from_numpy(train_ds.some_images(32, cfg.seed)).to(device)
        from policy_server.layers import images_to_input

        bb.calibrate(images_to_input(imgs, *(t.to(device) for t in _imagenet_consts())))
        policy.backbone_init += f"; frozen BN statistics calibrated on {len(imgs)} training samples"
    log.info("backbone: %s", policy.backbone_init)
    n_params = sum(p.numel() for p in policy.parameters())
    log.info("%.2f M trainable parameters on %s", n_params / 1e6, device)

    opt = make_optimizer(policy)
    base_lrs = [g["lr"] for g in opt.param_groups]  # before a resume loads the scheduled lr of its step

    # 3. schedule
    bs = pcfg.batch_size
    sampler = DistributedSampler(
        train_ds if not recurrent else range(1),
        num_replicas=world,
        rank=rank,
        shuffle=True,
        seed=cfg.seed,  # type: ignore[arg-type]
        drop_last=False,
    )
    per_epoch = max(1, math.ceil(len(sampler) / bs)) if not recurrent else train_ds.steps_per_epoch()
    total = cfg.steps if cfg.steps is not None else per_epoch * (cfg.epochs if cfg.epochs is not None else 20)
    val_every = cfg.val_every or max(1, total // 10)
    step, best, history = 0, math.inf, []
    if cfg.resume:
        st = load_train_state(out, policy, opt)
        step, best, history = st["step"], st["best"], st["history"]
        log.info("resumed at step %d (best validation loss %.4g)", step, best)

    model: torch.nn.Module = policy
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            policy, device_ids=[local] if device.startswith("cuda") else None
        )
    is_cuda = device.startswith("cuda")

    def evaluate() -> dict[str, float]:
        """Mean validation loss parts ("loss", "l1", "l1_pos" ...) and "pos_err": the mean absolute angle
        error (rad) of the chunks the served policy predicts (z = 0), the figure that decides a grasp."""
        ds = val_ds or train_ds
        if recurrent:
            return _evaluate_sequences(policy, ds, device, cfg.max_val_batches, is_cuda)
        policy.eval()
        parts: dict[str, list[float]] = {}
        pos_err: list[float] = []
        n_j = len(pcfg.joints)
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=is_cuda):
            for i in range(0, min(len(ds), cfg.max_val_batches * bs), bs):
                b = to_torch(ds.batch(range(i, min(i + bs, len(ds)))), device)
                for key, v in policy(b)[1].items():
                    parts.setdefault(key, []).append(v)
                if "pos" in pcfg.out_fields and hasattr(policy, "predict_chunk"):
                    j0 = pcfg.out_fields.index("pos") * n_j
                    pred = policy.predict_chunk(b["state"], b["images"]).float()[..., j0 : j0 + n_j]
                    valid = (~b["action_is_pad"]).float()
                    e = (pred - b["action"][..., j0 : j0 + n_j].float()).abs().mean(-1)
                    pos_err.append(float((e * valid).sum() / valid.sum().clamp_min(1.0)))
        policy.train()
        out = {k: float(np.mean(v)) for k, v in parts.items()}
        if pos_err:
            out["pos_err"] = float(np.mean(pos_err))
        return out

    def save_best(val: float) -> None:
        save_checkpoint(
            out,
            policy,
            training={
                "step": step,
                "val_loss": val,
                "seed": cfg.seed,
                "preset": cfg.preset,
                "world_size": world,
                "train_episodes": [e.name for e in train_eps],
                "val_episodes": [e.name for e in val_eps],
                "backbone_init": policy.backbone_init,
                "device": device,
            },
        )

    # 4. loop
    policy.train()
    # a terminal gets a live bar; a log file (biact demo, systemd) one line every 10 s, not one per step
    tty = sys.stderr.isatty()
    bar = tqdm(
        total=total,
        initial=step,
        disable=not cfg.progress or rank != 0,
        desc=f"train {pcfg.variant}",
        unit="step",
        dynamic_ncols=True,
        mininterval=0.1 if tty else 10.0,
    )
    window_t, window_n, last_loss = time.perf_counter(), 0, math.nan
    def chunk_batches():
        """(batch, samples) in sampler order, from where a resume left off."""
        s = step
        while True:
            epoch = s // per_epoch
            sampler.set_epoch(epoch)
            order = list(sampler)
            for bi in range(s % per_epoch, per_epoch):
                idx = order[bi * bs : (bi + 1) * bs]
                if not idx:
                    break
                batch = to_torch(train_ds.batch(idx), device)
                _same_for_any_world(batch, idx, cfg.seed, epoch, pcfg, world, device,
                                    cfg.per_sample_noise or world > 1)
                yield batch, len(idx)
            s = (epoch + 1) * per_epoch

    def sequence_batches():
        """Windows in stream order, each with the hidden state the window before left (zeros where a stream
        starts an episode: the model resets it). A resume starts its window from zeros."""
        epoch, first = train_ds.locate(step)
        while True:
            for w in train_ds.windows(epoch, first):
                b = to_torch(train_ds.batch(w), device)
                if policy.final_state is not None and w.index > 0:
                    b["h0"], b["c0"] = policy.final_state
                yield b, int(b["valid"].sum())
            epoch, first = epoch + 1, 0

    batches = sequence_batches() if recurrent else chunk_batches()
    while step < total:
        for batch, n_samples in batches:
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=is_cuda):
                loss, parts = model(batch)
            if world > 1:
                parts = _mean_over_ranks(parts, device)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            lr_f = lr_factor(pcfg, step, total)
            for g, base_lr in zip(opt.param_groups, base_lrs, strict=True):
                g["lr"] = base_lr * lr_f
            if pcfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), pcfg.grad_clip)
            opt.step()
            step += 1
            window_n += n_samples * world
            last_loss = parts["loss"]
            history.append({"step": step, **parts, "lr": base_lrs[0] * lr_f})
            now = time.perf_counter()
            if now - window_t > 1.0 or step == total:
                bar.set_postfix(loss=f"{last_loss:.4f}", samples_s=f"{window_n / (now - window_t):.1f}")
                window_t, window_n = now, 0
            bar.update(1)
            if step % val_every == 0 or step == total:
                if rank == 0:
                    vparts = evaluate()
                    val = vparts["loss"]
                    history.append({"step": step, **{f"val_{k}": v for k, v in vparts.items()}})
                    if val < best:
                        best = val
                        save_best(val)
                    save_train_state(
                        out,
                        policy,
                        opt,
                        {
                            "step": step,
                            "best": best,
                            "history": history,
                            "variant": cfg.variant,
                            "preset": cfg.preset,
                        },
                    )
                    per_field = ", ".join(
                        f"{k[3:]} {v:.3f}" for k, v in vparts.items() if k.startswith("l1_")
                    )
                    pos = f", angle error {vparts['pos_err']:.4f} rad" if "pos_err" in vparts else ""
                    bar.write(
                        f"step {step}: train loss {last_loss:.4f}, validation loss {val:.4f}"
                        f"{' (best)' if val == best else ''} (L1 {per_field}{pos})"
                    )
                if world > 1:
                    torch.distributed.barrier()
            if step >= total:
                break
    bar.close()
    if rank == 0:
        (out / "train_log.json").write_text(json.dumps(history))
        _plot(history, out / "loss_curve.png")
        log.info("best validation loss %.4g; checkpoint %s; loss curve %s", best, out, out / "loss_curve.png")
    if world > 1:
        torch.distributed.destroy_process_group()
    return out


def _evaluate_sequences(policy: Any, ds: Any, device: str, max_batches: int,
                        is_cuda: bool) -> dict[str, float]:
    """Validation of a recurrent policy: its validation episodes run from their first step with the hidden
    state carried through, as served, and the loss parts (and "pos_err", the mean absolute error in rad of
    the next step's leader angles) are averaged over the valid steps. A window is a tenth of an episode, so
    the cap is 10 x max_val_batches windows: validation must see whole episodes."""
    import torch

    from policy_server.samples import to_torch

    policy.eval()
    sums: dict[str, float] = {}
    n_total = 0.0
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=is_cuda):
        for i, w in enumerate(ds.windows(0)):
            if i >= 10 * max_batches:
                break
            b = to_torch(ds.batch(w), device)
            if i > 0 and policy.final_state is not None:
                b["h0"], b["c0"] = policy.final_state
            _, parts = policy(b)
            n = float(b["valid"].sum())
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v * n
            n_total += n
    policy.train()
    policy.final_state = None  # a training window must not inherit the validation streams' state
    return {k: v / max(n_total, 1.0) for k, v in sums.items()}
def _same_for_any_world(batch: dict[str, Any], idx: list[int], seed: int, epoch: int, pcfg: BiActConfig,
                        world: int, device: str, per_sample_noise: bool) -> None:
    """Make a step independent of how its samples are split over processes: with per_sample_noise (on under
    DDP) the CVAE's noise is drawn per sample (from seed, epoch and the sample's index) instead of from each
    process's generator, and under DDP the L1 mean divides by the valid steps of the whole global batch (over
    the world size), so the averaged gradient is the gradient of one process with the combined batch
    (DistributedSampler deals that batch's samples out round-robin; tests/policy/test_policy_ddp.py checks the
    losses agree)."""
    import torch

    latent = int(getattr(pcfg, "latent_dim", 0) or 0)
    if latent and per_sample_noise:
        noise = np.stack([np.random.default_rng((seed, epoch, int(i))).standard_normal(latent) for i in idx])
        batch["latent_noise"] = torch.from_numpy(noise.astype(np.float32)).to(device)
    if world > 1:
        steps = (~batch["action_is_pad"]).sum().to(torch.float64)
        torch.distributed.all_reduce(steps)
        batch["l1_steps"] = steps / world


def _mean_over_ranks(parts: dict[str, float], device: str) -> dict[str, float]:
    """The loss parts of the global batch: each rank's parts are already normalized by the global count, so
    their mean over ranks is what one process with the combined batch reports."""
    import torch

    keys = sorted(parts)
    t = torch.tensor([parts[k] for k in keys], dtype=torch.float64, device=device)
    torch.distributed.all_reduce(t)
    t /= torch.distributed.get_world_size()
    return dict(zip(keys, t.tolist(), strict=True))


def _imagenet_consts():
    import torch

    from policy_server.backbone import IMAGENET_MEAN, IMAGENET_STD

    return torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)


# --- CLI ---


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data", required=True, type=Path, help="folder of episode .mcap files (searched recursively)"
    )
    p.add_argument("--variant", default="biact", choices=list(VARIANTS), help="model variant (default biact)")
    p.add_argument(
        "--preset", default="tiny", choices=list(PRESETS), help="architecture preset (default tiny)"
    )
    p.add_argument("--out", required=True, type=Path, help="checkpoint folder to write")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--epochs", type=int, help="passes over the training split (default 20)")
    g.add_argument("--steps", type=int, help="optimizer steps in total")
    p.add_argument("--resume", action="store_true", help="continue from OUT/train_state")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default auto)")
    p.add_argument("--image-size", type=hw_size, help="HxW the network sees (default: the preset's)")
    p.add_argument("--cameras", nargs="+", help="cameras to use (default: all in the episodes)")
    p.add_argument("--batch-size", type=int, help="override the preset's batch size")
    p.add_argument("--lr", type=float, help="override the preset's learning rate (backbone too)")
    p.add_argument("--chunk-size", type=int, help="override the preset's k")
    p.add_argument("--val-fraction", type=float, default=0.2)
    p.add_argument("--no-dabi", action="store_true", help="one phase per file instead of DABI's 10")
    c = p.add_mutually_exclusive_group()
    c.add_argument(
        "--cache-dir",
        type=Path,
        help="where decoded episodes are cached (default $BIACT_CACHE_DIR or ~/.cache/biact/episodes)",
    )
    c.add_argument("--no-cache", action="store_true", help="decode every episode file again, cache nothing")
    p.add_argument(
        "--threads",
        type=int,
        help="torch CPU threads (default torch's; 1 is often faster on a busy 2-core machine)",
    )


def run(args: argparse.Namespace) -> int:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    over: dict[str, Any] = {}
    if args.batch_size:
        over["batch_size"] = args.batch_size
    if args.lr:
        over["lr"] = over["lr_backbone"] = args.lr
    if args.chunk_size:
        over["chunk_size"] = args.chunk_size
    cfg = TrainConfig(
        data=args.data,
        out=args.out,
        variant=args.variant,
        preset=args.preset,
        steps=args.steps,
        epochs=args.epochs,
        resume=args.resume,
        seed=args.seed,
        device=args.device,
        image_size=args.image_size,
        cameras=args.cameras,
        val_fraction=args.val_fraction,
        overrides=over,
        dabi=not args.no_dabi,
        cache_dir=False if args.no_cache else args.cache_dir,
    )
    try:
        train(cfg)
    except ValueError as exc:
        raise BiactError(str(exc)) from exc
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m policy_server.train ...` (and `torchrun --nproc_per_node N -m policy_server.train ...`)."""
    return standalone_main("biact train", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
