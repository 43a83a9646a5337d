"""The driver core in-process on a real MuJoCo world: the sim episode lifecycle with the scripted operator,
faults that estop, the chunk gate and the state-block accumulator. No Zenoh here (test_driver_service has
it)."""

from __future__ import annotations

import dataclasses
import queue

import numpy as np
import pytest

from common.messages import ActionChunk, Command, EpisodeEvent
from services.arm_driver.chunk_executor import TimedChunk
from services.arm_driver.config import load_driver_config
from services.arm_driver.safety import ArmLimits, check_chunk
from services.arm_driver.service import ArmDriverService
from services.arm_driver.state_block import StateBlockAccumulator
from tests.arm_driver.conftest import driver_toml


@pytest.fixture
def service(tmp_path):  # noqa: ANN001, ANN201
    cfg = load_driver_config(driver_toml(tmp_path / "d.toml", pace="realtime"), "omx")  # run_ticks is unpaced
    s = ArmDriverService.build(cfg)
    for p in s.driver.pairs:
        s.driver.set_mode(p, "idle")
    yield s
    s.close()


def run_ticks(s: ArmDriverService, n: int) -> list[EpisodeEvent]:
    """Drive the loop unpaced, recycling state blocks; return the episode marks the driver emitted."""
    d = s.driver
    marks = []
    for _ in range(n):
        s.rig.tick(s.rig.now_ns())
        while not d.out.empty():
            item = d.out.get()
            if hasattr(item, "arm_index"):
                d.pairs[item.arm_index].block.release(item)
            elif isinstance(item, EpisodeEvent):
                marks.append(item)
    return marks


def test_sim_episode_lifecycle_with_the_scripted_operator(service) -> None:  # noqa: ANN001
    d, b = service.driver, service.backend
    b.submit_event(
        EpisodeEvent(
            rig="omx",
            event="start",
            episode="ep1",
            task="pick_place",
            meta={"seed": 3, "object": "foam_ball"},
        )
    )
    marks = run_ticks(service, 2)
    p = d.pairs[0]
    assert p.mode == "teleop" and b.episode == "ep1"
    start = p.fp.copy()
    marks += run_ticks(service, 10_000)
    assert np.abs(p.fp - start).max() > 0.2  # the hand moved the leader, the follower followed
    b.submit_event(EpisodeEvent(rig="omx", event="stop", episode="ep1", task="pick_place"))
    marks += run_ticks(service, 10)  # events apply on the next state-block boundary
    assert p.mode == "hold" and b.episode is None
    metas = [m.meta for m in marks]
    assert all(m.event == "mark" and m.episode == "ep1" for m in marks)
    # first the tick where the reset world begins (readers start the episode's data there)
    assert metas[0]["reset"] == 1 and 0 <= metas[0]["tick"] <= d.tick
    final = metas[-1]
    assert final["final"] == 1 and final["object"] == "foam_ball"
    # every stage the final mark reports was also marked when it latched, in order
    latched = [m["stage"] for m in metas if "stage" in m]
    assert latched == [s for s in ("pick", "move", "place") if final[s]]
    assert final["success"] == int(latched == ["pick", "move", "place"])
    assert any(m.get("operator_done") for m in metas)


def test_episode_with_another_object_rebuilds_the_world_and_a_bad_one_is_refused(service) -> None:  # noqa: ANN001
    d, b = service.driver, service.backend
    old_hash = b.model_hash
    b.submit_event(
        EpisodeEvent(
            rig="omx",
            event="start",
            episode="e2",
            meta={"seed": 1, "object": "softball", "mode": "autonomous"},
        )
    )
    run_ticks(service, 5)
    assert b.object_name == "softball" and b.model_hash != old_hash
    assert d.pairs[0].mode == "autonomous" and d.pairs[0].law == "hold"  # no chunk yet: hold
    b.submit_event(EpisodeEvent(rig="omx", event="start", episode="e3", meta={"object": "no_such_thing"}))
    marks = run_ticks(service, 10)  # events apply on the next state-block boundary
    assert b.object_name == "softball"
    assert any(m.meta.get("rejected") for m in marks)


