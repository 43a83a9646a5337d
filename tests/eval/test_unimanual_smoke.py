"""`biact experiment unimanual --preset smoke`: the whole experiment on a shoestring (one demonstration per
training object recorded through the live services, three tiny models trained for a few steps, two trials
per variant on one untrained object, the report), and its resume at the first missing trial. It checks the
pipeline, never a success rate."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from biact.experiments.unimanual import cli
from biact.experiments.unimanual.presets import PRESETS
from biact.experiments.unimanual.protocol import Ledger
from common.errors import ConfigError
from sim.tasks.pick_place import START_JITTER

pytestmark = pytest.mark.slow  # about a minute and a half: the whole experiment, live services included


def _args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    return p.parse_args(argv)


def test_smoke_experiment_runs_end_to_end_and_resumes(tmp_path, capsys) -> None:
    out = tmp_path / "exp"
    assert cli.run(_args(["--preset", "smoke", "--out", str(out)])) == 0
    demos = Ledger(out / "demos.jsonl").read()
    assert [(d["object"], d["kept"]) for d in demos] == [("foam_ball", True), ("softball", True)]
    assert all(d["start_jitter_m"] == PRESETS["smoke"].start_jitter_m for d in demos)
    for d in demos:  # written by the recorder service into DIR/demos
        assert d["file"].endswith(".mcap") and (out / "demos").resolve() in Path(d["file"]).parents
    for v in ("lstm", "biact-noforce", "biact"):
        body = json.loads((out / "checkpoints" / v / "seed0" / "config.json").read_text())
        assert body["variant"] == v and body["recurrent"] == (v == "lstm")
    trials = Ledger(out / "test_trials.jsonl").read()
    assert len(trials) == 6 and {t["object"] for t in trials} == {"glue_jar"}
    assert {t["seed"] for t in trials} == {2000, 2001}  # fresh test seeds, the same for every variant
    by = {t["variant"]: t for t in trials}
    assert by["lstm"]["execution"]["replan_s"] == 0.01 and by["lstm"]["recurrent_resets"] == 1
    assert by["lstm"]["inferences"] > 150  # most of its trial's steps: one per replan_s
    assert by["biact"]["law"] == "bilateral" and by["biact-noforce"]["law"] == "position"
    assert all(t["start_xy"] and t["trace"] for t in trials)
    md = (out / "results.md").read_text()
    assert "Bi-ACT (w/ force)" in md and "80/80/80/80" in md and "Wilson" in md  # the paper's glue-jar row
    body = json.loads((out / "results.json").read_text())
    # the result states the start spread the trials were run with: the preset's, wider than the demo's
    spread = PRESETS["smoke"].start_jitter_m
    assert spread > START_JITTER
    assert body["trials"] == body["expected_trials"] == 6
    assert body["start_state"]["position_jitter_m"] == spread
    assert all(t["start_jitter_m"] == spread for t in trials)
    offsets = np.array([t["start_xy"] for t in trials])  # from the pick centre
    assert np.all(np.abs(offsets) <= spread + 1e-6), offsets
    for png in ("results.png", "torque_hardness.png", "torque_consistency.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "== report" in (out / "experiment.log").read_text()

    # resume: a run stopped after its fifth trial does only the sixth
    lines = (out / "test_trials.jsonl").read_text().splitlines()
    (out / "test_trials.jsonl").write_text("\n".join(lines[:5]) + "\n")
    capsys.readouterr()
    assert cli.run(_args(["--preset", "smoke", "--out", str(out)])) == 0
    text = capsys.readouterr().out
    assert "nothing to do" in text  # demonstrations and checkpoints are there
    again = (out / "test_trials.jsonl").read_text().splitlines()
    assert again[:5] == lines[:5] and len(again) == 6
    assert json.loads(again[5])["variant"] == json.loads(lines[5])["variant"]


    # the table pools the training seeds asked for: a trial of training seed 1 in the ledger is left out of a
    # one-seed report and counted (of twice the trials) in a two-seed one
    extra = {**json.loads(again[0]), "train_seed": 1}
    with open(out / "test_trials.jsonl", "a") as f:
        f.write(json.dumps(extra) + "\n")
    assert cli.run(_args(["--preset", "smoke", "--out", str(out), "--stages", "report"])) == 0
    assert json.loads((out / "results.json").read_text())["trials"] == 6
    assert cli.run(_args(["--preset", "smoke", "--out", str(out), "--stages", "report",
                          "--train-seeds", "2"])) == 0
    body = json.loads((out / "results.json").read_text())
    assert body["trials"] == 7 and body["expected_trials"] == 12
    with pytest.raises(ConfigError, match="train_seeds"):
        cli.run(_args(["--preset", "smoke", "--out", str(out), "--train-seeds", "0"]))
