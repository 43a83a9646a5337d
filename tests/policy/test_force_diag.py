"""benchmarks/force_diag: the pieces that decide what its figures mean (the chunk stripping of `pos-only`,
the grasp window of `openloop`), on a real tiny checkpoint."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.force_diag import GRIPPER, LoggedPolicy, grasp_figures, trial_figures
from common.errors import BiactError
from policy_server.observation import ArmObservation, Observation
from policy_server.runner import PolicyRunner


def _obs(ep, t: int) -> Observation:  # noqa: ANN001
    f = ep.follower[t]
    return Observation(int(ep.t_ns[t]), {"main": ArmObservation(f[0], f[1], f[2])},
                       {c: ep.images[c][ep.frame_index[c][t]] for c in ep.images})


def test_pos_only_serves_the_same_angles_without_velocity_or_torque_and_logs_the_full_chunk(
        tiny_ckpt, episodes) -> None:
    runner = PolicyRunner(tiny_ckpt)
    full = LoggedPolicy(runner, "as-trained")
    stripped = LoggedPolicy(runner, "pos-only")
    obs = _obs(episodes[0], 5)
    a, b = full.predict(obs), stripped.predict(obs)
    assert a.fields == ["pos", "vel", "tau"] and b.fields == ["pos"] and stripped.fields == ["pos"]
    np.testing.assert_allclose(b.ref["main"][:, 0], a.ref["main"][:, 0], rtol=1e-6, atol=1e-6)
    assert not b.ref["main"][:, 1:].any()
    assert np.abs(a.ref["main"][:, 1:]).sum() > 0  # the model did predict velocity and torque rows...
    # ...and the log keeps them, as predicted
    np.testing.assert_allclose(stripped.chunks[0], a.ref["main"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(stripped.obs_tau[0], episodes[0].follower[5, 2], rtol=1e-6)
    stripped.clear()
    assert stripped.chunks == [] and stripped.obs_pos == []
    with pytest.raises(BiactError, match="allowed as-trained, pos-only, path-vel"):
        LoggedPolicy(runner, "torque-only")


def test_grasp_window_is_where_the_leader_squeezes() -> None:
    t = 100
    leader = np.zeros((t, 3, 5))
    leader[:, 0, GRIPPER] = 0.4  # open
    leader[40:70, 0, GRIPPER] = 0.02  # closed on the ball...
    leader[40:70, 2, GRIPPER] = 0.3  # ...squeezing
    pred = leader.copy()
    pred[:, 0, GRIPPER] += 0.1  # a model that closes 0.1 rad short and squeezes half as hard
    pred[40:70, 2, GRIPPER] = 0.15
    g = grasp_figures(leader, pred, grip_nm=0.05)
    assert g["grasp_steps"] == 30
    assert g["leader_pos_grasp"] == pytest.approx(0.02) and g["pred_pos_grasp"] == pytest.approx(0.12)
    assert g["leader_tau_grasp"] == pytest.approx(0.3) and g["pred_tau_grasp"] == pytest.approx(0.15)
    assert g["leader_pos_open"] == pytest.approx(0.4) and g["pred_pos_open"] == pytest.approx(0.5)
    none = grasp_figures(np.zeros((10, 3, 5)), np.zeros((10, 3, 5)), grip_nm=0.05)
    assert none == {"grasp_steps": 0}


def test_closest_approach_splits_into_side_and_above_at_the_closest_tick(tiny_ckpt) -> None:
    pol = LoggedPolicy(PolicyRunner(tiny_ckpt), "as-trained")
    # tool centre minus object centre per tick: far, then 30 mm above and 4 mm to the side, then away again
    offsets = [np.array([0.05, 0.0, 0.08]), np.array([0.003, -0.004, 0.030]), np.array([0.0, 0.0, 0.045])]
    figs = trial_figures(pol, {"ee_object_m": offsets})
    assert figs["ee_object_min_mm"] == pytest.approx(np.hypot(5.0, 30.0))
    assert figs["ee_object_side_mm"] == pytest.approx(5.0)
    assert figs["ee_object_above_mm"] == pytest.approx(30.0)
    below = trial_figures(pol, {"ee_object_m": [np.array([0.0, 0.002, -0.01])]})
    assert below["ee_object_above_mm"] == pytest.approx(-10.0)  # a tool centre under the object's centre
