"""Stage 4: the paper's bimanual table from the test ledger, as Markdown, JSON and PNG, with the paper's own
numbers beside each row and what force did (the eggs' peak finger force and breaks, the cap's torque and
angle).

Per variant and task (all training seeds pooled: train_seeds x trials episodes, each a different start
state): the success rate of stages #1, #2, #3 and Total (all three), each with its 95 % Wilson interval, and
the paper's four numbers (Tab. "Success Rate of Bimanual Experiments", Bi-ACT only: the paper has no
position-only row). Then per variant all tasks pooled, and the paired comparison of the two variants on the
same seeds (McNemar's exact test, biact.experiments.unimanual.report.mcnemar).
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from biact.experiments.bimanual.trials import cap_figures, egg_figures, peak_forces
from biact.experiments.unimanual.report import PAPER_TEX, _rate, mcnemar

STAGE_KEYS = ("s1", "s2", "s3", "total")
STAGE_LABELS = {"put_cup_ball": ("Pick #1", "Place cup, move ball #2", "Ball on cup #3"),
                "egg_handling": ("Pick #1", "Move #2", "Place #3"),
                "open_cap": ("Grasp #1", "Handover #2", "Open #3")}
TASK_NAMES = {"put_cup_ball": "Put-Cup-Ball", "egg_handling": "Egg Handling", "open_cap": "Open Cap"}
MODEL_NAMES = {"biact": "Bi-ACT (w/ force, bilateral)", "act-unilateral": "ACT (position, unilateral)"}


# ------------------------------------------------------------------------------------------ the paper's table


def paper_table(tex: str) -> dict[str, dict[str, float]]:
    """{task: {s1, s2, s3, total}} of the paper's bimanual table (ALPHA-alpha/Bi-ACT, three rows)."""
    start = tex.find("Success Rate of Bimanual Experiments")
    if start < 0:
        raise ValueError("the paper's bimanual results table is not in this file")
    body = tex[start:tex.find("\\end{tabular}", start)]
    names = {v.lower(): k for k, v in TASK_NAMES.items()}
    out: dict[str, dict[str, float]] = {}
    for line in body.splitlines():
        cells = [c.strip() for c in line.replace("\\\\", "&").split("&")]
        nums = [c for c in cells if re.fullmatch(r"\d+(\.\d+)?", c)]
        if len(nums) != 4:
            continue
        name = cells[cells.index(nums[0]) - 1].lower()
        if name in names:
            out[names[name]] = dict(zip(STAGE_KEYS, map(float, nums), strict=True))
    if len(out) != 3:
        raise ValueError(f"paper's bimanual table: read {len(out)} of 3 rows")
    return out


def load_paper(path: Path = PAPER_TEX) -> dict[str, dict[str, float]]:
    try:
        return paper_table(Path(path).read_text())
    except (OSError, ValueError):
        return {}


# ------------------------------------------------------------------------------------------ statistics


def _median(values: Sequence[float | None]) -> float | None:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.median(v)) if v else None


def _max(values: Sequence[float | None]) -> float | None:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return max(v) if v else None


def cause(failure: str) -> str:
    """A failure reason without its figures: "egg_left: broken: 41.2 N > 30 N" -> "egg_left: broken",
    "timeout after 12 s" -> "timeout after"."""
    kept = []
    for part in (failure or "unknown").split(":"):
        if re.search(r"\d", part):
            if not kept:
                kept.append(re.sub(r"\s*[\d.]+\s*(s|N|mm|%|rad)?\b", "", part))
            break
        kept.append(part)
    return ":".join(kept).strip() or "unknown"


def stage_flags(trial: dict[str, Any], task_stages: Sequence[str]) -> dict[str, bool]:
    """#1, #2, #3 and Total of one trial (its task's stage names in order)."""
    st = trial["stages"]
    flags = {f"s{i + 1}": bool(st.get(name)) for i, name in enumerate(task_stages)}
    flags["total"] = bool(trial["success"])
    return flags


