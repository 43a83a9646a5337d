"""Chunk execution by time: interpolation, stale skip, blending, ensembling, hold and timeout."""

from __future__ import annotations

import numpy as np
import pytest

from services.arm_driver.chunk_executor import ChunkExecutor, Coverage, TimedChunk

MS = 1_000_000
J = 2


def ramp_chunk(
    t0_ns: int,
    k: int = 10,
    start: float = 0.0,
    slope: float = 1.0,
    dt_ns: int = 10 * MS,
    pos_only: bool = False,
) -> TimedChunk:
    """pos = start + slope * (row time in s); vel = slope; tau = 0.5."""
    ref = np.zeros((k, 3, J))
    t = np.arange(k) * dt_ns * 1e-9
    ref[:, 0, :] = (start + slope * t)[:, None]
    ref[:, 1, :] = slope
    ref[:, 2, :] = 0.5
    return TimedChunk(t0_ns, dt_ns, ref, pos_only)


def test_interpolates_between_rows_and_skips_stale_part():
    ex = ChunkExecutor(J, timeout_s=0.1, blend_s=0.0)
    ex.submit(ramp_chunk(t0_ns=1000 * MS))
    # Arrives late: at t0 + 35 ms the reference is row 3.5, rows 0..3 are simply never used.
    assert ex.update(1035 * MS) == Coverage.COVERED
    np.testing.assert_allclose(ex.pos, 0.035)
    np.testing.assert_allclose(ex.vel, 1.0)
    np.testing.assert_allclose(ex.tau, 0.5)
    ex.update(1036 * MS)
    np.testing.assert_allclose(ex.pos, 0.036)


def test_future_chunk_waits_for_its_t0():
    ex = ChunkExecutor(J, timeout_s=0.1, blend_s=0.0)
    ex.submit(ramp_chunk(t0_ns=0, start=0.0))
    ex.submit(ramp_chunk(t0_ns=50 * MS, start=1.0))
    ex.update(40 * MS)
    np.testing.assert_allclose(ex.pos, 0.040)  # the old plan still rules before the new t0
    ex.update(60 * MS)
    np.testing.assert_allclose(ex.pos, 1.010)


def test_blend_has_no_jump_and_ends_on_the_new_chunk():
    ex = ChunkExecutor(J, timeout_s=0.1, blend_s=0.02)
    ex.submit(ramp_chunk(t0_ns=0, start=0.0, k=20))
    ex.update(30 * MS)
    before = ex.pos.copy()
    ex.submit(ramp_chunk(t0_ns=30 * MS, start=1.0, k=20))  # a plan 1 rad away
    ex.update(30 * MS)
    np.testing.assert_allclose(ex.pos, before)  # a = 0 at the takeover instant
    steps = []
    for t in range(31, 60):
        prev = ex.pos[0]
        ex.update(t * MS)
        steps.append(abs(ex.pos[0] - prev))
    assert max(steps) < 0.06  # 1 rad spread over 20 ticks, never a step
    np.testing.assert_allclose(ex.pos, 1.0 + 0.029)  # blend over: exactly the new plan


def test_hold_then_timeout_then_resume():
    ex = ChunkExecutor(J, timeout_s=0.1, blend_s=0.0)
    assert ex.update(0) == Coverage.EMPTY
    ex.submit(ramp_chunk(t0_ns=0, k=10))  # covers 0..90 ms
    assert ex.update(90 * MS) == Coverage.COVERED
    last = ex.pos.copy()
    assert ex.update(150 * MS) == Coverage.HOLDING
    np.testing.assert_allclose(ex.pos, last)
    np.testing.assert_allclose(ex.vel, 0.0)
    assert ex.update(191 * MS) == Coverage.TIMED_OUT
    ex.submit(ramp_chunk(t0_ns=200 * MS, k=10, start=0.3))
    assert ex.update(205 * MS) == Coverage.COVERED
    np.testing.assert_allclose(ex.pos, 0.305)


def test_temporal_ensembling_weights_oldest_first():
    m = 0.5
    ex = ChunkExecutor(J, timeout_s=0.1, ensemble_m=m)
    ex.submit(ramp_chunk(t0_ns=0, start=0.0, slope=0.0))
    ex.submit(ramp_chunk(t0_ns=0, start=1.0, slope=0.0))
    ex.update(10 * MS)
    w0, w1 = 1.0, np.exp(-m)
    np.testing.assert_allclose(ex.pos, (w0 * 0.0 + w1 * 1.0) / (w0 + w1))


