"""Scripted bilateral teleoperation on real MuJoCo physics with the real PairController: the RFOB against the
world's true contact torque, force adaptivity by hardness, stage scoring, episode data and the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from biact.cli import main as biact_main
from biact.experiments.teleop import EpisodeResult, plot_hardness
from common.messages import JointStateBlock, decode, encode
from sim.objects import HARDNESS_CLASSES, get_object
from sim.robots import omx
from sim.tasks.metrics import rfob_error, steady_grasp_torque, true_grasp_torque


def test_rfob_matches_true_contact_torque_during_grasps(grasp_episodes) -> None:  # noqa: ANN001
    """Gripper joint: RMS(RFOB - true contact torque) <= 10 % of the true peak during the grasps of objects of
    at least three hardness classes, and never worse than 15 % on any object. (The softest grasp is the
    hardest case: its small torque sits closest to the gripper's static friction, which no observer can see.)
    """
    within: set[str] = set()
    errors = {}
    for obj, (ep, stages) in grasp_episodes.items():
        assert stages["pick"], obj
        rms, peak = rfob_error(ep)
        assert peak > 0.05, f"{obj}: no real grasp (true peak {peak:.3f} N*m)"
        errors[obj] = rms / peak
        if rms <= 0.10 * peak:
            within.add(get_object(obj).hardness)
    assert max(errors.values()) <= 0.15, errors
    assert float(np.median(list(errors.values()))) <= 0.10, errors
    assert len(within) >= 3, errors


def test_rfob_under_realistic_sensing_stays_a_force_signal(grasp_episodes_xm430) -> None:  # noqa: ANN001
    """With the XM430's current noise and lag and a plant whose K_t (±10 %) and friction (±30 %) are not the
    controller's, the RFOB is worse but still a force signal: the typical grasp within 10 % RMS of the true
    peak, none past 20 %; the steady squeeze biased by a few % typically, never by more than 35 % (the
    softest grasp, where static friction carries a large share of a small torque); and the operator still
    squeezes harder objects harder. docs/physics.md §2 has `biact bench rfob`'s table of each departure."""
    errors, bias, tau = {}, {}, {}
    for obj, (ep, stages) in grasp_episodes_xm430.items():
        assert stages["pick"], obj
        rms, peak = rfob_error(ep)
        errors[obj] = rms / peak
        tau[obj] = steady_grasp_torque(ep)
        bias[obj] = tau[obj] / true_grasp_torque(ep) - 1.0
    assert float(np.median(list(errors.values()))) <= 0.10 and max(errors.values()) <= 0.20, errors
    typical_bias = float(np.median(np.abs(list(bias.values()))))
    assert typical_bias <= 0.10 and max(map(abs, bias.values())) <= 0.35, bias
    assert tau["softball"] < tau["canele"] < tau["foam_ball"], tau


def test_steady_grasp_torque_rises_with_hardness(grasp_episodes, tmp_path: Path) -> None:  # noqa: ANN001
    """The paper's Fig. "Effect of Hardness": harder objects end up squeezed harder by the same operator."""
    by_class: dict[str, list[float]] = {}
    for obj, (ep, _) in grasp_episodes.items():
        tau = steady_grasp_torque(ep)
        assert np.isfinite(tau) and tau > 0.03, obj
        # The RFOB tells the truth, but for what the gripper's static friction holds: up to its Coulomb
        # torque of the squeeze can stand without any current, and no observer sees it.
        assert tau == pytest.approx(true_grasp_torque(ep), rel=0.15, abs=omx.FRICTIONLOSS), obj
        by_class.setdefault(get_object(obj).hardness, []).append(tau)
    med = {c: float(np.median(v)) for c, v in by_class.items()}
    order = [c for c in HARDNESS_CLASSES if c in med]
    assert order == list(HARDNESS_CLASSES)
    assert med["very_low"] < med["low"] < med["medium"], med
    assert min(med["high"], med["very_high"]) > med["low"], med
    # a clear rise, not a fixed figure: how much harder depends on the objects' stiffness (docs/physics.md)
    assert med["very_high"] > 1.5 * med["very_low"], med
    # the plot `biact sim teleop --plot-hardness` writes, from these episodes
    results = [EpisodeResult(object=o, hardness=get_object(o).hardness, seed=1, stages=s,
                             grasp_tau=steady_grasp_torque(e), grasp_tau_true=true_grasp_torque(e),
                             rfob_rms=0.0, rfob_peak=1.0, sim_s=e.duration_s, wall_s=0.0)
               for o, (e, s) in grasp_episodes.items()]
    png = tmp_path / "hardness.png"
    plot_hardness(results, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_episode_data_and_state_blocks(grasp_episodes) -> None:  # noqa: ANN001
    ep, stages = grasp_episodes["foam_ball"]
    assert stages == {"pick": True, "move": True, "place": True, "failed": False}
    t, j = ep.n_ticks, len(ep.joints)
    assert ep.joints == ["j1", "j2", "j3", "j4", "gripper"]
    assert 6_000 < t < 11_000  # an 8-10 s episode at 1 kHz
    for arm in (ep.leader, ep.follower):
        for name in ("pos", "vel", "tau", "i_cmd", "i_meas"):
            assert arm[name].shape == (t, j) and np.all(np.isfinite(arm[name]))
    assert np.all(np.diff(ep.tick) == 1) and np.all(np.diff(ep.t_ns) == 1_000_000)
    assert np.all(np.isfinite(ep.true_tau)) and np.abs(ep.true_tau[:, -1]).max() > 0.05  # the grasp, measured
    # the follower moved only through bilateral control, and it tracked the leader
    assert np.median(np.abs(ep.leader["pos"][:, :4] - ep.follower["pos"][:, :4])) < 0.01
    assert np.ptp(ep.follower["pos"][:, 0]) > 0.5  # it swung from the pick to the place area
    blocks = list(ep.state_blocks("sim", "arm"))
    assert sum(b.n for b in blocks) == t and blocks[0].first_tick == ep.tick[0]
    back = decode(encode(blocks[3]), JointStateBlock)
    np.testing.assert_array_equal(back.follower.tau, ep.follower["tau"][30:40])
    assert ep.meta["object"] == "foam_ball" and "carry" in ep.meta["phases"]


def test_episode_camera_frames_become_camera_messages() -> None:
    import cv2

    from sim.episode import EpisodeBuffer

    buf = EpisodeBuffer(["j1"], 4)
    img = np.zeros((36, 64, 3), np.uint8)
    img[:, :32] = (255, 0, 0)
    buf.add_frame("overhead", 10_000_000, img)
    ep = buf.finish()
    (frame,) = ep.camera_frames("sim")
    back = decode(encode(frame))
    got = (back.camera, back.encoding, back.width, back.height, back.t_ns)
    assert got == ("overhead", "jpeg", 64, 36, 10**7)
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(back.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert rgb[18, 10, 0] > 200 and rgb[18, 50, 0] < 40


def test_dropping_outside_the_place_area_fails() -> None:
    from biact.experiments.sim_session import SimSession, sim_rig_config

    def halfway(session) -> None:  # noqa: ANN001
        # the operator carries the ball only half-way and lets go there, between the two areas
        task, world = session.task, session.world
        target = (task.pick_center + task.place_center) / 2
        session.sim.operator.plan(task.object_position(world), 0.0, target,
                                  world.joint_positions(f"{session.arm}_leader"), np.random.default_rng(2))

    session = SimSession(sim_rig_config(pace="realtime"), object_name="foam_ball")
    try:
        run = session.teleop_episode("halfway", 2, after_reset=halfway)
        stages = run.stages
        assert stages["pick"] and not stages["move"] and not stages["place"]
        assert stages["failed"] and run.failure == "dropped outside the place area"
        assert session.task.state.reason == "dropped outside the place area"
    finally:
        session.close()


def test_cli_teleop_writes_video_and_prints_stages(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    import cv2

    video = tmp_path / "teleop.mp4"
    rc = biact_main(["sim", "teleop", "--object", "softball", "--episodes", "1", "--seed", "4",
                     "--video", str(video), "--fps", "10"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "Pick #1" in out and "success (all three stages): 1/1" in out
    cap = cv2.VideoCapture(str(video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (360, 640, 3) and n >= 60


def test_cli_rejects_an_unknown_object(capsys) -> None:  # noqa: ANN001
    rc = biact_main(["sim", "teleop", "--object", "brick"])
    assert rc == 2
    assert "unknown object 'brick'" in capsys.readouterr().err


def test_the_scripted_task_stays_clear_of_the_self_collision_keepout(grasp_episodes) -> None:  # noqa: ANN001
    """The keep-out must not cut into the workspace the task uses: every pose the scripted operator's
    episodes visit, leader and follower, lies outside the keep-out planes' soft walls (where the limiter
    changes nothing)."""
    from services.arm_driver.control import load_robot_config

    robot = load_robot_config("omx")
    normals, offsets = robot.keepout_planes()
    assert len(offsets)
    nearest = min(float((offsets - ep.leader["pos"] @ normals.T).min()) for ep, _ in grasp_episodes.values())
    nearest = min(nearest, *(float((offsets - ep.follower["pos"] @ normals.T).min())
                            for ep, _ in grasp_episodes.values()))
    print(f"nearest approach of the scripted episodes to a keep-out plane: {nearest:.3f} rad")
    assert nearest > robot.walls.margin, f"the task reaches {nearest:.3f} rad from a keep-out plane"
