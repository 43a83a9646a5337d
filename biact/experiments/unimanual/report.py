"""Stage 5: the paper's table from the test ledger, as Markdown, JSON and PNG, with the paper's own numbers
beside each cell and what force did to the objects.

Per model and object (all training seeds pooled: train_seeds x trials episodes, each a different start
state): the success rate of Pick #1, Move #2, Place #3 and Total, each with its 95 % Wilson interval; the
paper's four numbers for the same cell (read from its LaTeX table, Tab. "Unimanual Experimental Results:
Pick-and-Place"); the median peak and mean grip force, the median slip, the damage count and the failure
causes. Then, per model, the trained and the untrained objects pooled, each training seed's untrained total
(how much the result depends on the seed), and the paired comparison the paper's claim is about:
biact >= biact-noforce >= lstm on the untrained objects. Every variant ran the same test seeds, so the pairs
are compared with McNemar's exact test (the discordant pairs, binomial at 1/2), which a difference of
interval midpoints cannot do.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from biact.experiments.unimanual.protocol import wilson

STAGES = (("pick", "Pick #1"), ("move", "Move #2"), ("place", "Place #3"), ("total", "Total"))
MODEL_NAMES = {"lstm": "LSTM", "biact-noforce": "Bi-ACT (w/o force)", "biact": "Bi-ACT (w/ force)"}
PAPER_TEX = Path("/work/shared/reference/bi-act-alpha-paper.tex")
_PAPER_OBJECTS = {
    "softball": "softball", "foam ball": "foam_ball", "table tennis": "table_tennis_ball",
    "eye cream": "eye_cream", "canele": "canele", "soccer ball": "soccer_ball",
    "honey bottle": "honey_bottle", "plastic bell pepper": "bell_pepper", "glue jar": "glue_jar",
}


# ------------------------------------------------------------------------------------------ the paper's table


def paper_table(tex: str) -> dict[tuple[str, str], dict[str, float]]:
    """{(variant, object): {pick, move, place, total}} from the paper's LaTeX source: the three row blocks of
    the pick-and-place table, in its order LSTM, Bi-ACT w/o force, Bi-ACT w/ force."""
    start = tex.find("Unimanual Experimental Results: Pick-and-Place")
    if start < 0:
        raise ValueError("the paper's pick-and-place results table is not in this file")
    body = tex[start:tex.find("\\end{tabular}", start)]
    order = ["lstm", "biact-noforce", "biact"]
    block = -1
    out: dict[tuple[str, str], dict[str, float]] = {}
    for line in body.splitlines():
        if re.search(r"\\multirow\{\d+\}\{\*\}\{(LSTM|Bi-ACT)\}", line):
            block += 1
        cells = [c.strip() for c in line.replace("\\\\", "&").split("&")]
        nums = [c for c in cells if re.fullmatch(r"\d+(\.\d+)?", c)]
        if len(nums) != 4 or block < 0:
            continue
        first = cells.index(nums[0])
        name = re.sub(r"\\[a-z]+(\{[^}]*\})*", "", cells[first - 1]).strip().lower()
        obj = _PAPER_OBJECTS.get(name)
        if obj is None:
            raise ValueError(f"paper table: unknown object {cells[first - 1]!r}")
        out[(order[block], obj)] = dict(zip(("pick", "move", "place", "total"), map(float, nums),
                                            strict=True))
    if len(out) != 27:
        raise ValueError(f"paper table: read {len(out)} of 27 cells")
    return out


def load_paper(path: Path = PAPER_TEX) -> dict[tuple[str, str], dict[str, float]]:
    try:
        return paper_table(Path(path).read_text())
    except (OSError, ValueError):
        return {}


# ------------------------------------------------------------------------------------------ statistics


def _rate(flags: Sequence[bool]) -> dict[str, float]:
    k, n = int(sum(flags)), len(flags)
    lo, hi = wilson(k, n)
    return {"k": k, "n": n, "rate": 100.0 * k / n if n else math.nan, "lo": 100.0 * lo, "hi": 100.0 * hi}


def _median(values: Sequence[float]) -> float | None:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.median(v)) if v else None


def cell_stats(trials: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stage rates with Wilson intervals, force and damage statistics of one cell's trials."""
    out: dict[str, Any] = {}
    for key, _ in STAGES:
        flags = [bool(t["success"]) if key == "total" else bool(t["stages"].get(key)) for t in trials]
        out[key] = _rate(flags)
    phys = [t.get("physics") or {} for t in trials]
    out["peak_grip_force_n"] = _median([p.get("peak_grip_force_n") for p in phys if p])
    out["mean_grip_force_n"] = _median([p.get("mean_grip_force_n") for p in phys if p.get("held_s")])
    out["slip_mm"] = _median([p.get("slip_mm") for p in phys if p.get("held_s")])
    out["peak_strain"] = _median([p.get("peak_strain") for p in phys if p])
    out["grip_tau_true"] = _median([t.get("grip_tau_true") for t in trials])
    out["damage"] = dict(Counter(p.get("damage") for p in phys if p.get("damage")))
    out["failures"] = dict(Counter(_cause(t["failure"]) for t in trials if not t["success"]))
    out["train_seeds"] = sorted({int(t["train_seed"]) for t in trials})
    return out


