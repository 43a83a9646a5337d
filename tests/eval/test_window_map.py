"""`biact experiment window` end to end at a tiny size: one object, one seed, two offsets, both laws. It
prints the two maps, writes the JSON and the plot, keeps every point's physics, and resumes instead of
re-running. And the commanded width itself, on a synthetic demonstration."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from biact.cli import main as biact_main
from biact.experiments.unimanual.presets import PROTOCOL_START_JITTER


def test_window_prints_plots_and_resumes(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "window"
    argv = ["experiment", "window", "--objects", "table_tennis_ball", "--seeds", "1", "--offsets=-3,-1",
            "--out", str(out)]
    assert biact_main(argv) == 0
    text = capsys.readouterr().out
    assert "position: success %" in text and "bilateral: success %" in text and "table_tennis_ball" in text
    body = json.loads((out / "window.json").read_text())
    assert body["offsets_mm"] == [-3.0, -1.0] and len(body["points"]) == 4
    assert (out / "window.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    by = {(p["mode"], p["offset_mm"]): p for p in body["points"]}
    crushing = by[("position", -3.0)]  # 1.5 mm per finger into a 26 kN/m shell: far past its 16 N
    assert not crushing["success"] and crushing["cause"] == "broken", crushing["failure"]
    for p in body["points"]:
        assert {"peak_grip_force_n", "mean_grip_force_n", "slip_mm", "damage"} <= set(p["physics"])
    assert np.isfinite(body["maps"]["bilateral"]["table_tennis_ball"]).all()
    # a second run finds every point in the journal and simulates nothing
    lines = (out / "window.jsonl").read_text().splitlines()
    assert biact_main(argv) == 0
    assert (out / "window.jsonl").read_text().splitlines() == lines
    assert "4 episodes" in capsys.readouterr().out
    # the map is read on the unimanual experiment's start spread, and a journal's points of another spread
    # are neither reused nor mixed in
    assert body["start_jitter_m"] == PROTOCOL_START_JITTER
    assert all(p["start_jitter_m"] == PROTOCOL_START_JITTER for p in body["points"])
    narrow = argv[:-2] + ["--modes", "position", "--offsets=-3", "--start-jitter-mm", "15", "--out", str(out)]
    assert biact_main(narrow) == 0
    assert len((out / "window.jsonl").read_text().splitlines()) == len(lines) + 1  # simulated afresh
    body = json.loads((out / "window.json").read_text())
    assert body["start_jitter_m"] == 0.015 and [p["start_jitter_m"] for p in body["points"]] == [0.015]
    assert biact_main(argv + ["--start-jitter-mm", "40"]) == 2
    assert "field 'start_jitter_mm': 40 mm (allowed: 0 to 35 mm" in capsys.readouterr().err


def test_the_commanded_width_replaces_the_grip_only_while_the_hand_holds() -> None:
    """A synthetic demonstration: the gripper opens to 0.6 rad, closes to 0.1 over the close phase, holds,
    then opens again. The commanded width replaces the hold exactly and blends in and out with the closing."""
    from biact.experiments.window import commanded_width_episode, held_torque, touch_angle
    from sim.episode import EpisodeBuffer

    n, joints = 4000, ["j1", "j2", "j3", "j4", "gripper"]
    t = np.arange(n) * 1e-3
    g = np.interp(t, [0.0, 1.0, 1.5, 3.0, 3.5, 4.0], [0.6, 0.6, 0.1, 0.1, 0.6, 0.6])
    buf = EpisodeBuffer(joints, n)
    for k in range(n):
        sig = {s: np.zeros(5) for s in ("pos", "vel", "tau", "i_cmd", "i_meas")}
        sig["pos"][4], sig["tau"][4] = g[k], 0.2 if 1.5 <= t[k] < 3.0 else 0.0
        buf.append(k, k * 1_000_000, sig, sig)
    demo = buf.finish(meta={"phases": {"close": [1.0, 1.5], "release": [3.0, 3.5]},
                            "physics": {"first_touch_s": 1.4}})
    touch = touch_angle(demo)
    assert touch == pytest.approx(np.interp(1.4, t, g), abs=1e-3)
    ep = commanded_width_episode(demo, -2e-3)  # 2 mm narrower: each finger 1 mm, 0.05 motor rad
    cmd = ep.leader["pos"][:, 4]
    hold = (t >= 1.5) & (t < 3.0)
    np.testing.assert_allclose(cmd[hold], touch - 0.05, atol=1e-9)
    np.testing.assert_allclose(cmd[t < 1.0], g[t < 1.0])  # open: the demonstration's
    np.testing.assert_allclose(cmd[t > 3.6], g[t > 3.6])
    assert np.all(np.abs(np.diff(cmd)) < 0.01)  # blended, no step
    np.testing.assert_array_equal(ep.leader["tau"], demo.leader["tau"])  # the demonstration's torque
    assert held_torque(demo) == pytest.approx(0.2)
