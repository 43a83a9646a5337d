"""The joint limiter (control/limits.py): the equations of its docstring, walls that no law can push
through, the braking envelope, and a 1-DOF plant with a heavier-than-nominal inertia, gravity toward the limit
and the current cap that the worst law cannot drive past its limit."""

from __future__ import annotations

import dataclasses
import math
import tracemalloc

import numpy as np
import pytest

from services.arm_driver.control import JointLimiter, load_robot_config


@pytest.fixture(scope="module")
def cfg():
    # the joint walls alone: the keep-out planes and the coupled fade (tests/control/test_keepout.py) would
    # act too where these tests put several joints at their limits at once
    omx = load_robot_config("omx")
    return dataclasses.replace(omx, keepout=(), walls=dataclasses.replace(omx.walls, coupled=()))


def reference(cfg, pos: float, vel: float, desired: float, j: int) -> float:  # noqa: ANN001
    """The equations of control/limits.py for one joint, scalar by scalar (what a C port follows)."""
    g = cfg.gains[j]
    w = cfg.walls
    tau_cap = g.k_t * g.current_limit
    a_b = w.brake * tau_cap / g.j_n
    sv = math.copysign(1.0, vel) if vel != 0 else 0.0
    fast = min(max((abs(vel) - g.vel_limit) / w.brake_band, 0.0), 1.0)
    desired -= sv * max(sv * desired, 0.0) * fast
    mid, half = 0.5 * (g.pos_min + g.pos_max), 0.5 * (g.pos_max - g.pos_min)
    s = math.copysign(1.0, pos - mid) if pos != mid else 0.0
    d = half - abs(pos - mid)
    pen = max(w.margin - d, 0.0)
    r = min(pen / w.margin, 1.0)
    v_ok = math.sqrt(2.0 * a_b * max(d - w.reserve, 0.0))
    over = min(max((s * vel - v_ok) / w.brake_band, 0.0), 1.0)
    t_in = max(s * desired, 0.0)
    sat = min(t_in, tau_cap) if pen > 0 or over > 0 else t_in
    kept = sat * (1.0 - r) * (1.0 - over)
    desired += s * (kept - t_in - w.kp * pen - tau_cap * over) - w.kd * vel * (1.0 if pen > 0 else 0.0)
    desired -= cfg.vel_limit_damping * max(abs(vel) - g.vel_limit, 0.0) * sv
    return desired


def test_enforce_is_the_documented_equations(cfg) -> None:  # noqa: ANN001
    lim = JointLimiter(cfg, 2)
    rng = np.random.default_rng(7)
    lo, hi = cfg.array("pos_min"), cfg.array("pos_max")
    checked = engaged = 0
    for _ in range(400):
        # positions across the range, crowded near the limits and a little past them
        u = rng.uniform(-0.15, 0.15, (2, cfg.n))
        near = np.where(rng.random((2, cfg.n)) < 0.5, lo + np.abs(u) - 0.03, hi - np.abs(u) + 0.03)
        pos = np.where(rng.random((2, cfg.n)) < 0.7, near, rng.uniform(lo, hi, (2, cfg.n)))
        vel = rng.normal(0.0, 2.5, (2, cfg.n))
        desired = rng.normal(0.0, 3.0, (2, cfg.n)) * rng.choice([1.0, 100.0], (2, cfg.n))
        want = np.array([[reference(cfg, pos[r, j], vel[r, j], desired[r, j], j) for j in range(cfg.n)]
                         for r in range(2)])
        got = lim.enforce(pos, vel, desired.copy(), 1e-3)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
        checked += want.size
        engaged += int(np.count_nonzero(lim.active))
    assert checked == 400 * 2 * cfg.n and engaged > checked // 4  # the walls really were exercised


def test_far_from_the_limits_any_law_passes_unchanged(cfg) -> None:  # noqa: ANN001
    lim = JointLimiter(cfg, 2)
    pos = np.zeros((2, cfg.n))
    vel = np.full((2, cfg.n), 0.5)
    desired = np.full((2, cfg.n), 1e4)
    out = lim.enforce(pos, vel, desired.copy(), 1e-3)
    assert np.array_equal(out, desired) and not lim.active.any() and not lim.braking.any()


@pytest.mark.parametrize("law", [1.0, 1e2, 1e6])
def test_at_the_limit_no_law_pushes_further(cfg, law) -> None:  # noqa: ANN001
    lim = JointLimiter(cfg, 2)
    lo, hi = cfg.array("pos_min"), cfg.array("pos_max")
    pos = np.stack([hi, lo])  # row 0 at its upper limits, row 1 at its lower ones, at rest
    out = lim.enforce(pos, np.zeros((2, cfg.n)), np.stack([np.full(cfg.n, law), np.full(cfg.n, -law)]), 1e-3)
    # whatever the law asked, what is left points back into the range (the wall spring)
    assert np.all(out[0] < 0) and np.all(out[1] > 0)
    np.testing.assert_allclose(np.abs(out), cfg.walls.kp * cfg.walls.margin)


