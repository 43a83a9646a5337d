"""`biact eval` against real MuJoCo physics, the real arm-driver tick and real (tiny) checkpoints."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import cv2
import numpy as np
import pytest

from biact.experiments import evaluate as ev
from common.errors import BiactError
from policy_server.synthetic import make_episodes
from policy_server.train import TrainConfig, train
from sim.tasks.pick_place import STAGES

ARM = "main"
# Fidelity tolerance of the replay check: the follower driven by the teleop leader served as 10 ms chunks
# (linearly interpolated, blended at takeover) must stay within these of the teleop follower, per joint.
# Measured: RMS 1-2 mrad, max 6 mrad (bilateral); position-only max 15 mrad on the gripper.
REPLAY_RMS_RAD = 0.01
REPLAY_MAX_RAD = 0.03


def _cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    ev.add_arguments(parser)
    return parser.parse_args(argv)


def test_collected_episode_is_a_real_recording(teleop_files, teleop_episodes) -> None:
    c = teleop_files[0]
    assert c.stages["pick"] and c.stages["move"] and c.stages["place"], "the demonstration itself succeeded"
    assert len(teleop_episodes) == 10  # DABI: 10 phases of the one file
    e = teleop_episodes[0]
    assert e.arms == [ARM] and e.joints == [f"{ARM}/{j}" for j in ("j1", "j2", "j3", "j4", "gripper")]
    assert sorted(e.images) == ["gripper", "overhead"]
    assert len(e) > 600  # ~7 s at 100 Hz
    assert np.abs(e.follower[:, 2, -1]).max() > 0.05  # the grasp shows in the follower's gripper torque


def test_eval_cli_compares_checkpoints_and_writes_table_json_png(ckpt_biact, ckpt_noforce, tmp_path,
                                                                 capsys) -> None:
    out = tmp_path / "eval"
    args = _cli(["--checkpoint", str(ckpt_biact), str(ckpt_noforce), "--labels", "biact", "noforce",
                 "--objects", "foam_ball", "--episodes", "1", "--max-s", "1.5", "--out", str(out),
                 "--render-size", "72x128", "--video", "--deployment", "deploy/sim.toml", "--rig", "omx"])
    assert ev.run(args) == 0
    text = capsys.readouterr().out
    for label in ("Pick #1", "Move #2", "Place #3", "Total", "biact (biact)", "noforce (biact-noforce)"):
        assert label in text
    body = json.loads((out / "results.json").read_text())
    assert [c["variant"] for c in body["checkpoints"]] == ["biact", "biact-noforce"]
    assert body["settings"]["lockstep"] is True
    eps = {e["checkpoint"]: e for e in body["episodes"]}
    assert set(eps) == {"biact", "noforce"}
    for e in eps.values():
        assert list(e["stages"]) == list(STAGES)
        assert all(isinstance(v, bool) for v in e["stages"].values())
        assert e["object"] == "foam_ball" and e["seen"] is True
        assert e["inferences"] >= 10 and e["chunks_rejected"] == {}
        assert abs(e["sim_s"] - 1.5) < 0.02  # ran to the time limit (nothing latched in 1.5 s)
    # the full variant ran the bilateral follower law, the position-only one the driver's position law
    assert eps["biact"]["law"] == "bilateral" and eps["biact"]["pos_only_ticks"] == 0
    assert eps["biact"]["bilateral_ticks"] > 0.9 * 1500
    assert eps["noforce"]["law"] == "position" and eps["noforce"]["bilateral_ticks"] == 0
    assert eps["noforce"]["pos_only_ticks"] > 0.9 * 1500
    rows = {(r["checkpoint"], r["object"]): r for r in body["summary"]}
    assert rows[("biact", "foam_ball")]["n"] == 1
    png = (out / "success.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert body["settings"]["chunks"]["blend_s"] == 0.05  # read from deploy/sim.toml's rig
    videos = sorted((out / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["biact_foam_ball_seed1000.mp4", "noforce_foam_ball_seed1000.mp4"]
    cap = cv2.VideoCapture(str(videos[0]))
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert frames == 38  # one frame every 40 ticks of the 1.5 s episode
    assert eps["biact"]["video"] == str(videos[0])


def test_replay_of_the_teleop_leader_reaches_the_teleop_stages() -> None:
    """The perfect policy: the teleop episode's leader trajectory, served as chunks through the same path
    (encode/decode, check_chunk, ChunkExecutor, PairController in autonomous mode), reproduces the teleop
    follower within the named tolerance and reaches the same stages."""
    ep, teleop_stages = ev.teleop_episode("pick_place", "foam_ball", 0, ARM)
    assert all(teleop_stages[s] for s in STAGES)
    rig = ev.EvalRig("pick_place", "foam_ball", ARM)
    try:
        for pos_only in (False, True):
            trace: dict[str, list] = {}
            r = rig.run_episode(ev.ReplayPolicy(ep, ARM, pos_only=pos_only), 0, label="replay", trace=trace,
                                max_s=ep.duration_s + 1.0)
            assert r.stages == {s: teleop_stages[s] for s in STAGES}, (pos_only, r.failure)
            assert r.law == ("position" if pos_only else "bilateral")
            fp = np.array(trace["follower_pos"])
            n = min(len(fp), ep.n_ticks)
            err = fp[:n] - ep.follower["pos"][:n]
            rms, peak = np.sqrt((err**2).mean(axis=0)), np.abs(err).max(axis=0)
            assert (rms < REPLAY_RMS_RAD).all(), (pos_only, rms)
            assert (peak < REPLAY_MAX_RAD).all(), (pos_only, peak)
            assert r.chunks_rejected == {} and r.watchdog_holds == 0
    finally:
        rig.close()


class _Slow:
    """A policy that answers the same as the one it wraps, late."""

    def __init__(self, inner, delay_s: float) -> None:  # noqa: ANN001
        self.inner, self.delay_s = inner, delay_s
        self.cfg, self.fields, self.model_id = inner.cfg, inner.fields, inner.model_id

    def check(self, obs):  # noqa: ANN001, ANN201
        return self.inner.check(obs)

    def predict(self, obs):  # noqa: ANN001, ANN201
        time.sleep(self.delay_s)
        return self.inner.predict(obs)


def test_lockstep_a_slow_policy_gives_the_same_episode(ckpt_biact) -> None:
    runner = ev.load_runner(ckpt_biact)
    rig = ev.EvalRig("pick_place", "foam_ball", ARM, render_size=(72, 128))
    try:
        runs = []
        for policy in (runner, _Slow(runner, 0.02)):
            trace: dict[str, list] = {}
            r = rig.run_episode(policy, 3, label="x", max_s=0.8, trace=trace)
            runs.append((r, np.array(trace["follower_pos"])))
    finally:
        rig.close()
    (fast, fast_pos), (slow, slow_pos) = runs
    # the slow one really was slow (each call sleeps 20 ms: a floor whatever the machine's load)...
    assert slow.inferences > 5 and slow.policy_s >= 0.02 * slow.inferences
    assert slow.inferences == fast.inferences
    np.testing.assert_array_equal(fast_pos, slow_pos)  # ...and the world did not notice
    assert fast.stages == slow.stages


def test_a_checkpoint_for_another_robot_is_refused(tmp_path) -> None:
    eps = make_episodes(2, steps=30, joints_per_arm=7, image_size=(32, 56))  # a 7-joint arm
    ckpt = train(TrainConfig(data=eps, out=tmp_path / "seven", preset="tiny", steps=1, image_size=(32, 56),
                             progress=False, val_fraction=0.5, overrides={"chunk_size": 5}))
    with pytest.raises(BiactError, match=r"trained on joints .* \(7\), this robot has .* \(5\): wrong robot"):
        ev.evaluate([str(ckpt)], ["foam_ball"], 1, progress=False)
    eps = make_episodes(2, steps=30, joints_per_arm=5, image_size=(32, 56))  # 5 joints, cameras top/wrist
    eps = [dataclasses.replace(e, joints=[f"main/{j}" for j in ("j1", "j2", "j3", "j4", "gripper")])
           for e in eps]
    ckpt = train(TrainConfig(data=eps, out=tmp_path / "cams", preset="tiny", steps=1, image_size=(32, 56),
                             progress=False, val_fraction=0.5, overrides={"chunk_size": 5}))
    with pytest.raises(BiactError, match=r"cameras \['top', 'wrist'\] are not in the sim scene"):
        ev.evaluate([str(ckpt)], ["foam_ball"], 1, progress=False)
    with pytest.raises(BiactError, match="not a checkpoint folder"):
        ev.evaluate([str(tmp_path / "nothing")], ["foam_ball"], 1, progress=False)


def test_unknown_object_or_wrong_aspect_is_refused_before_any_episode(ckpt_biact) -> None:
    with pytest.raises(BiactError, match="unknown object 'teapot'"):
        ev.evaluate([str(ckpt_biact)], ["teapot"], 1, progress=False)
    with pytest.raises(BiactError, match=r"--render-size 480x640 has another aspect ratio"):
        ev.evaluate([str(ckpt_biact)], ["foam_ball"], 1, render_size=(480, 640), progress=False)


def test_force_first_gripper_keeps_the_grip_when_the_predicted_angle_is_off(tmp_path) -> None:
    """A model's angle error at the grasp, emulated: the teleop leader served as chunks with its gripper angle
    0.1 rad more open while the hand is closed (the predicted torque untouched). The plain autonomous law
    couples position at J_n/2*Kp (~1.7 N*m/rad on this gripper), so the squeeze follows the wrong angle; the
    force-first law (auto_band, auto_soft on the gripper) keeps most of the predicted squeeze. Measured on
    seed 0: true grip 0.28 N*m unperturbed; perturbed 0.05 (plain) vs 0.16 (band 0.06 rad, soft 0.2)."""
    from pathlib import Path

    from services.arm_driver.control import load_robot_config

    text = Path(load_robot_config("omx").source).read_text()
    ff = tmp_path / "omx_force_first.toml"
    ff.write_text(text.replace("[joints.gripper]\n", "[joints.gripper]\nauto_band = 0.06\nauto_soft = 0.2\n"))
    ep, _ = ev.teleop_episode("pick_place", "foam_ball", 0, ARM)

    def grip(robot_config: str | None, offset: float) -> float:
        rig = ev.EvalRig("pick_place", "foam_ball", ARM, robot_config=robot_config, render_size=(72, 128))
        try:
            pol = ev.ReplayPolicy(ep, ARM)
            closed = pol._rows[:, 0, -1] < 0.2  # the leader's gripper shut on the ball (open is ~0.42 rad)
            pol._rows[closed, 0, -1] += offset
            r = rig.run_episode(pol, 0, label="perturbed", max_s=ep.duration_s + 1.0)
            assert r.stages["pick"], r.failure
            return -r.grip_tau_true  # the contact torque is negative while squeezing
        finally:
            rig.close()

    exact = grip(None, 0.0)
    plain, force_first = grip(None, 0.1), grip(str(ff), 0.1)
    assert exact > 0.15
    assert plain < 0.3 * exact, (plain, exact)
    assert force_first > 0.4 * exact and force_first > 2.0 * plain, (force_first, plain, exact)


def test_recurrent_lstm_runs_closed_loop_in_lockstep(ckpt_lstm, tmp_path) -> None:
    """The closed-loop LSTM in `biact eval`: one step (one chunk) per 10 ms of sim time, its hidden state
    started afresh once per episode (at the switch to autonomous, the policy server's rule), the bilateral
    law executing its rows; the same episode twice is the same episode."""
    runner = ev.load_runner(ckpt_lstm)
    assert runner.recurrent and runner.meta["execution"]["replan_s"] == pytest.approx(0.01)
    cfg = ev.execution_for(runner.meta)
    assert cfg.schedule.replan_s == pytest.approx(0.01) and cfg.blend_s == 0.0 and cfg.ensemble_m < 0
    rig = ev.EvalRig("pick_place", "foam_ball", ARM, render_size=(72, 128), chunk_cfg=cfg)
    try:
        traces = [{}, {}]
        results = [rig.run_episode(runner, 1000, label="lstm", max_s=1.0, trace=traces[i]) for i in range(2)]
    finally:
        rig.close()
    for r in results:
        assert r.recurrent_resets == 1
        assert 95 <= r.inferences <= 101  # a step per replan over max_s (the first pause comes one block in)
        assert r.law == "bilateral" and r.watchdog_holds == 0
        # a model trained for 3 steps may now and then predict a leader velocity past the joint's limit: the
        # driver refusing that one-row chunk is its safety rule at work; anything else refused is a bug
        assert set(r.chunks_rejected) <= {"vel_out_of_limits", "tau_out_of_limits"}, r.chunks_rejected
        assert sum(r.chunks_rejected.values()) <= 0.03 * r.inferences, r.chunks_rejected
        assert r.bilateral_ticks > 0.9 * 1000
    a, b = (np.array(t["follower_pos"]) for t in traces)
    np.testing.assert_allclose(a, b, atol=1e-9)  # lockstep: the same observations, the same episode
    # a schedule that would step it at another rate is refused before any episode runs
    from common.chunk_schedule import ChunkSchedule

    with pytest.raises(BiactError, match="recurrent"):
        ev.execution_for(runner.meta, schedule=ChunkSchedule(replan_s=0.1))


def _perturbed_replay(ep, chunk_cfg, perturb) -> tuple:  # noqa: ANN001
    """The teleop leader of `ep` served as chunks, its rows [T, field, J] changed in place by perturb, run
    with chunk_cfg: (the episode result, the follower's angles per tick)."""
    rig = ev.EvalRig("pick_place", "foam_ball", ARM, render_size=(72, 128), chunk_cfg=chunk_cfg)
    try:
        pol = ev.ReplayPolicy(ep, ARM)
        perturb(pol._rows)
        trace: dict[str, list] = {}
        r = rig.run_episode(pol, 0, label=perturb.__name__, trace=trace, max_s=ep.duration_s + 1.0)
    finally:
        rig.close()
    assert r.law == "bilateral" and r.chunks_rejected == {}
    return r, np.array(trace["follower_pos"])


def test_path_velocity_keeps_the_follower_on_the_angles_when_the_velocity_rows_are_too_slow() -> None:
    """A model's velocity rows regressed on their own, emulated: the teleop leader served as chunks with its
    velocity rows at a quarter of their recorded value (a tiny Bi-ACT's come out at a fifth to a half of its
    own path's speed), angles and torques untouched. The follower law's K_d*(v_ref - v) then brakes every
    motion, and the follower falls off the angles it was served; with path_velocity the law gets the
    angles' derivative, and the follower tracks the teleop follower as the unperturbed replay does."""
    from services.arm_driver.config import ChunkConfig

    ep, _ = ev.teleop_episode("pick_place", "foam_ball", 0, ARM)
    rms: dict[bool, np.ndarray] = {}
    for path_velocity in (False, True):
        def slow(rows: np.ndarray) -> None:
            rows[:, 1, :] *= 0.25

        _, fp = _perturbed_replay(ep, ChunkConfig(path_velocity=path_velocity), slow)
        n = min(len(fp), ep.n_ticks)
        rms[path_velocity] = np.sqrt(((fp[:n] - ep.follower["pos"][:n]) ** 2).mean(axis=0))
    # every joint falls off the teleop follower by more than the replay tolerance, and path_velocity
    # brings all of them back inside it
    assert (rms[True] < REPLAY_RMS_RAD).all(), rms[True]
    assert rms[False].min() > REPLAY_RMS_RAD, rms[False]


def test_force_on_the_gripper_only_keeps_the_arm_on_the_angles_when_the_arm_torque_rows_are_off() -> None:
    """A model's arm torque rows regressed with an error, emulated: the teleop leader served as chunks with
    0.15 N*m added to every arm joint's torque row (the gripper's untouched). Under the 4ch law on every joint
    the force channel Kf/2*(tau^ + tau_f) answers that error, and the follower's arm settles off the angles it
    was served; with force on the gripper only (ChunkConfig force_joints), the arm runs the position law on
    the angles and tracks them, while the gripper still runs the 4ch law: the grasp holds with a contact
    torque near the teleop follower's, and the episode succeeds."""
    from services.arm_driver.config import ChunkConfig

    ep, _ = ev.teleop_episode("pick_place", "foam_ball", 0, ARM)
    rms: dict[tuple, np.ndarray] = {}
    grip: dict[tuple, float] = {}
    for force_joints in ((), ("gripper",)):
        def arm_tau_bias(rows: np.ndarray) -> None:
            rows[:, 2, :4] += 0.15

        r, fp = _perturbed_replay(ep, ChunkConfig(force_joints=force_joints), arm_tau_bias)
        n = min(len(fp), ep.n_ticks)
        rms[force_joints] = np.sqrt(((fp[:n] - ep.leader["pos"][:n]) ** 2).mean(axis=0))
        grip[force_joints] = abs(r.grip_tau_true)
        if force_joints:
            assert r.success, r.failure
    arm = slice(0, 4)
    assert (rms[("gripper",)][arm] < REPLAY_RMS_RAD).all(), rms[("gripper",)]
    assert rms[()][arm].max() > REPLAY_RMS_RAD, rms[()]
    teleop_tau = np.abs(ep.follower["tau"][:, -1])
    teleop_grip = float(np.median(teleop_tau[teleop_tau > 0.05]))  # the teleop follower's, while it squeezed
    assert 0.7 * teleop_grip < grip[("gripper",)] < 1.3 * teleop_grip, (grip, teleop_grip)
