"""The unimanual experiment's statistics and table: the paper's numbers read from its LaTeX source, Wilson
intervals, the paired McNemar test, the protocol's disjoint seeds and the resumable ledger."""

from __future__ import annotations

import json
import math

import pytest

from biact.experiments.unimanual import report as rep
from biact.experiments.unimanual.presets import PRESETS
from biact.experiments.unimanual.protocol import Ledger, trial_seeds, validation_seeds, wilson

TEX = rep.PAPER_TEX


@pytest.mark.skipif(not TEX.is_file(), reason="the paper's source is not on this machine")
def test_the_papers_table_is_read_from_its_source():
    paper = rep.paper_table(TEX.read_text())
    assert len(paper) == 27
    assert paper[("lstm", "bell_pepper")] == {"pick": 0, "move": 0, "place": 0, "total": 0}
    assert paper[("lstm", "soccer_ball")] == {"pick": 70, "move": 70, "place": 60, "total": 60}
    assert paper[("biact-noforce", "softball")]["total"] == 80
    assert paper[("biact", "eye_cream")]["total"] == 100
    assert paper[("biact", "glue_jar")] == {"pick": 80, "move": 80, "place": 80, "total": 80}


def test_a_table_that_is_not_the_papers_is_refused():
    with pytest.raises(ValueError, match="not in this file"):
        rep.paper_table("\\begin{tabular}\\end{tabular}")


def test_wilson_interval():
    lo, hi = wilson(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.2775, abs=1e-4)  # textbook values
    lo, hi = wilson(10, 10)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.7225, abs=1e-4)
    lo, hi = wilson(15, 30)
    assert lo == pytest.approx(0.3315, abs=1e-3) and hi == pytest.approx(0.6685, abs=1e-3)
    assert wilson(0, 0) == (0.0, 1.0)


def test_mcnemar_exact():
    a = [True] * 10 + [False] * 10
    b = [False] * 10 + [False] * 10
    r = rep.mcnemar(a, b)
    assert (r["a_only"], r["b_only"]) == (10, 0)
    assert r["p"] == pytest.approx(2 / 2**10)
    assert rep.mcnemar([True, False], [True, False])["p"] == 1.0


def test_protocol_seeds_are_disjoint():
    p = PRESETS["fast"]
    demo = set(range(3 * p.demos_per_object))  # at most MAX_ATTEMPTS x the kept demonstrations
    val = set(validation_seeds(p))
    test = [set(trial_seeds(p, s)) for s in range(p.train_seeds)]
    assert not demo & val and all(not demo & t and not val & t for t in test)
    assert not test[0] & test[1] and len(set().union(*test)) == p.train_seeds * p.trials
    assert min(val) == 500 and min(test[0]) == 2000


def test_ledger_survives_a_torn_line(tmp_path):
    led = Ledger(tmp_path / "l.jsonl")
    led.append({"a": 1, "x": math.nan})
    with open(led.path, "a") as f:
        f.write('{"a": 2, "tor')  # a crash mid-write
    assert led.read() == [{"a": 1, "x": None}]


def _trial(variant: str, obj: str, seed: int, ok: bool, train_seed: int = 0, **phys) -> dict:
    return {"stage": "test", "variant": variant, "train_seed": train_seed, "object": obj, "seed": seed,
            "success": ok, "stages": {"pick": True, "move": ok, "place": ok},
            "failure": "" if ok else "broken: 41.2 N > 35 N", "grip_tau_true": 0.2,
            "physics": {"peak_grip_force_n": 3.0, "mean_grip_force_n": 2.0, "held_s": 1.0, "slip_mm": 0.5,
                        "damage": "" if ok else "broken", **phys}}


def test_summary_and_markdown(tmp_path):
    trials = []
    for s in range(10):
        trials.append(_trial("biact", "glue_jar", 2000 + s, True))
        trials.append(_trial("biact-noforce", "glue_jar", 2000 + s, s < 4))
        trials.append(_trial("lstm", "glue_jar", 2000 + s, s < 2))
        trials.append(_trial("biact", "foam_ball", 2000 + s, True))
    paper = {("biact", "glue_jar"): {"pick": 80.0, "move": 80.0, "place": 80.0, "total": 80.0}}
    variants = ("lstm", "biact-noforce", "biact")
    summary = rep.summarize(trials, variants, ["foam_ball", "glue_jar"], ("foam_ball", "softball"), paper)
    cell = next(c for c in summary["cells"] if c["variant"] == "biact-noforce")
    assert cell["total"]["k"] == 4 and cell["pick"]["k"] == 10 and cell["failures"] == {"broken": 6}
    assert cell["damage"] == {"broken": 6}
    un = summary["pooled"]["biact"]["untrained"]["total"]
    assert un["k"] == 10 and un["n"] == 10
    comp = {(c["better"], c["worse"]): c for c in summary["comparisons"]}
    assert comp[("biact", "biact-noforce")]["a_only"] == 6 and comp[("biact", "biact-noforce")]["p"] < 0.05
    md = rep.markdown(summary, variants, "# t")
    assert "| Bi-ACT (w/ force) | trained | foam ball | 10 | 100 (72-100)" in md
    assert "80/80/80/80" in md and "broken x6" in md
    assert "McNemar" in md
    png = tmp_path / "r.png"
    rep.plot(summary, variants, ["foam_ball", "glue_jar"], png, "t")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    json.dumps(summary)  # plain data