def _cause(failure: str) -> str:
    """A failure reason without its numbers ("broken: 41.2 N > 35 N" -> "broken")."""
    text = (failure or "unknown").split(":")[0]
    return re.sub(r"\s*[\d.]+\s*(s|N|mm|%)?\b", "", text).strip() or "unknown"


def mcnemar(a: Sequence[bool], b: Sequence[bool]) -> dict[str, float]:
    """Paired success flags of two models on the same trials: the discordant counts and the exact
    two-sided McNemar p-value (binomial test of the discordant pairs at 1/2)."""
    a_only = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    b_only = sum(1 for x, y in zip(a, b, strict=True) if y and not x)
    n = a_only + b_only
    if n == 0:
        p = 1.0
    else:
        k = min(a_only, b_only)
        p = min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n)
    return {"a_only": a_only, "b_only": b_only, "p": p}


def summarize(trials: Sequence[dict[str, Any]], variants: Sequence[str], objects: Sequence[str],
              trained: Sequence[str], paper: dict[tuple[str, str], dict[str, float]]) -> dict[str, Any]:
    cells = []
    for v in variants:
        for obj in objects:
            mine = [t for t in trials if t["variant"] == v and t["object"] == obj]
            if not mine:
                continue
            cells.append({"variant": v, "object": obj, "trained": obj in trained, **cell_stats(mine),
                          "paper": paper.get((v, obj))})
    pooled = {}
    for v in variants:
        pooled[v] = {}
        for group, keep in (("trained", True), ("untrained", False)):
            mine = [t for t in trials if t["variant"] == v and (t["object"] in trained) == keep]
            if mine:
                per_seed = {}
                for s in sorted({int(t["train_seed"]) for t in mine}):
                    per_seed[s] = _rate([bool(t["success"]) for t in mine if int(t["train_seed"]) == s])
                pooled[v][group] = {"total": _rate([bool(t["success"]) for t in mine]), "per_seed": per_seed}
    comparisons = []
    for hi, lo in zip(variants[::-1], variants[::-1][1:], strict=False):  # biact vs noforce, noforce vs lstm
        a, b = _paired(trials, hi, lo, trained)
        if a:
            comparisons.append({"better": hi, "worse": lo, "n_pairs": len(a), **mcnemar(a, b),
                                "rate_better": 100.0 * sum(a) / len(a),
                                "rate_worse": 100.0 * sum(b) / len(b)})
    vs_paper = {}
    for v in variants:  # ours against the paper's row, object by object (the last goal for biact)
        mine = [c for c in cells if c["variant"] == v and c["paper"]]
        if mine:
            inside = sum(c["total"]["lo"] <= c["paper"]["total"] <= c["total"]["hi"] for c in mine)
            vs_paper[v] = {"objects": len(mine),
                           "at_least_paper": sum(c["total"]["rate"] >= c["paper"]["total"] for c in mine),
                           "paper_inside_interval": inside,
                           "mean_total": float(np.mean([c["total"]["rate"] for c in mine])),
                           "paper_mean_total": float(np.mean([c["paper"]["total"] for c in mine]))}
    return {"cells": cells, "pooled": pooled, "comparisons": comparisons, "vs_paper": vs_paper}


def _paired(trials: Sequence[dict[str, Any]], va: str, vb: str, trained: Sequence[str]
            ) -> tuple[list[bool], list[bool]]:
    """Success flags of va and vb on the untrained-object test trials both ran (same train seed, object,
    seed)."""
    def index(v: str) -> dict[tuple, bool]:
        return {(t["train_seed"], t["object"], t["seed"]): bool(t["success"]) for t in trials
                if t["variant"] == v and t["object"] not in trained}

    ia, ib = index(va), index(vb)
    common = sorted(set(ia) & set(ib))
    return [ia[k] for k in common], [ib[k] for k in common]


# ------------------------------------------------------------------------------------------ writing


