"""Open-loop regression check of a checkpoint on a recorded episode (`biact replay EPISODE --policy CKPT`).

The recorded follower state and images go into the policy in-process (no Zenoh), every `stride` samples of
the 100 Hz episode, as the server would see them; each chunk's k leader rows are compared with what the
leader actually did over the next k samples (row i of a chunk is for the sample after the observation plus
i). The figures say how far a new checkpoint's predictions are from the demonstration on the same inputs:

* RMSE and MAE per predicted field (pos rad, vel rad/s, tau N·m), over every step and joint;
* RMSE per joint, and per step of the chunk (error grows with the horizon);
* a PNG of each joint's recorded leader angle with every predicted chunk drawn over it.

Open loop means the robot never acts on the predictions, so this is a regression check between checkpoints
on the same data, not a success rate (`biact eval` runs closed loop in sim).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from policy_server.dataset import Episode100, load_episodes

log = logging.getLogger("biact.open_loop")
FIELDS = ("pos", "vel", "tau")


@dataclass
class OpenLoopResult:
    episode: str
    model: str
    fields: list[str]  # the fields the policy predicts (the others are not scored)
    joints: list[str]
    k: int
    stride: int
    chunks: int
    rmse: dict[str, float]  # field -> over all steps and joints
    mae: dict[str, float]
    rmse_joint: dict[str, dict[str, float]]  # field -> joint -> RMSE
    rmse_step: dict[str, list[float]]  # field -> RMSE at chunk step i (NaN where no step i was scored)
    infer_ms_median: float

    def table(self) -> str:
        lines = [f"{self.episode}: {self.chunks} chunks of k={self.k} every {self.stride} samples, "
                 f"model {self.model}, forward {self.infer_ms_median:.1f} ms median"]
        w = max(len(j) for j in self.joints)
        head = f"{'field':<6} {'RMSE':>9} {'MAE':>9}  " + " ".join(f"{j:>{max(w, 9)}}" for j in self.joints)
        lines += ["RMSE per joint, leader prediction vs recorded leader:", head, "-" * len(head)]
        for f in self.fields:
            per = " ".join(f"{self.rmse_joint[f][j]:>{max(w, 9)}.4f}" for j in self.joints)
            lines.append(f"{f:<6} {self.rmse[f]:>9.4f} {self.mae[f]:>9.4f}  {per}")
        steps = sorted({0, self.k // 4, self.k // 2, self.k - 1})
        lines.append("RMSE by chunk step: " + ", ".join(
            f"step {s}: " + "/".join(f"{self.rmse_step[f][s]:.4f}" for f in self.fields) for s in steps
        ) + f" ({'/'.join(self.fields)})")
        return "\n".join(lines)


Predict = Callable[[int], np.ndarray]  # sample index -> [k, 3, J] leader rows for samples i+1 .. i+k


def score(ep: Episode100, predict: Predict, *, k: int, fields: Sequence[str], stride: int,
          model: str = "", plot: Path | None = None) -> OpenLoopResult:
    """Feed every `stride`-th sample to `predict` and score its chunks against the recorded leader."""
    if stride < 1:
        raise ValueError(f"stride: {stride} (allowed: >= 1)")
    rows = [FIELDS.index(f) for f in fields]
    n, j = len(ep), len(ep.joints)
    sq = np.zeros((len(rows), k, j))
    ab = np.zeros((len(rows), k, j))
    cnt = np.zeros(k)
    times, drawn = [], []
    starts = range(0, n - 1, stride)
    for i in starts:
        t = time.perf_counter()
        pred = np.asarray(predict(i), dtype=np.float64)
        times.append(time.perf_counter() - t)
        if pred.shape != (k, 3, j):
            raise ValueError(f"prediction shape {pred.shape}, expected {(k, 3, j)}")
        m = min(k, n - 1 - i)  # steps that have a recorded leader to compare with
        truth = ep.leader[i + 1 : i + 1 + m].astype(np.float64)
        err = pred[:m][:, rows] - truth[:, rows]  # [m, F, J]
        sq[:, :m] += np.moveaxis(err**2, 1, 0)
        ab[:, :m] += np.moveaxis(np.abs(err), 1, 0)
        cnt[:m] += 1
        drawn.append((i, pred[:m, 0]))
    total = cnt.sum()
    result = OpenLoopResult(
        episode=ep.name,
        model=model,
        fields=list(fields),
        joints=list(ep.joints),
        k=k,
        stride=stride,
        chunks=len(starts),
        rmse={f: float(np.sqrt(sq[a].sum() / (total * j))) for a, f in enumerate(fields)},
        mae={f: float(ab[a].sum() / (total * j)) for a, f in enumerate(fields)},
        rmse_joint={f: {jn: float(np.sqrt(sq[a, :, c].sum() / total)) for c, jn in enumerate(ep.joints)}
                    for a, f in enumerate(fields)},
        rmse_step={f: [float(np.sqrt(sq[a, s].sum() / (cnt[s] * j))) if cnt[s] else float("nan")
                       for s in range(k)] for a, f in enumerate(fields)},
        infer_ms_median=float(np.median(times) * 1e3) if times else 0.0,
    )
    if plot is not None:
        _plot(ep, drawn, result, plot)
    return result


def _plot(ep: Episode100, drawn: list[tuple[int, np.ndarray]], res: OpenLoopResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = (ep.t_ns - ep.t_ns[0]) / 1e9
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.01
    size = (10, 1.8 * len(ep.joints))
    fig, axes = plt.subplots(len(ep.joints), 1, figsize=size, sharex=True, squeeze=False)
    for c, (ax, name) in enumerate(zip(axes[:, 0], ep.joints, strict=True)):
        ax.plot(t, ep.leader[:, 0, c], color="black", lw=1.2, label="recorded leader")
        for n, (i, pos) in enumerate(drawn):
            ax.plot(t[i] + dt * (1 + np.arange(len(pos))), pos[:, c], color="tab:red", lw=0.6, alpha=0.5,
                    label="predicted chunks" if n == 0 else None)
        ax.set_ylabel(f"{name}\n[rad]", fontsize=8)
        ax.text(0.99, 0.9, f"RMSE {res.rmse_joint['pos'][name]:.4f}" if "pos" in res.rmse_joint else "",
                transform=ax.transAxes, ha="right", va="top", fontsize=8)
    axes[0, 0].legend(loc="upper left", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(f"{res.episode}: open-loop leader angle, model {res.model}", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def check_checkpoint(episode: Path, checkpoint: Path, *, stride: int = 10, device: str = "cpu",
                     plot: Path | None = None) -> OpenLoopResult:
    """Score a checkpoint on one recorded episode (phase 0 of the 100 Hz grid)."""
    from policy_server.observation import ArmObservation, Observation
    from policy_server.runner import PolicyRunner

    runner = PolicyRunner(checkpoint, device=device)
    cfg = runner.cfg
    (ep,) = load_episodes([episode], cameras=list(cfg.cameras), image_size=tuple(cfg.image_size),
                          dabi=False)
    missing = [jn for jn in cfg.joints if jn not in ep.joints]
    if missing:
        from common.errors import BiactError

        raise BiactError(f"{episode}: joints {missing} of the checkpoint are not in the episode "
                         f"(it has {ep.joints})")
    cols = {a: [ep.joints.index(jn) for jn in cfg.joints if jn.split("/", 1)[0] == a] for a in cfg.arms}
    order = [c for a in cfg.arms for c in cols[a]]
    k = cfg.chunk_size

    def predict(i: int) -> np.ndarray:
        arms = {a: ArmObservation(*(ep.follower[i, r, cols[a]] for r in range(3))) for a in cfg.arms}
        images = {c: ep.images[c][ep.frame_index[c][i]] for c in cfg.cameras}
        chunk = runner.predict(Observation(int(ep.t_ns[i]), arms, images))
        out = np.zeros((chunk.ref[cfg.arms[0]].shape[0], 3, len(ep.joints)), dtype=np.float32)
        out[:, :, order] = np.concatenate([chunk.ref[a] for a in cfg.arms], axis=2)
        return out

    # Columns of the episode the checkpoint does not know stay zero; score only the checkpoint's joints.
    sub = Episode100(ep.name, ep.source, ep.phase, ep.t_ns, ep.arms, [ep.joints[c] for c in order],
                     ep.follower[:, :, order], ep.leader[:, :, order], ep.images, ep.frame_index, ep.meta)
    return score(sub, lambda i: predict(i)[:, :, order], k=k, fields=runner.fields, stride=stride,
                 model=runner.model_id, plot=plot)


def write_json(result: OpenLoopResult, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(asdict(result), indent=1))


__all__ = ["OpenLoopResult", "check_checkpoint", "score", "write_json"]
