"""The paper's analysis of Bi-ACT (its "Analysis of Bi-ACT" figures), from the autonomous test runs: the
follower's gripper torque (joint 5 of OpenMANIPULATOR-X, the RFOB estimate the policy sees and predicts).

- torque_hardness.png: (left) the gripper torque over an episode, one curve per object (the median over the
  first training seed's trials, time from the switch to autonomous), coloured by the object's contact
  stiffness; (right) the steady grip torque per object (each trial's median while both fingers hold it,
  median and interquartile range over trials) against the object's stiffness at the fingers, log scale.
  The paper's claim: harder objects get more grip torque.
- torque_consistency.png: every trial of the table-tennis ball (a consistent shape) and of the honey bottle
  (an inconsistent one) overlaid, with the spread of their steady grip torques. The paper's claim: the
  consistent shape gives the same torque trial after trial, the inconsistent one does not.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

CONSISTENT, INCONSISTENT = "table_tennis_ball", "honey_bottle"


def _stiffness(obj: str) -> float:
    from sim.objects import get_object

    spec = get_object(obj)
    v = getattr(spec, "stiffness_n_per_m", None)
    return float(v if v is not None else spec.stiffness)


def _traces(trials: Sequence[dict[str, Any]], variant: str, obj: str, train_seed: int | None
            ) -> list[dict[str, np.ndarray]]:
    out = []
    for t in trials:
        if t["variant"] != variant or t["object"] != obj or not t.get("trace"):
            continue
        if train_seed is not None and int(t["train_seed"]) != train_seed:
            continue
        p = Path(t["trace"])
        if p.is_file():
            with np.load(p) as z:
                out.append({k: z[k] for k in z.files})
    return out


def steady_torque(tr: dict[str, np.ndarray]) -> float | None:
    """Median follower gripper torque while both fingers held the object (None: never held)."""
    held = tr.get("held")
    if held is None or not np.any(held > 0.5):
        return None
    return float(np.median(tr["tau"][held > 0.5]))


def _median_curve(traces: list[dict[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    n = min(len(t["tau"]) for t in traces)
    stack = np.stack([t["tau"][:n] for t in traces])
    return traces[0]["t"][:n], np.median(stack, axis=0)


def plot_hardness(trials: Sequence[dict[str, Any]], objects: Sequence[str], path: Path,
                  variant: str = "biact", train_seed: int = 0) -> dict[str, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import cm, colors

    stiff = {o: _stiffness(o) for o in objects}
    norm = colors.LogNorm(vmin=min(stiff.values()), vmax=max(stiff.values()))
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=110)
    summary: dict[str, Any] = {}
    for obj in objects:
        tr = _traces(trials, variant, obj, train_seed)
        if not tr:
            continue
        t, med = _median_curve(tr)
        a.plot(t, med, color=cm.viridis(norm(stiff[obj])), lw=1.2, label=obj.replace("_", " "))
        steady = [s for s in (steady_torque(x) for x in _traces(trials, variant, obj, None)) if s is not None]
        if steady:
            q1, q2, q3 = np.percentile(steady, [25, 50, 75])
            b.errorbar([stiff[obj]], [q2], yerr=[[q2 - q1], [q3 - q2]], fmt="o",
                       color=cm.viridis(norm(stiff[obj])), capsize=3)
            b.annotate(obj.replace("_", " "), (stiff[obj], q2), fontsize=6, xytext=(4, 3),
                       textcoords="offset points")
            summary[obj] = {"stiffness_n_per_m": stiff[obj], "steady_tau_median": float(q2),
                            "steady_tau_iqr": [float(q1), float(q3)], "trials": len(steady)}
    a.set_xlabel("time since the switch to autonomous [s]")
    a.set_ylabel("follower gripper torque (RFOB) [N·m]")
    a.set_title(f"{variant}: gripper torque per object (median of training seed {train_seed}'s trials)",
                fontsize=8)
    a.legend(fontsize=6, ncol=2)
    a.grid(alpha=0.3)
    b.set_xscale("log")
    b.set_xlabel("object stiffness at the fingers [N/m]")
    b.set_ylabel("steady grip torque while held [N·m]")
    b.set_title("steady grip torque vs hardness (median, IQR over all trials)", fontsize=8)
    b.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return summary


def plot_consistency(trials: Sequence[dict[str, Any]], path: Path, variant: str = "biact",
                     train_seed: int = 0) -> dict[str, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), dpi=110, sharey=True)
    summary: dict[str, Any] = {}
    for ax, obj in zip(axes, (CONSISTENT, INCONSISTENT), strict=True):
        tr = _traces(trials, variant, obj, train_seed)
        for i, x in enumerate(tr):
            ax.plot(x["t"], x["tau"], lw=0.9, alpha=0.8, label=f"trial {i + 1}")
        steady = [s for s in (steady_torque(x) for x in tr) if s is not None]
        spread = float(np.std(steady)) if len(steady) > 1 else float("nan")
        summary[obj] = {"trials": len(tr), "steady_tau": steady, "steady_tau_std": spread}
        ax.set_title(f"{obj.replace('_', ' ')}: {len(tr)} trials; steady torque std {spread:.3f} N·m",
                     fontsize=8)
        ax.set_xlabel("time since the switch to autonomous [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("follower gripper torque (RFOB) [N·m]")
    fig.suptitle(f"{variant}, training seed {train_seed}: consistent vs inconsistent shape", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return summary
