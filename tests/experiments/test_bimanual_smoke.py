"""`biact experiment bimanual --preset smoke --task put_cup_ball`: the whole bimanual experiment on a
shoestring (one demonstration recorded through the live services with both ALPHA-alpha pairs and four
cameras, biact and act-unilateral trained for a few steps, two lockstep trials each, the table), then its
resume. It checks the pipeline and the bookkeeping, never a success rate."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from biact.experiments.bimanual import cli
from biact.experiments.bimanual.record import CAMERAS
from biact.experiments.bimanual.report import STAGE_KEYS, stage_flags
from biact.experiments.unimanual.protocol import Ledger
from biact.experiments.unimanual.report import PAPER_TEX
from common.errors import ConfigError
from policy_server.dataset import load_signals
from sim.tasks.put_cup_ball import PutCupBallTask

pytestmark = pytest.mark.slow  # a few minutes: live services, two trainings, five lockstep trials

TASK = "put_cup_ball"
JOINTS = 7  # 6 DOF + gripper per ALPHA-alpha arm


def _args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    return p.parse_args(argv)


def test_smoke_bimanual_experiment_runs_end_to_end_and_resumes(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("BIACT_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "exp"
    argv = ["--preset", "smoke", "--task", TASK, "--out", str(out)]
    assert cli.run(_args(argv)) == 0

    # one demonstration, written by the recorder service, both pairs and four cameras in it
    demos = Ledger(out / TASK / "demos.jsonl").read()
    assert [(d["task"], d["kept"]) for d in demos] == [(TASK, True)]
    mcap = Path(demos[0]["file"])
    assert mcap.suffix == ".mcap" and (out / TASK / "demos").resolve() in mcap.parents
    sig = load_signals(mcap)
    assert sig.arms == ["left", "right"] and len(sig.joints) == 2 * JOINTS
    assert sig.follower.shape[1:] == (3, 2 * JOINTS) and sig.leader.shape == sig.follower.shape
    assert sorted(sig.frame_t) == sorted(CAMERAS) and all(len(t) > 10 for t in sig.frame_t.values())

    # both variants trained on both arms and the four cameras: 42 in and out for Bi-ACT (2 arms x 7 joints x
    # pos, vel, tau), 14 for the ALOHA-style positions (the paper's Tab. "Key Differences")
    for variant, dim, fields in (("biact", 42, ["pos", "vel", "tau"]), ("act-unilateral", 14, ["pos"])):
        body = json.loads((out / TASK / "checkpoints" / variant / "seed0" / "config.json").read_text())
        robot = body["robot"]
        assert body["variant"] == variant and body["fields"] == fields
        assert robot["arms"] == ["left", "right"]
        assert [len(robot["joints_per_arm"][a]) for a in ("left", "right")] == [JOINTS, JOINTS]
        assert sorted(robot["cameras"]) == sorted(CAMERAS)
        assert robot["state_dim"] == robot["action_dim"] == dim

    # two trials per variant on the same fresh seeds, run by the law the variant's chunks ask for
    trials = Ledger(out / "test_trials.jsonl").read()
    assert sorted((t["variant"], t["seed"]) for t in trials) == [
        ("act-unilateral", 2000), ("act-unilateral", 2001), ("biact", 2000), ("biact", 2001)]
    by = {t["variant"]: t for t in trials}
    assert by["biact"]["law"] == "bilateral" and by["act-unilateral"]["law"] == "position"
    assert all(t["inferences"] >= 10 and t["chunks_rejected"] == {} for t in trials)  # a chunk per replan
    assert all(set(t["stages"]) == set(PutCupBallTask.stage_names) for t in trials)
    assert all("start.cup_x" in t["physics"] and "ball.peak_grip_force_n" in t["physics"] for t in trials)

    # the table: a row per variant, its stage counts the trials' own, the paper's row beside Bi-ACT's
    body = json.loads((out / "results.json").read_text())
    assert body["trials"] == body["expected_trials"] == 4
    assert {(c["variant"], c["task"]) for c in body["cells"]} == {("biact", TASK), ("act-unilateral", TASK)}
    for c in body["cells"]:
        mine = [stage_flags(t, PutCupBallTask.stage_names) for t in trials if t["variant"] == c["variant"]]
        for k in STAGE_KEYS:
            assert (c[k]["k"], c[k]["n"]) == (sum(f[k] for f in mine), 2), (c["variant"], k)
        assert c["s1"]["k"] >= c["s2"]["k"] >= c["s3"]["k"] >= c["total"]["k"]  # stages latch in order
        if PAPER_TEX.is_file():  # the paper's Put-Cup-Ball row, beside Bi-ACT's only
            assert c["paper"] == ({"s1": 100.0, "s2": 100.0, "s3": 100.0, "total": 100.0}
                                  if c["variant"] == "biact" else None)
    md = (out / "results.md").read_text()
    assert "Bi-ACT (w/ force, bilateral)" in md and "ACT (position, unilateral)" in md and "Wilson" in md
    assert "100/100/100/100" in md or not PAPER_TEX.is_file()
    assert "Start states seen" in md and "put_cup_ball.cup_x" in md and body["start_state_seen"]
    assert (out / "results.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    log = (out / "experiment.log").read_text()
    assert f"== {TASK}, training seed 0" in log

    # resume: a run stopped after its third trial records nothing, trains nothing and runs only the fourth
    done = {v: (out / TASK / "checkpoints" / v / "seed0" / "DONE.json").stat().st_mtime_ns
            for v in ("biact", "act-unilateral")}
    lines = (out / "test_trials.jsonl").read_text().splitlines()
    (out / "test_trials.jsonl").write_text("\n".join(lines[:3]) + "\n")
    capsys.readouterr()
    assert cli.run(_args(argv)) == 0
    text = capsys.readouterr().out
    assert "1 demonstrations recorded, nothing to do" in text and "checkpoints present, nothing to do" in text
    assert Ledger(out / TASK / "demos.jsonl").read() == demos
    assert {v: (out / TASK / "checkpoints" / v / "seed0" / "DONE.json").stat().st_mtime_ns
            for v in done} == done
    again = (out / "test_trials.jsonl").read_text().splitlines()
    assert again[:3] == lines[:3] and len(again) == 4
    redone, dropped = json.loads(again[3]), json.loads(lines[3])
    assert (redone["variant"], redone["seed"]) == (dropped["variant"], dropped["seed"])

    with pytest.raises(ConfigError, match="train_seeds"):
        cli.run(_args([*argv, "--train-seeds", "0"]))
    with pytest.raises(ConfigError, match="task"):
        cli.run(_args(["--preset", "smoke", "--task", "pick_place", "--out", str(out)]))