def test_bus_fault_estops_and_turns_torque_off(service) -> None:  # noqa: ANN001
    d = service.driver
    p = d.pairs[0]
    d.submit_command(Command(rig="omx", mode="teleop"))
    run_ticks(service, 20)
    assert p.law == "teleop" and p.follower.enabled
    p.follower.fault = "cable pulled"
    run_ticks(service, 3)
    assert p.estopped and p.counters["estops"] == 1
    assert not p.leader.enabled and np.all(p.leader.goal_current == 0.0)
    assert any(f.startswith("bus:") for f in p.faults)
    # a command cannot re-arm a dead bus; once it is back, an operator's command does
    d.submit_command(Command(rig="omx", mode="teleop"))
    run_ticks(service, 2)
    assert p.estopped
    p.follower.fault = None
    d.submit_command(Command(rig="omx", mode="hold"))
    run_ticks(service, 2)
    assert not p.estopped and p.law == "hold" and p.faults == []


def test_non_finite_reference_past_the_gate_still_never_reaches_a_motor(service) -> None:  # noqa: ANN001
    d = service.driver
    p = d.pairs[0]
    d.submit_command(Command(rig="omx", mode="autonomous"))
    run_ticks(service, 5)
    ref = np.full((20, 3, 5), np.nan)
    p.executor.submit(TimedChunk(service.rig.now_ns(), 10_000_000, ref, False))  # bypasses check_chunk
    run_ticks(service, 3)
    assert p.estopped and "non_finite_current" in p.faults
    assert np.all(p.follower.goal_current == 0.0) and not p.follower.enabled


def test_torque_off_on_exit(service) -> None:  # noqa: ANN001
    d = service.driver
    d.submit_command(Command(rig="omx", mode="teleop"))
    run_ticks(service, 10)
    service.shutdown()
    for bus in (d.pairs[0].leader, d.pairs[0].follower):
        assert not bus.enabled and np.all(bus.goal_current == 0.0)


LIM = ArmLimits(
    rig="r",
    arm="a",
    joints=("j1", "j2"),
    pos_min=np.array([-1.0, -1.0]),
    pos_max=np.array([1.0, 1.0]),
    margin=0.0,
)


def chunk(**kw) -> ActionChunk:  # noqa: ANN003
    base = dict(
        rig="r",
        arm="a",
        joints=["j1", "j2"],
        model="m",
        obs_t_ns=0,
        t0_ns=1_000_000_000,
        dt_ns=10_000_000,
        ref=np.zeros((4, 3, 2)),
    )
    base.update(kw)
    return ActionChunk(**base)


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({}, None),
        ({"fields": ["pos"]}, None),
        ({"arm": "b"}, "wrong_arm"),
        ({"joints": ["j2", "j1"]}, "wrong_joints"),
        ({"fields": ["vel"]}, "wrong_fields"),
        ({"ref": np.zeros((4, 3, 3)), "joints": ["j1", "j2", "j3"]}, "wrong_joints"),
        ({"ref": np.full((4, 3, 2), 1.5)}, "out_of_limits"),
        ({"ref": np.full((4, 3, 2), -1.5)}, "out_of_limits"),
        ({"dt_ns": 10}, "bad_dt"),
        ({"t0_ns": 1_000_000_000 + 60 * 10**9}, "bad_time"),
        ({"t0_ns": 1_000_000_000 - 60 * 10**9}, "bad_time"),
    ],
)
def test_chunk_gate(kw, reason) -> None:  # noqa: ANN001
    assert check_chunk(chunk(**kw), LIM, now_ns=1_000_000_000) == reason


BOUNDED = dataclasses.replace(LIM, vel_max=np.array([3.0, 3.0]), tau_max=np.array([2.0, 1.0]))