def test_in_the_wall_the_law_fades_out(cfg) -> None:  # noqa: ANN001
    lim = JointLimiter(cfg, 1)
    hi, m = cfg.array("pos_max"), cfg.walls.margin
    for depth in (0.25, 0.5, 0.75):
        pos = (hi - m + depth * m)[None]
        out = lim.enforce(pos, np.zeros((1, cfg.n)), np.full((1, cfg.n), 3.0), 1e-3)
        # inside the wall the push counts at most the current cap's torque (the gripper's is below 3 N*m)
        push = np.minimum(3.0, cfg.array("k_t") * cfg.array("current_limit"))
        np.testing.assert_allclose(out[0], push * (1 - depth) - cfg.walls.kp * depth * m)
    # motion away from the limit, and a law pulling away, are left alone (only the wall's spring adds)
    pos = (hi - 0.5 * m)[None]
    out = lim.enforce(pos, np.zeros((1, cfg.n)), np.full((1, cfg.n), -2.0), 1e-3)
    np.testing.assert_allclose(out[0], -2.0 - cfg.walls.kp * 0.5 * m)


def test_an_approach_faster_than_the_envelope_brakes_with_the_full_torque(cfg) -> None:  # noqa: ANN001
    lim = JointLimiter(cfg, 1)
    hi = cfg.array("pos_max")
    cap = cfg.array("k_t") * cfg.array("current_limit")
    a_b = cfg.walls.brake * cap / cfg.array("j_n")
    d = 0.3  # outside the soft wall
    v_ok = np.sqrt(2 * a_b * (d - cfg.walls.reserve))
    pos = (hi - d)[None]
    slow = lim.enforce(pos, (0.9 * np.minimum(v_ok, cfg.array("vel_limit")))[None], np.full((1, cfg.n), 1.0),
                       1e-3)
    assert np.allclose(slow, 1.0) and not lim.braking.any()  # within the envelope: the law is left alone
    fast = v_ok + 1.01 * cfg.walls.brake_band
    out = lim.enforce(pos, fast[None], np.full((1, cfg.n), 5.0), 1e-3)
    assert np.all(lim.braking == 1.0)
    overspeed = cfg.vel_limit_damping * np.maximum(fast - cfg.array("vel_limit"), 0)
    np.testing.assert_allclose(out[0], -cap - overspeed)  # the law's push is gone, full braking instead


def test_the_law_cannot_drive_a_joint_past_its_velocity_limit(cfg) -> None:  # noqa: ANN001
    lim = JointLimiter(cfg, 1)
    vmax = cfg.array("vel_limit")
    vel = (vmax + cfg.walls.brake_band)[None]
    out = lim.enforce(np.zeros((1, cfg.n)), vel, np.full((1, cfg.n), 50.0), 1e-3)
    np.testing.assert_allclose(out[0], -cfg.vel_limit_damping * cfg.walls.brake_band)
    out = lim.enforce(np.zeros((1, cfg.n)), vel, np.full((1, cfg.n), -50.0), 1e-3)  # braking is kept
    np.testing.assert_allclose(out[0], -50.0 - cfg.vel_limit_damping * cfg.walls.brake_band)


def test_full_path_allocates_nothing(cfg) -> None:  # noqa: ANN001
    lim = JointLimiter(cfg, 2)
    pos = np.stack([cfg.array("pos_max") - 0.01, cfg.array("pos_min") + 0.01])
    vel, desired = np.full((2, cfg.n), 2.0), np.full((2, cfg.n), 3.0)
    for _ in range(10):
        lim.enforce(pos, vel, desired, 1e-3)
    tracemalloc.start()
    before, _ = tracemalloc.get_traced_memory()
    for _ in range(50):
        lim.enforce(pos, vel, desired, 1e-3)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert lim.active.all() and peak - before < 250


