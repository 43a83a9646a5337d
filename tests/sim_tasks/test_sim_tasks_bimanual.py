"""ALPHA-alpha's bimanual tasks (issue 14) with real MuJoCo, through the arm driver's own rig and tick: the
closed-form IK against the model, seeded start states, and for each task a scripted success plus a planted
failure scored by the task's stage detector (a dropped ball, a crushed egg, a cap never turned)."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from biact.experiments.sim_session import SimSession, sim_rig_config
from sim.kinematics.alpha import AlphaKinematics
from sim.operators.bimanual import Move
from sim.operators.setup import make_sim_world, reset_episode
from sim.robots import alpha
from sim.tasks import BIMANUAL_TASKS
from sim.tasks.bimanual import EGG


def test_alpha_ik_puts_the_grip_centre_where_asked() -> None:
    scene = alpha.build_scene()
    m = scene.spec.compile()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    solved = 0
    for pair in ("left", "right"):
        kin = AlphaKinematics(tuple(scene.follower_base[pair]))
        site = m.site(f"{pair}_follower_grip_center").id
        for _ in range(100):
            p = kin.to_world(
                np.array([rng.uniform(0.12, 0.3), rng.uniform(-0.15, 0.15), rng.uniform(0.02, 0.15)])
            )
            pitch, roll = rng.uniform(0.5, np.pi / 2), rng.uniform(-1.5, 1.5)
            q = kin.ik(p, pitch, roll)
            if q is None:
                continue
            for i, j in enumerate(("j1", "j2", "j3", "j4", "j5", "j6")):
                d.qpos[m.jnt_qposadr[m.joint(f"{pair}_follower_{j}").id]] = q[i]
            mujoco.mj_kinematics(m, d)
            assert np.linalg.norm(d.site_xpos[site] - p) < 1e-9
            x_axis = d.site_xmat[site].reshape(3, 3)[:, 0]  # the hand's axis
            assert np.arcsin(-x_axis[2]) == pytest.approx(pitch, abs=1e-9)
            back, pitch_back, roll_back = kin.fk(q)
            assert np.allclose(back, p) and pitch_back == pytest.approx(pitch) and roll_back == roll
            solved += 1
    assert solved > 100  # most of that box is in reach


@pytest.mark.parametrize("task", BIMANUAL_TASKS)
def test_start_states_are_seeded_spread_and_at_rest(task: str) -> None:
    s = make_sim_world("alpha", ("left", "right"), task)
    starts = []
    for seed in range(4):
        reset_episode(s, seed)
        w = s.world
        starts.append(tuple(s.task.start.values()))
        # nothing starts pushed into anything (the objects rest on their supports), and no stage is done
        assert all(w.data.contact[i].dist > -1.5e-3 for i in range(w.data.ncon))
        assert not any(s.task.stages(w).values())
        assert s.operator is not None and s.operator.duration > 5.0
    assert len(set(starts)) == 4
    reset_episode(s, 2)
    assert tuple(s.task.start.values()) == starts[2]  # the same seed, the same start


def _session(task: str) -> SimSession:
    return SimSession(sim_rig_config("alpha", task, pace="realtime"))


def _edit(name: str, pair: str, move: Move):  # noqa: ANN202
    """An after_reset hook that gives one hand another move in the steps whose name starts with `name`."""

    def hook(session: SimSession) -> None:
        for step in session.sim.setup.operator.steps:
            if step.name.startswith(name):
                step.moves[pair] = move
                step.look = None  # the person does what the test says, whatever they see

    return hook


@pytest.mark.slow
def test_put_cup_ball_scripted_success_and_a_dropped_ball() -> None:
    session = _session("put_cup_ball")
    try:
        ok = session.teleop_episode("ok", 3, max_s=25)
        assert ok.success, (ok.stages, ok.failure)
        # the ball is in the cup, in the place area, and nobody holds either
        t, d = session.task, session.world.data
        assert np.hypot(*(t.ball.com(d)[:2] - t.cup.pos(d)[:2])) < 0.018
        # planted failure: the right hand lets the ball go while the cup is carried
        drop = session.teleop_episode(
            "drop", 4, max_s=25, after_reset=_edit("carry_cup", "right", Move(grip="release", width=0.05))
        )
        assert drop.stages["pick"] and not drop.stages["place_move"] and drop.stages["failed"]
        assert drop.failure == "dropped the ball"
    finally:
        session.close()


@pytest.mark.slow
def test_eggs_held_at_the_scripted_torque_survive_and_a_hard_squeeze_breaks_one() -> None:
    limit = EGG.damage.break_force_n
    session = _session("egg_handling")
    try:
        ok = session.teleop_episode("ok", 5, max_s=25)
        assert ok.success, (ok.stages, ok.failure)
        for side in ("left", "right"):
            assert ok.physics[f"egg_{side}.damage"] == ""
            assert 1.0 < ok.physics[f"egg_{side}.peak_grip_force_n"] < limit  # held, and under the limit
            assert ok.physics[f"egg_{side}.held_s"] > 2.0

        def squeeze(s: SimSession) -> None:
            # the left hand never feels "enough" and squeezes as hard as it can: a careless person
            op = s.sim.setup.operator
            op.params = dataclasses.replace(op.params, kp=op.params.kp[:6] + (4.0,))
            _edit("close", "left", Move(grip="close", threshold=10.0))(s)

        crushed = session.teleop_episode("crush", 5, max_s=25, after_reset=squeeze)
        assert crushed.stages["failed"] and not crushed.stages["pick"]
        assert crushed.failure.startswith("egg_left: broken: ")
        force = float(crushed.failure.split("broken: ")[1].split(" N")[0])
        assert force > limit
        assert crushed.physics["egg_left.damage"] == "broken"
        assert crushed.physics["egg_right.damage"] == ""  # the careful hand's egg is whole
    finally:
        session.close()


@pytest.mark.slow
def test_open_cap_handover_keeps_the_bottle_and_a_cap_never_turned_is_not_open() -> None:
    from sim.tasks.open_cap import OFF_ANGLE

    session = _session("open_cap")
    try:
        ok = session.teleop_episode("ok", 6, max_s=40)
        assert ok.success, (ok.stages, ok.failure)
        assert ok.physics["cap.angle_rad"] >= OFF_ANGLE
        assert ok.physics["cap.peak_torque_nm"] > 0.03  # the thread resisted, the left hand held against it
        assert ok.physics["bottle_left.held_s"] > 4.0
        # planted failure: the right hand grips the cap but never turns it
        stuck = session.teleop_episode(
            "stuck", 7, max_s=40, after_reset=_edit("turn_", "right", Move(grip="hold"))
        )
        assert stuck.stages["grasp"] and stuck.stages["handover"]
        assert not stuck.stages["open"] and not stuck.stages["failed"]
        assert stuck.physics["cap.angle_rad"] < 0.3
        # the handover kept the bottle: never down in no hand ("failed" would say so), in the left hand to the
        # end, held there for most of the episode
        t, w = session.task, session.world
        assert t.held_by(t.touching(w, t.bottle.body), "left")
        assert stuck.physics["bottle_left.held_s"] > 10.0
    finally:
        session.close()


def test_both_hands_let_go_when_one_pair_leaves_teleop() -> None:
    """One arm driver runs both pairs and hosts the two-handed operator: while both pairs teleoperate both
    leaders feel a hand; a Command that takes one pair to hold makes the person let go with both hands."""
    from common.messages import Command

    session = _session("put_cup_ball")
    try:
        session._start("ep", {"seed": 0, "mode": "teleop"})
        session.run(max_ticks=400)  # the hands open the grippers and start the approach
        world, ctrl = session.world, session.world.data.ctrl
        hands = {p: world._hand_act[f"{p}_leader"] for p in ("left", "right")}
        assert all(np.abs(ctrl[h]).max() > 1e-3 for h in hands.values())
        assert [p.mode for p in session.driver.pairs] == ["teleop", "teleop"]
        session.driver.submit_command(Command(t_ns=session.rig.now_ns(), rig=session.driver.rig, mode="hold",
                                              arms=["left"], reason="test"))
        session.run(max_ticks=20)
        assert [p.mode for p in session.driver.pairs] == ["hold", "teleop"]
        assert all(np.abs(ctrl[h]).max() == 0.0 for h in hands.values())
    finally:
        session.close()