def cell_stats(trials: Sequence[dict[str, Any]], task: str, task_stages: Sequence[str]) -> dict[str, Any]:
    flags = [stage_flags(t, task_stages) for t in trials]
    out: dict[str, Any] = {k: _rate([f[k] for f in flags]) for k in STAGE_KEYS}
    phys = [t.get("physics") or {} for t in trials]
    per_object: dict[str, list[float]] = {}
    for p in phys:
        for obj, f in peak_forces(p).items():
            per_object.setdefault(obj, []).append(f)
    out["peak_grip_force_n"] = {o: {"median": _median(v), "max": _max(v)}
                                for o, v in sorted(per_object.items())}
    if task == "egg_handling":
        eggs = [egg_figures(p) for p in phys]
        out["eggs"] = {"peak_force_n": [e["peak_force_n"] for e in eggs],
                       "median_peak_n": _median([e["peak_force_n"] for e in eggs]),
                       "max_peak_n": _max([e["peak_force_n"] for e in eggs]),
                       "broken": sum(e["broken"] for e in eggs),
                       "trials_with_a_break": sum(1 for e in eggs if e["broken"])}
    if task == "open_cap":
        caps = [cap_figures(p) for p in phys]
        out["cap"] = {"peak_torque_nm": [c["peak_torque_nm"] for c in caps],
                      "angle_rad": [c["angle_rad"] for c in caps],
                      "median_peak_torque_nm": _median([c["peak_torque_nm"] for c in caps]),
                      "median_angle_rad": _median([c["angle_rad"] for c in caps]),
                      "max_angle_rad": _max([c["angle_rad"] for c in caps])}
    out["failures"] = dict(Counter(cause(t["failure"]) for t in trials if not t["success"]))
    out["train_seeds"] = sorted({int(t["train_seed"]) for t in trials})
    out["law"] = dict(Counter(t.get("law", "") for t in trials))
    return out


def summarize(trials: Sequence[dict[str, Any]], variants: Sequence[str], tasks: Sequence[str],
              stage_names: dict[str, Sequence[str]], paper: dict[str, dict[str, float]]) -> dict[str, Any]:
    cells = []
    for v in variants:
        for task in tasks:
            mine = [t for t in trials if t["variant"] == v and t["object"] == task]
            if mine:
                cells.append({"variant": v, "task": task, **cell_stats(mine, task, stage_names[task]),
                              "paper": paper.get(task) if v == "biact" else None})
    pooled = {}
    for v in variants:
        mine = [t for t in trials if t["variant"] == v]
        if mine:
            seeds = sorted({int(t["train_seed"]) for t in mine})
            pooled[v] = {"total": _rate([bool(t["success"]) for t in mine]),
                         "per_seed": {s: _rate([bool(t["success"]) for t in mine
                                                if int(t["train_seed"]) == s]) for s in seeds}}
    comparisons = []
    if len(variants) == 2:
        a, b = variants[1], variants[0]  # biact vs act-unilateral
        key = lambda t: (t["object"], int(t["train_seed"]), int(t["seed"]))  # noqa: E731
        ta = {key(t): bool(t["success"]) for t in trials if t["variant"] == a}
        tb = {key(t): bool(t["success"]) for t in trials if t["variant"] == b}
        both = sorted(set(ta) & set(tb))
        if both:
            comparisons.append({"a": a, "b": b, "pairs": len(both),
                                **mcnemar([ta[k] for k in both], [tb[k] for k in both])})
    return {"cells": cells, "pooled": pooled, "comparisons": comparisons}


# ------------------------------------------------------------------------------------------ output


def _pct(r: dict[str, Any]) -> str:
    return f"{r['rate']:.0f} [{r['lo']:.0f}-{r['hi']:.0f}] ({r['k']}/{r['n']})"


def _paper(p: dict[str, float] | None) -> str:
    return "/".join(f"{p[k]:.0f}" for k in STAGE_KEYS) if p else "-"


def _force_text(c: dict[str, Any]) -> str:
    parts = []
    if "eggs" in c:
        e = c["eggs"]
        parts.append(f"eggs: peak {_fmt(e['median_peak_n'])} N median, {_fmt(e['max_peak_n'])} N max "
                     f"(limit 30 N), {e['broken']} broken")
    if "cap" in c:
        cp = c["cap"]
        parts.append(f"cap: {_fmt(cp['median_peak_torque_nm'], 3)} N*m peak (median), turned "
                     f"{_fmt(cp['median_angle_rad'])} rad median, {_fmt(cp['max_angle_rad'])} max")
    if not parts:
        parts.append(", ".join(f"{o} {_fmt(v['median'])} N" for o, v in c["peak_grip_force_n"].items())
                     + " peak (median)")
    return "; ".join(parts)