def test_late_older_chunk_is_ignored():
    ex = ChunkExecutor(J, timeout_s=0.1, blend_s=0.0)
    ex.submit(ramp_chunk(t0_ns=100 * MS, start=2.0))
    ex.update(100 * MS)
    ex.submit(ramp_chunk(t0_ns=50 * MS, start=9.0))  # reordered on the network
    ex.update(110 * MS)
    np.testing.assert_allclose(ex.pos, 2.01)


def test_position_only_chunk_gets_derived_velocity_and_no_torque():
    class Msg:
        t0_ns, dt_ns, obs_t_ns, seq, model, fields = 0, 10 * MS, 0, 1, "m", ["pos"]
        ref = ramp_chunk(0, slope=2.0).ref.astype(np.float32)

    c = TimedChunk.from_message(Msg)
    assert c.pos_only
    ex = ChunkExecutor(J, timeout_s=0.1, blend_s=0.0)
    ex.submit(c)
    ex.update(15 * MS)
    np.testing.assert_allclose(ex.vel, 2.0, rtol=1e-5)
    np.testing.assert_allclose(ex.tau, 0.0)
    assert ex.pos_only


def test_path_velocity_replaces_a_full_chunks_velocity_rows_and_keeps_its_torque():
    """A model's velocity rows that disagree with its own angle rows (here a quarter of the path's speed, as
    a tiny Bi-ACT's come out) reach the law as they are by default; with path_velocity the law gets the
    angles' derivative instead, and the predicted torque stays."""

    class Msg:
        t0_ns, dt_ns, obs_t_ns, seq, model, fields = 0, 10 * MS, 0, 1, "m", ["pos", "vel", "tau"]
        ref = ramp_chunk(0, slope=2.0).ref.astype(np.float32)
        ref[:, 1, :] = 0.5  # the regressed velocity: a quarter of the path's slope

    for path_velocity, want_vel in ((False, 0.5), (True, 2.0)):
        ex = ChunkExecutor(J, timeout_s=0.1, blend_s=0.0, path_velocity=path_velocity)
        ex.submit(TimedChunk.from_message(Msg, path_velocity=ex.path_velocity))
        assert ex.update(15 * MS) == Coverage.COVERED
        np.testing.assert_allclose(ex.vel, want_vel, rtol=1e-5)
        np.testing.assert_allclose(ex.tau, 0.5)
        np.testing.assert_allclose(ex.pos, 0.03, rtol=1e-5)
        assert not ex.pos_only
    np.testing.assert_allclose(Msg.ref[:, 1, :], 0.5)  # the message's own array is never written


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="timeout_s"):
        ChunkExecutor(J, timeout_s=0)


def test_an_execution_without_its_options_keeps_its_dict_and_id():
    """Executions written before path_velocity and gripper_force_only existed (checkpoints' config.json, the
    unimanual ledger's trial keys) must read back and name the same; one with an option on is another
    execution, and says so."""
    from biact.experiments.evaluate import chunk_config
    from biact.experiments.unimanual.trials import execution_id
    from policy_server.variants import ACT_EXECUTION, Execution

    old = {"replan_s": 0.1, "threshold": 0.5, "blend_s": 0.05, "ensemble_m": 0.1}
    assert ACT_EXECUTION.to_dict() == old
    assert Execution.from_dict(old) == ACT_EXECUTION
    on = Execution.from_dict({**old, "path_velocity": 1.0})
    assert on.to_dict() == {**old, "path_velocity": 1.0}
    assert execution_id(ACT_EXECUTION) == "m0.1_r0.1_7ad537"  # as the fast preset's ledgers wrote it
    assert execution_id(on).startswith("m0.1_r0.1_pv_") and execution_id(on) != execution_id(ACT_EXECUTION)
    assert chunk_config(on.to_dict()).path_velocity is True
    assert chunk_config(old).path_velocity is False
    grip = Execution.from_dict({**old, "gripper_force_only": 1.0})
    assert grip.to_dict() == {**old, "gripper_force_only": 1.0}
    assert execution_id(grip).startswith("m0.1_r0.1_grip_")
    assert execution_id(grip) != execution_id(ACT_EXECUTION)
    assert chunk_config(grip.to_dict()).force_joints == ("gripper",)
    assert chunk_config(old).force_joints == ()