@pytest.mark.parametrize("joint", ["j1", "j2", "j3", "j4", "gripper"])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_worst_law_on_a_heavy_plant_never_passes_the_limit(cfg, joint, side) -> None:  # noqa: ANN001
    """1 kHz, 4 s: a law asking 100x the motor's torque toward the limit, from the far end of the range, on a
    plant with twice the nominal inertia and a constant push toward the limit of 30 % of the motor's torque,
    through a DOB (which winds up) and the current cap. The joint must stop short of its hard limit."""
    j = cfg.joints.index(joint)
    g = cfg.gains[j]
    lim = JointLimiter(cfg, 1)
    dt, inertia, cap = 1e-3, 2.0 * g.j_n, g.k_t * g.current_limit
    push = side * 0.3 * cap
    limit = g.pos_max if side > 0 else g.pos_min
    pos = np.zeros((1, cfg.n))
    vel = np.zeros((1, cfg.n))
    pos[0, j] = g.pos_min + 0.1 if side > 0 else g.pos_max - 0.1
    dob, worst, i_peak = 0.0, -np.inf, 0.0
    tau = np.zeros((1, cfg.n))
    for _ in range(4000):
        tau[:] = 0.0
        tau[0, j] = side * 100.0 * cap
        lim.enforce(pos, vel, tau, dt)
        current = float(np.clip((tau[0, j] + dob) / g.k_t, -g.current_limit, g.current_limit))
        i_peak = max(i_peak, abs(current))
        acc = (current * g.k_t + push) / inertia
        vel[0, j] += acc * dt
        pos[0, j] += vel[0, j] * dt
        # DOB: low-pass of the torque the plant did not follow, fed back as compensation
        seen = current * g.k_t - g.j_n * acc
        dob += g.g_dob * dt * (seen - dob)
        worst = max(worst, side * (pos[0, j] - limit))
    assert i_peak <= g.current_limit
    assert worst < 0.0, f"{joint} went {worst:.4f} past its limit"


# -- coupled joints (walls.coupled) ----------------------------------------------------------------------


def test_a_joint_braking_at_its_limit_fades_the_pushes_of_its_group_that_would_carry_it_on() -> None:
    omx = dataclasses.replace(load_robot_config("omx"), keepout=())
    assert omx.walls.coupled == (("j2", "j3", "j4"),), "the OMX's pitch joints are one coupled group"
    j1, j2, j3, j4, grip = range(5)
    lo = omx.array("pos_min")
    pos, vel = np.zeros((1, 5)), np.zeros((1, 5))
    pos[0, j2], vel[0, j2] = lo[j2] + 0.005, -1.0  # 5 mrad from its lower limit, toward it: full braking
    lim = JointLimiter(omx, 1)
    up = lim.enforce(pos, vel, np.full((1, 5), 2.0), 1e-3)
    assert lim.braking[0, j2] == 1.0 and up[0, j2] > 0  # j2 itself brakes upward
    # the elbow's and the wrist's upward pushes (which push the upper arm down) are gone; the others stay
    assert up[0, j3] == 0.0 and up[0, j4] == 0.0 and up[0, j1] == 2.0 and up[0, grip] == 2.0
    # their pushes the other way do not carry j2 on: untouched
    down = lim.enforce(pos, vel, np.full((1, 5), -2.0), 1e-3)
    assert down[0, j3] == -2.0 and down[0, j4] == -2.0
    # half the envelope's band over it: half the push faded
    # over = (v_in - v_ok) / band, v_in = -vel here
    v_ok = math.sqrt(lim.two_a_brake[0, j2] * max(0.005 - omx.walls.reserve, 0.0))
    vel[0, j2] = -(v_ok + 0.5 * omx.walls.brake_band)
    half = lim.enforce(pos, vel, np.full((1, 5), 2.0), 1e-3)
    assert lim.braking[0, j2] == pytest.approx(0.5) and half[0, j3] == pytest.approx(1.0)
    # without the group, a neighbour's push passes
    alone = dataclasses.replace(omx, walls=dataclasses.replace(omx.walls, coupled=()))
    vel[0, j2] = -1.0
    assert JointLimiter(alone, 1).enforce(pos, vel, np.full((1, 5), 2.0), 1e-3)[0, j3] == 2.0


@pytest.mark.parametrize(("line", "problem"), [
    ('coupled = [["j2", "j9"]]', "unknown joint 'j9'"),
    ('coupled = [["j2"]]', "two or more joints"),
    ('coupled = [["j2", "j3"], ["j3", "j4"]]', "more than one group"),
])
def test_a_bad_coupled_group_names_the_file_the_field_and_what_is_allowed(tmp_path, line, problem) -> None:  # noqa: ANN001
    from pathlib import Path

    from common.errors import ConfigError

    omx = load_robot_config("omx")
    text = Path(omx.source).read_text()
    assert 'coupled = [["j2", "j3", "j4"]]' in text
    path = tmp_path / "robot.toml"
    path.write_text(text.replace('coupled = [["j2", "j3", "j4"]]', line))
    with pytest.raises(ConfigError) as err:
        load_robot_config(path)
    assert err.value.file == str(path) and err.value.field.startswith("walls.coupled[")
    assert problem in str(err.value)
    if "unknown" in problem:
        assert "j1, j2, j3, j4, gripper" in str(err.value)