def _rows(pos: float = 0.0, vel: float = 0.0, tau: float = 0.0, joint: int = 1, k: int = 4) -> np.ndarray:
    ref = np.zeros((k, 3, 2))
    ref[:, 0, joint], ref[:, 1, joint], ref[:, 2, joint] = pos, vel, tau
    return ref


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"ref": _rows(pos=1.0, vel=3.0, tau=1.0)}, None),  # every field at its bound is still valid
        ({"ref": _rows(pos=-1.0, vel=-3.0, tau=-1.0)}, None),
        ({"ref": _rows(vel=1e4, tau=1e4)}, "vel_out_of_limits"),  # the fault-injection chunk of issue 12
        ({"ref": _rows(vel=3.01)}, "vel_out_of_limits"),
        ({"ref": _rows(vel=-3.01, joint=0)}, "vel_out_of_limits"),
        ({"ref": _rows(tau=1e4)}, "tau_out_of_limits"),
        ({"ref": _rows(tau=1.01)}, "tau_out_of_limits"),
        ({"ref": _rows(tau=-2.01, joint=0)}, "tau_out_of_limits"),
        ({"ref": _rows(tau=1.9, joint=0)}, None),
        # position-only: the vel and tau rows carry no meaning; positions are still bounded, the path's speed
        # is left to the limiter (a jittery model must not lose whole chunks)
        ({"ref": _rows(vel=1e4, tau=1e4), "fields": ["pos"]}, None),
        ({"ref": np.stack([_rows(pos=-1.0)[0], _rows(pos=1.0)[0]]), "fields": ["pos"]}, None),
        ({"ref": _rows(pos=1.5), "fields": ["pos"]}, "out_of_limits"),
    ],
)
def test_chunk_gate_bounds_velocity_and_torque_references(kw, reason) -> None:  # noqa: ANN001
    assert check_chunk(chunk(**kw), BOUNDED, now_ns=1_000_000_000) == reason


# a keep-out plane j1 + j2 <= 1 (unit normal, offset 1/sqrt(2)) with the gate's margin 0.05 rad past it
KEPT_OUT = dataclasses.replace(LIM, margin=0.05, keepout_normals=np.array([[1.0, 1.0]]) / np.sqrt(2),
                               keepout_offsets=np.array([1.0 / np.sqrt(2)]))


@pytest.mark.parametrize(
    ("rows", "reason"),
    [
        ([[0.5, 0.5]], None),  # on the plane
        ([[0.5, 0.5 + 0.05 * np.sqrt(2) * 0.99]], None),  # inside the margin past it
        ([[0.0, 0.0], [0.5, 0.5 + 0.05 * np.sqrt(2) * 1.01]], "self_collision"),  # one row beyond the margin
        ([[0.9, 0.9]], "self_collision"),  # inside the joint box, deep in the keep-out
        ([[-1.0, 1.0]], None),  # at the joint limits, clear of the plane
    ],
)
def test_chunk_gate_rejects_positions_inside_the_keepout(rows, reason) -> None:  # noqa: ANN001
    ref = np.zeros((len(rows), 3, 2))
    ref[:, 0, :] = rows
    assert check_chunk(chunk(ref=ref), KEPT_OUT, now_ns=1_000_000_000) == reason
    assert check_chunk(chunk(ref=ref, fields=["pos"]), KEPT_OUT, now_ns=1_000_000_000) == reason


def test_arm_limits_come_from_the_robot_config() -> None:
    from services.arm_driver.config import ChunkConfig
    from services.arm_driver.control import load_robot_config

    robot = load_robot_config("omx")
    lim = ArmLimits.for_robot("omx", "main", robot, ChunkConfig(ref_tolerance=0.1))
    np.testing.assert_allclose(lim.vel_max, 1.1 * robot.array("vel_limit"))
    np.testing.assert_allclose(lim.tau_max, 1.1 * robot.array("k_t") * robot.array("current_limit"))
    assert lim.joints == robot.joints and lim.margin == ChunkConfig().limit_margin
    normals, offsets = robot.keepout_planes()
    assert len(offsets) and np.array_equal(lim.keepout_normals, normals)
    assert np.array_equal(lim.keepout_offsets, offsets)


