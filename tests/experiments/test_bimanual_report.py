"""The bimanual table's arithmetic: the paper's row read from its LaTeX source, stage counts per cell that
are the trials' own, the eggs' and the cap's figures, the paired comparison on the same trials only."""

from __future__ import annotations

import pytest

from biact.experiments.bimanual import report as rep
from biact.experiments.bimanual.cli import tasks_of
from biact.experiments.bimanual.presets import PRESETS, VARIANTS
from biact.experiments.unimanual.protocol import trial_seeds
from common.errors import ConfigError

NAMES = {"put_cup_ball": ("pick", "place_move", "ball_in_cup"), "egg_handling": ("pick", "move", "place"),
         "open_cap": ("grasp", "handover", "open")}


@pytest.mark.skipif(not rep.PAPER_TEX.is_file(), reason="the paper's source is not on this machine")
def test_the_papers_bimanual_table_is_read_from_its_source():
    paper = rep.paper_table(rep.PAPER_TEX.read_text())
    assert paper == {"put_cup_ball": {"s1": 100, "s2": 100, "s3": 100, "total": 100},
                     "egg_handling": {"s1": 80, "s2": 80, "s3": 80, "total": 80},
                     "open_cap": {"s1": 100, "s2": 100, "s3": 80, "total": 80}}


def test_a_table_that_is_not_the_papers_is_refused():
    with pytest.raises(ValueError, match="not in this file"):
        rep.paper_table("\\begin{tabular}\\end{tabular}")


def _trial(variant: str, task: str, seed: int, reached: int, physics: dict | None = None,
           failure: str = "") -> dict:
    names = NAMES[task]
    return {"stage": "test", "variant": variant, "train_seed": 0, "object": task, "seed": seed,
            "stages": {n: i < reached for i, n in enumerate(names)}, "success": reached == 3,
            "failure": failure if reached < 3 else "", "physics": physics or {}, "law": "bilateral"}


def test_cells_count_the_trials_stages_and_what_force_did():
    eggs = [_trial("biact", "egg_handling", 2000, 3, {"egg_left.peak_grip_force_n": 12.0,
                                                     "egg_right.peak_grip_force_n": 17.5}),
            _trial("biact", "egg_handling", 2001, 1, {"egg_left.peak_grip_force_n": 41.0,
                                                     "egg_left.damage": "broken",
                                                     "egg_right.peak_grip_force_n": 9.0},
                   failure="egg_left: broken: 41.0 N > 30 N")]
    caps = [_trial("biact", "open_cap", 2000, 2, {"cap.peak_torque_nm": 0.07, "cap.angle_rad": 1.2},
                   failure="timeout after 30 s"),
            _trial("biact", "open_cap", 2001, 3, {"cap.peak_torque_nm": 0.09, "cap.angle_rad": 3.2})]
    s = rep.summarize(eggs + caps, ("biact",), ["egg_handling", "open_cap"], NAMES, {})
    egg = next(c for c in s["cells"] if c["task"] == "egg_handling")
    assert [(egg[k]["k"], egg[k]["n"]) for k in rep.STAGE_KEYS] == [(2, 2), (1, 2), (1, 2), (1, 2)]
    assert egg["eggs"]["peak_force_n"] == [17.5, 41.0] and egg["eggs"]["broken"] == 1
    assert egg["failures"] == {"egg_left: broken": 1}  # the cause without its figures
    cap = next(c for c in s["cells"] if c["task"] == "open_cap")
    assert [cap[k]["k"] for k in rep.STAGE_KEYS] == [2, 2, 1, 1]
    assert cap["cap"]["angle_rad"] == [1.2, 3.2]
    assert cap["cap"]["median_peak_torque_nm"] == pytest.approx(0.08)
    assert cap["failures"] == {"timeout after": 1}
    assert s["pooled"]["biact"]["total"]["k"] == 2 and s["pooled"]["biact"]["total"]["n"] == 4
    md = rep.markdown(s, ("biact",), "# t")
    assert "41.0 N max" in md and "1 broken" in md and "3.2 max" in md


def test_the_variants_are_compared_on_the_same_trials_only():
    a = [_trial("biact", "put_cup_ball", sd, 3) for sd in (2000, 2001, 2002)]
    b = [_trial("act-unilateral", "put_cup_ball", sd, r) for sd, r in ((2000, 0), (2001, 3))]
    s = rep.summarize(a + b, VARIANTS, ["put_cup_ball"], NAMES, {})
    (cmp,) = s["comparisons"]
    assert (cmp["a"], cmp["b"], cmp["pairs"], cmp["a_only"], cmp["b_only"]) == (
        "biact", "act-unilateral", 2, 1, 0)


def test_test_seeds_are_fresh_per_training_seed_and_tasks_are_checked():
    p = PRESETS["fast"]
    s0, s1 = trial_seeds(p, 0), trial_seeds(p, 1)
    assert len(s0) == p.trials == 10 and not set(s0) & set(s1) and min(s0) >= 2000  # demos use seeds 0+
    assert tasks_of("all") == ["put_cup_ball", "egg_handling", "open_cap"]
    assert tasks_of("open_cap,put_cup_ball") == ["put_cup_ball", "open_cap"]  # the paper's order
    with pytest.raises(ConfigError, match="task"):
        tasks_of("pick_place")