def _pct(r: dict[str, float]) -> str:
    return f"{r['rate']:.0f} ({r['lo']:.0f}-{r['hi']:.0f})" if r["n"] else "-"


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def markdown(summary: dict[str, Any], variants: Sequence[str], header: str) -> str:
    lines = [header, "",
             "| Model | Objects | Object | n | Pick #1 | Move #2 | Place #3 | Total | paper P/M/Pl/T | "
             "peak grip N | mean grip N | slip mm | damage | failures |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for v in variants:
        mine = sorted((c for c in summary["cells"] if c["variant"] == v), key=lambda c: not c["trained"])
        for i, c in enumerate(mine):
            group = "trained" if c["trained"] else "untrained"
            first_of_group = i == 0 or mine[i - 1]["trained"] != c["trained"]
            p = c["paper"]
            paper_txt = "/".join(f"{p[k]:.0f}" for k in ("pick", "move", "place", "total")) if p else "-"
            dmg = ", ".join(f"{k} x{n}" for k, n in c["damage"].items()) or "-"
            causes = sorted(c["failures"].items(), key=lambda x: -x[1])
            fails = ", ".join(f"{k} x{n}" for k, n in causes) or "-"
            lines.append(
                f"| {MODEL_NAMES.get(v, v) if i == 0 else ''} | {group if first_of_group else ''} | "
                f"{c['object'].replace('_', ' ')} | {c['total']['n']} | "
                + " | ".join(_pct(c[k]) for k, _ in STAGES)
                + f" | {paper_txt} | {_num(c['peak_grip_force_n'])} | {_num(c['mean_grip_force_n'])} | "
                f"{_num(c['slip_mm'], '.1f')} | {dmg} | {fails} |")
    lines += ["", "Pooled success (all stages), 95 % Wilson intervals; per training seed in brackets:", "",
              "| Model | trained objects | untrained objects | untrained per training seed |",
              "|---|---|---|---|"]
    for v in variants:
        pv = summary["pooled"].get(v, {})
        tr, un = pv.get("trained"), pv.get("untrained")
        seeds = ", ".join(f"s{s}: {r['rate']:.0f}" for s, r in (un or {}).get("per_seed", {}).items())
        lines.append(f"| {MODEL_NAMES.get(v, v)} | {_pct(tr['total']) if tr else '-'} "
                     f"({tr['total']['k'] if tr else 0}/{tr['total']['n'] if tr else 0}) | "
                     f"{_pct(un['total']) if un else '-'} ({un['total']['k'] if un else 0}/"
                     f"{un['total']['n'] if un else 0}) | {seeds or '-'} |")
    if summary["comparisons"]:
        lines += ["", "Paired comparison on the untrained objects (same test seeds; McNemar exact test):", ""]
        for c in summary["comparisons"]:
            lines.append(
                f"- {MODEL_NAMES.get(c['better'], c['better'])} {c['rate_better']:.0f} % vs "
                f"{MODEL_NAMES.get(c['worse'], c['worse'])} {c['rate_worse']:.0f} % over {c['n_pairs']} "
                f"pairs: {c['a_only']} trials only the first solved, {c['b_only']} only the second, "
                f"p = {c['p']:.3g}")
    if summary.get("vs_paper"):
        lines += ["", "Against the paper's rows (Total, object by object):", ""]
        for v, r in summary["vs_paper"].items():
            lines.append(f"- {MODEL_NAMES.get(v, v)}: at or above the paper on {r['at_least_paper']} of "
                         f"{r['objects']} objects, the paper's value inside our 95 % interval on "
                         f"{r['paper_inside_interval']}; mean Total {r['mean_total']:.0f} % (paper "
                         f"{r['paper_mean_total']:.0f} %)")
    return "\n".join(lines) + "\n"


def plot(summary: dict[str, Any], variants: Sequence[str], objects: Sequence[str], path: Path,
         title: str) -> None:
    """Total success per object and model with Wilson error bars; the paper's Total as black diamonds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"lstm": "#9e9e9e", "biact-noforce": "#e8a34c", "biact": "#4c9be8"}
    fig, ax = plt.subplots(figsize=(max(8.0, 1.15 * len(objects)), 4.2), dpi=110)
    w = 0.8 / max(1, len(variants))
    by = {(c["variant"], c["object"]): c for c in summary["cells"]}
    for vi, v in enumerate(variants):
        xs, ys, err_lo, err_hi, px, py = [], [], [], [], [], []
        for oi, obj in enumerate(objects):
            c = by.get((v, obj))
            if c is None:
                continue
            x = oi + (vi - (len(variants) - 1) / 2) * w
            t = c["total"]
            xs.append(x)
            ys.append(t["rate"])
            err_lo.append(max(0.0, t["rate"] - t["lo"]))
            err_hi.append(max(0.0, t["hi"] - t["rate"]))
            if c["paper"]:
                px.append(x)
                py.append(c["paper"]["total"])
        ax.bar(xs, ys, w * 0.95, color=colors.get(v), label=MODEL_NAMES.get(v, v),
               yerr=[err_lo, err_hi], capsize=2, error_kw={"lw": 0.8})
        ax.scatter(px, py, marker="D", s=14, color="black", zorder=3,
                   label="paper (Total)" if vi == len(variants) - 1 else None)
    trained = {c["object"] for c in summary["cells"] if c["trained"]}
    ax.set_xticks(range(len(objects)),
                  [f"{o.replace('_', ' ')}\n({'trained' if o in trained else 'untrained'})" for o in objects],
                  fontsize=7)
    ax.set_ylim(0, 112)
    ax.set_ylabel("success, all stages [%]")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=4, loc="upper center")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