def test_chunk_gate_rejects_wrong_shape_from_a_lax_sender() -> None:
    c = chunk()
    c.ref = np.zeros((4, 2, 2))  # a sender that skipped encode()'s checks
    assert check_chunk(c, LIM, now_ns=1_000_000_000) == "wrong_shape"
    c.ref = np.full((4, 3, 2), np.inf)
    assert check_chunk(c, LIM, now_ns=1_000_000_000) == "non_finite"


def test_accumulator_never_skips_a_sample_even_when_the_publisher_stalls() -> None:
    out: queue.SimpleQueue = queue.SimpleQueue()
    acc = StateBlockAccumulator(0, 2, out, n=10, pool=2, max_pool=4)
    sig = tuple(np.zeros(2) for _ in range(5))
    for tick in range(40):  # 4 blocks, nobody releases: the pool grows to its cap
        sig[0][:] = tick
        acc.append(tick, tick * 1_000_000, "teleop", (), sig, sig)
    assert acc.grown == 2 and acc.dropped == 0
    blocks = [out.get() for _ in range(4)]
    assert [b.first_tick for b in blocks] == [0, 10, 20, 30]
    assert all(
        np.array_equal(b.leader["pos"][:, 0], np.arange(b.first_tick, b.first_tick + 10)) for b in blocks
    )
    for tick in range(40, 60):  # beyond the cap whole blocks are dropped, and counted
        acc.append(tick, 0, "teleop", (), sig, sig)
    assert acc.dropped == 2
    for b in blocks:
        acc.release(b)
    for tick in range(60, 70):
        acc.append(tick, 0, "teleop", (), sig, sig)
    assert out.get().first_tick == 60  # block boundaries stay aligned to the tick grid


def test_config_errors_name_file_field_and_allowed(tmp_path) -> None:  # noqa: ANN001
    from common.errors import ConfigError

    path = driver_toml(tmp_path / "d.toml")
    path.write_text(path.read_text().replace('pace = "realtime"', 'pace = "warp"'))
    with pytest.raises(ConfigError) as e:
        load_driver_config(path, "omx")
    assert "rigs.omx.pace" in str(e.value) and "lockstep" in str(e.value) and str(path) in str(e.value)
    with pytest.raises(ConfigError, match="rigs.nope"):
        load_driver_config(path, "nope")
    assert dataclasses.is_dataclass(load_driver_config(driver_toml(tmp_path / "ok.toml"), "omx"))
    ok = driver_toml(tmp_path / "pv.toml")
    assert load_driver_config(ok, "omx").rig.chunks.path_velocity is False  # the paper's law by default
    ok.write_text(ok.read_text().replace("blend_s = 0.02", "blend_s = 0.02\npath_velocity = true"))
    assert load_driver_config(ok, "omx").rig.chunks.path_velocity is True
    ok.write_text(ok.read_text().replace("path_velocity = true", 'path_velocity = "yes"'))
    with pytest.raises(ConfigError, match=r"rigs.omx.chunks.path_velocity.*true or false"):
        load_driver_config(ok, "omx")