def _fmt(v: float | None, digits: int = 1) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def markdown(summary: dict[str, Any], variants: Sequence[str], header: str) -> str:
    lines = [header, "",
             "| model | task | #1 | #2 | #3 | Total | paper #1/#2/#3/Total | force | failures |",
             "|---|---|---|---|---|---|---|---|---|"]
    for v in variants:
        mine = [c for c in summary["cells"] if c["variant"] == v]
        for i, c in enumerate(mine):
            fails = ", ".join(f"{k} x{n}" for k, n in sorted(c["failures"].items())) or "-"
            model = MODEL_NAMES.get(v, v) if i == 0 else ""
            lines.append(f"| {model} | {TASK_NAMES.get(c['task'], c['task'])} | "
                         + " | ".join(_pct(c[k]) for k in STAGE_KEYS)
                         + f" | {_paper(c['paper'])} | {_force_text(c)} | {fails} |")
    lines += ["", "Stages: " + "; ".join(f"{TASK_NAMES[t]}: " + ", ".join(STAGE_LABELS[t])
                                        for t in STAGE_LABELS), ""]
    for v, p in summary["pooled"].items():
        seeds = ", ".join(f"seed {s}: {r['k']}/{r['n']}" for s, r in p["per_seed"].items())
        lines.append(f"- {MODEL_NAMES.get(v, v)}, all tasks: {_pct(p['total'])} ({seeds})")
    for cmp in summary["comparisons"]:
        lines.append(f"- {cmp['a']} vs {cmp['b']} on the same {cmp['pairs']} trials: {cmp['a']} alone "
                     f"succeeded {cmp['a_only']}, {cmp['b']} alone {cmp['b_only']}; McNemar exact p = "
                     f"{cmp['p']:.3f}")
    return "\n".join(lines) + "\n"


def plot(summary: dict[str, Any], variants: Sequence[str], tasks: Sequence[str], path: Path,
         title: str) -> None:
    """One panel per task: #1, #2, #3 and Total per variant with 95 % Wilson whiskers; the paper's Bi-ACT
    numbers as diamonds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [t for t in tasks if any(c["task"] == t for c in summary["cells"])]
    fig, axes = plt.subplots(1, max(1, len(shown)), figsize=(max(7.5, 4.2 * len(shown)), 3.8), dpi=110,
                             squeeze=False)
    colors = {"act-unilateral": "#e8a34c", "biact": "#4c9be8"}
    w = 0.8 / max(1, len(variants))
    for ax, task in zip(axes[0], shown, strict=False):
        for vi, v in enumerate(variants):
            c = next((c for c in summary["cells"] if c["variant"] == v and c["task"] == task), None)
            if c is None:
                continue
            xs = [i + (vi - (len(variants) - 1) / 2) * w for i in range(len(STAGE_KEYS))]
            rates = [c[k]["rate"] for k in STAGE_KEYS]
            err = [[r - c[k]["lo"] for k, r in zip(STAGE_KEYS, rates, strict=True)],
                   [c[k]["hi"] - r for k, r in zip(STAGE_KEYS, rates, strict=True)]]
            ax.bar(xs, rates, w, yerr=err, capsize=2, color=colors.get(v, "#999999"),
                   label=f"{MODEL_NAMES.get(v, v)} (n={c['total']['n']})")
            if c["paper"]:
                ax.scatter(xs, [c["paper"][k] for k in STAGE_KEYS], marker="D", s=22, color="k", zorder=3,
                           label="paper (Bi-ACT, 5 trials)")
        ax.set_xticks(range(len(STAGE_KEYS)), ["#1", "#2", "#3", "Total"])
        ax.set_ylim(0, 125)
        ax.set_yticks(range(0, 101, 20))
        ax.set_title(TASK_NAMES.get(task, task), fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=6, loc="upper right")
    axes[0][0].set_ylabel("success [%]")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