def test_force_joints_reach_every_controller_and_a_bad_name_is_refused(tmp_path) -> None:  # noqa: ANN001
    from common.errors import ConfigError
    from services.arm_driver.rig import Rig

    path = driver_toml(tmp_path / "fj.toml")
    assert load_driver_config(path, "omx").rig.chunks.force_joints == ()  # every joint: the paper's law
    path.write_text(path.read_text().replace("blend_s = 0.02", 'blend_s = 0.02\nforce_joints = ["gripper"]'))
    rig = Rig.build(load_driver_config(path, "omx").rig)
    try:
        p = rig.driver.pairs[0]
        assert p.controller.force_joints == ("gripper",)
        rig.driver._fresh_controller(p)  # the controller made anew after a torque-off keeps them
        assert p.controller.force_joints == ("gripper",)
    finally:
        rig.close()
    for bad, match in (('["gripper", "wrist"]', r"chunks.force_joints.*unknown joint\(s\) 'wrist'"),
                       ('"gripper"', r"chunks.force_joints.*a list of distinct joint names"),
                       ('["gripper", "gripper"]', r"chunks.force_joints.*distinct")):
        path.write_text(path.read_text().split("force_joints")[0] + f"force_joints = {bad}\n"
                        + path.read_text().split("force_joints")[1].split("\n", 1)[1])
        with pytest.raises(ConfigError, match=match) as e:
            Rig.build(load_driver_config(path, "omx").rig)
        assert str(path) in str(e.value)


def _parked(driver, timeout: float = 5.0) -> int:  # noqa: ANN001
    """The tick a lockstep world waits at (it stops advancing)."""
    import time

    end = time.monotonic() + timeout
    last = -1
    while time.monotonic() < end:
        t = driver.tick
        if t == last:
            return t
        last = t
        time.sleep(0.15)
    raise AssertionError("the world never paused")


def test_lockstep_world_waits_for_each_chunk(tmp_path) -> None:  # noqa: ANN001
    import threading
    import time

    cfg = load_driver_config(driver_toml(tmp_path / "l.toml", pace="lockstep", task=""), "omx")
    s = ArmDriverService.build(cfg)
    d = s.driver
    p = d.pairs[0]
    stop = threading.Event()
    loop = threading.Thread(target=s.run, args=(stop,), daemon=True)
    loop.start()
    try:
        deadline = time.monotonic() + 20
        while d.tick <= 300 and time.monotonic() < deadline:  # idle in lockstep: runs on, unpaced
            time.sleep(0.01)
        assert d.tick > 300
        d.submit_command(Command(rig="omx", mode="autonomous"))

        def parked() -> int:
            return _parked(d)

        gate = parked()
        assert p.law == "hold" and gate % 10 == 0  # paused on a block boundary
        for _ in range(3):
            now = gate * 1_000_000
            ref = np.zeros((30, 3, 5))
            ref[:, 0, :] = p.fp
            p.executor.submit(TimedChunk(now, 10_000_000, ref, False, obs_t_ns=now - 10_000_000))
            nxt = parked()
            # one chunk buys sim time until the schedule says due again (replan_s = 0.1 s after the
            # observation it answered), however long we took to send it
            assert nxt - gate == 100, (gate, nxt)
            gate = nxt
        assert s.gate.counters["lockstep_waits"] >= 4
    finally:
        stop.set()
        loop.join(timeout=10)
        s.close()


def test_lockstep_episode_reset_is_never_released_by_a_chunk_from_before_it(tmp_path) -> None:  # noqa: ANN001
    import threading
    import time

    cfg = load_driver_config(driver_toml(tmp_path / "l.toml", pace="lockstep", task=""), "omx")
    s = ArmDriverService.build(cfg)
    d, b = s.driver, s.backend
    p = d.pairs[0]
    stop = threading.Event()
    loop = threading.Thread(target=s.run, args=(stop,), daemon=True)

    def parked() -> int:
        return _parked(d)

    def chunk(obs_tick: int) -> TimedChunk:
        ref = np.zeros((200, 3, 5))
        ref[:, 0, :] = p.fp
        return TimedChunk(obs_tick * 1_000_000 + 10_000_000, 10_000_000, ref, False,
                          obs_t_ns=obs_tick * 1_000_000)

    loop.start()
    try:
        d.submit_command(Command(rig="omx", mode="autonomous"))
        gate = parked()
        p.executor.submit(chunk(gate - 10))  # the old episode runs on
        gate = parked()
        # a new autonomous episode resets the world; a chunk answering the last block before it arrives late
        b.submit_event(EpisodeEvent(rig="omx", event="start", episode="e2", meta={"mode": "autonomous"}))
        start = parked()
        assert b.episode == "e2" and start >= b.episode_start_tick + 10  # one block into the episode
        p.executor.submit(chunk(b.episode_start_tick - 1))  # planned before the reset
        time.sleep(0.5)
        assert d.tick == start and p.executor.newest_obs_t_ns() < b.episode_start_tick * 1_000_000
        p.executor.submit(chunk(start - 10))  # answers the episode's own first block: released
        assert parked() > start
    finally:
        stop.set()
        loop.join(timeout=10)
        s.close()


def test_bimanual_one_world_two_pairs_and_commands_per_arm(tmp_path) -> None:  # noqa: ANN001
    path = driver_toml(tmp_path / "bi.toml", task="")
    path.write_text(
        path.read_text().replace("[rigs.omx.arms.main]", "[rigs.omx.arms.left]\n[rigs.omx.arms.right]")
    )
    s = ArmDriverService.build(load_driver_config(path, "omx"))
    try:
        d = s.driver
        left, right = d.by_name["left"], d.by_name["right"]
        assert left.follower is not right.follower and s.backend.world.bus("left_follower") is left.follower
        d.submit_command(Command(rig="omx", mode="teleop", arms=["left"]))
        d.submit_command(Command(rig="omx", mode="hold", arms=["right"]))
        d.submit_command(Command(rig="omx", mode="estop", arms=["left", "nosuch"]))  # rejected whole
        blocks = {0: [], 1: []}
        for _ in range(30):
            s.rig.tick(s.rig.now_ns())
            while not d.out.empty():
                item = d.out.get()
                if hasattr(item, "arm_index"):
                    blocks[item.arm_index].append((item.first_tick, item.mode))
                    d.pairs[item.arm_index].block.release(item)
        assert left.law == "teleop" and right.law == "hold" and not left.estopped
        assert d.counters["commands_rejected"] == 1
        assert [t for t, _ in blocks[0]] == [t for t, _ in blocks[1]] == [0, 10, 20]  # same ticks, both pairs
        assert blocks[0][-1][1] == "teleop" and blocks[1][-1][1] == "hold"
    finally:
        s.close()


def test_a_refused_chunk_answers_the_lockstep_wait_but_moves_nothing(service) -> None:  # noqa: ANN001
    """A chunk the safety check refuses is still the server's answer to its observation: a lockstep world goes
    on (the arm keeps its last plan, then the watchdog holds it) rather than waiting out its timeout, block
    after block, for the same refused answer. A chunk meant for another arm answers nothing here."""
    from services.arm_driver.lockstep import answered

    d = service.driver
    p = d.pairs[0]
    run_ticks(service, 50)
    now = d.now_ns
    n_j = len(p.joints)

    def msg(arm: str, vel: float, obs: int) -> ActionChunk:
        ref = np.zeros((4, 3, n_j))
        ref[:, 1, 0] = vel
        return ActionChunk(rig="omx", arm=arm, joints=list(p.joints), model="m", obs_t_ns=obs, t0_ns=now,
                           dt_ns=10_000_000, ref=ref, fields=["pos", "vel", "tau"])

    need = now - 5_000_000
    assert not answered([p], need)
    assert d.offer_chunk(p, msg("elbow", 0.0, need), now) == "wrong_arm"
    assert not answered([p], need)
    assert d.offer_chunk(p, msg(p.name, 1e4, need), now) == "vel_out_of_limits"
    assert answered([p], need) and p.executor.newest() is None and p.executor.pending() == 0
    assert not answered([p], need + 1)  # only the observation it answered
    p.executor.reset()  # a new autonomous stretch forgets it
    assert not answered([p], need)
