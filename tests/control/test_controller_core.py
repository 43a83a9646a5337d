"""The controller on plain numpy arrays: config validation, no allocation per tick, smooth mode changes,
limits, filters that stay stable across a missed tick."""

from __future__ import annotations

import dataclasses
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from common.errors import ConfigError
from services.arm_driver.control import MODES, PairController, load_robot_config
from services.arm_driver.control.observers import Observers


def _step_n(ctl, n, lp, lc, fp, fc, dt=None):  # noqa: ANN001, ANN202
    out = []
    for _ in range(n):
        il, if_ = ctl.step(lp, lc, fp, fc, dt)
        out.append((il.copy(), if_.copy()))
    return out


def test_config_loads_by_name_and_names_bad_fields(tmp_path, omx_cfg):
    assert omx_cfg.joints == ("j1", "j2", "j3", "j4", "gripper") and omx_cfg.n == 5
    text = Path(omx_cfg.source).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[joints.j2]\nkp = ", "[joints.j2]\nkpp = 1.0\nkp = "))
    with pytest.raises(ConfigError) as e:
        load_robot_config(bad)
    assert "joints.j2.kpp" in str(e.value) and "bad.toml" in str(e.value) and "kp" in str(e.value)
    bad.write_text(text.replace('compensation = "parametric"', 'compensation = "magic"'))
    with pytest.raises(ConfigError, match="robot.compensation.*parametric, model"):
        load_robot_config(bad)
    bad.write_text(text.replace("g_rfob = 40.0", "g_rfob = -1.0", 1))
    with pytest.raises(ConfigError, match="joints.j1.g_rfob"):
        load_robot_config(bad)


def test_step_allocates_nothing(omx_cfg):
    ctl = PairController(omx_cfg)
    rng = np.random.default_rng(0)
    lp, fp = rng.normal(0, 0.1, 5), rng.normal(0, 0.1, 5)
    lc, fc = rng.normal(0, 0.1, 5), rng.normal(0, 0.1, 5)
    for mode in ("teleop", "hold", "autonomous", "unilateral", "replay", "estop", "idle"):
        ctl.set_mode(mode)
        _step_n(ctl, 60, lp, lc, fp, fc)  # through the blend window
        peaks = np.zeros(100)  # preallocated, so the measuring itself keeps nothing
        tracemalloc.start()
        start, _ = tracemalloc.get_traced_memory()
        for k in range(100):
            tracemalloc.reset_peak()
            before, _ = tracemalloc.get_traced_memory()
            ctl.step(lp, lc, fp, fc)
            peaks[k] = tracemalloc.get_traced_memory()[1] - before
        end, _ = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        # No array is created per tick: what remains is numpy boxing a Python float scalar (~100 B, freed at
        # once). A temporary [2, 5] array would add ~180 B on top of that.
        assert max(peaks) < 250, f"{mode}: a tick allocated up to {max(peaks)} B"
        assert end - start < 512, f"{mode}: {end - start} B kept over 100 ticks"


def test_every_mode_change_is_smooth(omx_cfg):
    ctl = PairController(omx_cfg)
    lp = np.array([0.1, -0.2, 0.3, 0.2, 0.1])
    fp = lp + 0.05
    lc, fc = np.full(5, 0.2), np.full(5, -0.1)
    ctl.set_mode("teleop")
    prev = _step_n(ctl, 100, lp, lc, fp, fc)[-1]
    for mode in ("hold", "idle", "autonomous", "unilateral", "teleop", "estop", "replay", "teleop"):
        ctl.set_mode(mode)
        seq = [prev] + _step_n(ctl, 100, lp, lc, fp, fc)
        steps = [np.abs(b[k] - a[k]).max() for a, b in zip(seq, seq[1:], strict=False) for k in (0, 1)]
        # the blend spreads any law difference over blend_s (50 ms = 50 ticks): no tick jumps by a large share
        total = max(np.abs(seq[-1][k] - seq[0][k]).max() for k in (0, 1))
        assert max(steps) <= 0.1 * total + 1e-3, f"to {mode}: {max(steps):.4f} A step of {total:.4f} A"
        prev = seq[-1]
    with pytest.raises(ValueError, match="allowed"):
        ctl.set_mode("dance")
    assert set(MODES) == {"idle", "teleop", "autonomous", "unilateral", "hold", "replay", "estop"}


def test_idle_ends_at_zero_and_estop_only_damps(omx_cfg):
    ctl = PairController(omx_cfg)
    p, c = np.zeros(5), np.full(5, 0.3)
    ctl.set_mode("teleop")
    _step_n(ctl, 20, p, c, p, c)
    ctl.set_mode("idle")
    il, if_ = _step_n(ctl, 80, p, c, p, c)[-1]
    assert np.all(il == 0) and np.all(if_ == 0)
    ctl.set_mode("estop")
    _step_n(ctl, 80, p, c, p, c)  # at rest: damping gives nothing
    assert np.abs(ctl.follower.i_cmd).max() < 1e-9
    # moving: the current opposes the velocity
    for k in range(30):
        q = np.full(5, 0.002 * k)
        il, if_ = ctl.step(q, c, q, c)
    assert np.all(if_ < 0) and np.all(il < 0)


def test_current_limits_and_soft_walls(omx_cfg):
    ctl = PairController(omx_cfg)
    lim = omx_cfg.array("current_limit")
    ctl.set_mode("teleop")
    lp, fp = np.zeros(5), np.full(5, 1.0)  # a huge position error
    for _ in range(50):
        il, if_ = ctl.step(lp, np.zeros(5), fp, np.zeros(5))
        assert np.all(np.abs(il) <= lim + 1e-12) and np.all(np.abs(if_) <= lim + 1e-12)
    # hold an arm past its upper soft wall: the wall adds a push back toward the range
    ctl2 = PairController(omx_cfg)
    hi = omx_cfg.array("pos_max")
    ctl2.set_mode("hold")
    q = hi - 0.02  # inside the 0.08 rad margin
    il, if_ = ctl2.step(q, np.zeros(5), q, np.zeros(5))
    assert np.all(il < 0) and np.all(if_ < 0) and np.all(ctl2.limiter.active == 1.0)


def test_filters_stay_stable_across_missed_and_huge_ticks():
    shape = (1, 3)
    obs = Observers(np.full(shape, 300.0), np.full(shape, 200.0), np.full(shape, 200.0), np.full(shape, 0.02),
                    np.full(shape, 1.8), 1e-3, dt_max=0.05)
    obs.reset(np.zeros(3), np.zeros(3), np.zeros(shape))
    rng = np.random.default_rng(1)
    for k in range(2000):
        dt = [1e-3, 0.02, 0.15, 1e-4][k % 4]  # late, very late (clamped), early
        obs.update_velocity(np.full(3, np.sin(k * 0.01)) + rng.normal(0, 1e-3, 3), dt)
        obs.update_torque(np.full(3, 0.5), np.zeros(shape), dt)
        assert np.all(np.isfinite(obs.vel)) and np.abs(obs.vel).max() < 100
    # a constant current settles the DOB on K_t * I (backward Euler converges for any dt)
    for _ in range(500):
        obs.update_velocity(np.zeros(3), 0.05)
        obs.update_torque(np.full(3, 0.5), np.zeros(shape), 0.05)
    assert np.allclose(obs.tau_dis, 0.9, atol=1e-6) and np.allclose(obs.tau_res, 0.9, atol=1e-6)


def _flat(cfg):  # noqa: ANN001, ANN202
    """The config without gravity: plain-array tests feed zero current, which the RFOB of an arm with gravity
    would read as a push."""
    return dataclasses.replace(cfg, gravity=dataclasses.replace(cfg.gravity, cos=(0.0,) * 3, sin=(0.0,) * 3))


def test_autonomous_tracks_reference_and_position_only(omx_cfg):
    ctl = PairController(_flat(omx_cfg))
    p = np.zeros(5)
    ctl.set_mode("autonomous")
    _step_n(ctl, 100, p, p, p, p)
    # no reference yet: the follower is asked to stay (neutral reference)
    assert np.abs(ctl.tau_ref[1]).max() < 1e-6
    ctl.set_reference(np.full(5, 0.1), np.zeros(5), np.zeros(5))
    ctl.step(p, p, p, p)
    assert np.all(ctl.tau_ref[1] > 0)  # pulls the follower toward the predicted leader
    ctl.set_mode("autonomous", position_only=True)
    ctl.step(p, p, p, p)
    assert ctl.position_only and np.all(ctl.tau_ref[1] > 0)


def test_gains_are_per_joint(omx_cfg):
    g = list(omx_cfg.gains)
    g[2] = dataclasses.replace(g[2], kp=0.0, kd=0.0)
    cfg = dataclasses.replace(_flat(omx_cfg), gains=tuple(g))
    ctl = PairController(cfg)
    ctl.set_mode("teleop")
    lp, fp = np.zeros(5), np.full(5, 0.05)
    for _ in range(3):
        ctl.step(lp, np.zeros(5), fp, np.zeros(5))
    assert abs(ctl.tau_ref[1, 2]) < 1e-9 and np.all(np.abs(ctl.tau_ref[1, [0, 1, 3, 4]]) > 1e-3)


def test_controller_imports_neither_zenoh_nor_mujoco():
    import subprocess
    import sys

    code = ("import sys, numpy as np\n"
            "from services.arm_driver.control import PairController, load_robot_config\n"
            "c = PairController(load_robot_config('omx')); c.set_mode('teleop')\n"
            "c.step(np.zeros(5), np.zeros(5), np.zeros(5), np.zeros(5))\n"
            "bad = [m for m in ('zenoh', 'mujoco', 'sim', 'torch') if m in sys.modules]\n"
            "assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_limiter_pushes_back_past_the_velocity_limit(omx_cfg):
    import dataclasses

    from services.arm_driver.control import JointLimiter

    # the velocity limit alone: every joint at 0.9 * vel_limit toward the self-collision keep-out would
    # (rightly) engage its braking envelope
    lim = JointLimiter(dataclasses.replace(omx_cfg, keepout=()), 2)
    vmax = omx_cfg.array("vel_limit")
    pos = np.zeros((2, 5))
    vel = np.stack([vmax * 0.9, -vmax * 1.5])  # row 0 under the limit, row 1 over it (negative direction)
    tau = np.zeros((2, 5))
    lim.enforce(pos, vel, tau, 1e-3)
    assert np.all(tau[0] == 0) and np.all(lim.active[0] == 0)
    assert np.allclose(tau[1], omx_cfg.vel_limit_damping * 0.5 * vmax) and np.all(lim.active[1] == 1)
    cur = np.full((2, 5), 50.0)
    lim.clip_current(cur)
    assert np.allclose(cur, omx_cfg.array("current_limit"))


def _force_first(cfg, band: float, soft: float, joint: str = "gripper"):  # noqa: ANN001, ANN202
    j = cfg.joints.index(joint)
    gains = list(cfg.gains)
    gains[j] = dataclasses.replace(gains[j], auto_band=band, auto_soft=soft)
    return dataclasses.replace(cfg, gains=tuple(gains)), j


def test_force_first_softens_position_coupling_only_inside_the_band(omx_cfg):
    """Follower torque reference vs the gripper's reference-angle offset: slope auto_soft*J_n/2*Kp inside
    +-auto_band, J_n/2*Kp beyond, continuous at the edge; other joints and auto_band 0 keep the plain law."""
    cfg, g = _force_first(omx_cfg, band=0.1, soft=0.1)
    fp = np.array([0.1, -0.2, 0.3, 0.2, 0.0])
    zeros = np.zeros(5)

    def tau_ref(c, offset: float) -> np.ndarray:  # noqa: ANN001
        ctl = PairController(c)
        _step_n(ctl, 5, fp, zeros, fp, zeros)  # observers at rest on these positions
        ctl.set_mode("autonomous")
        ref = fp.copy()
        ref[g] -= offset  # reference more closed than the follower by `offset`
        ref[0] += offset  # and an offset on j1, which is not force-first
        ctl.set_reference(ref, zeros, np.zeros(5))
        ctl.step(fp, zeros, fp, zeros)
        return ctl.tau_ref[1].copy()

    plain = {d: tau_ref(omx_cfg, d) for d in (0.0, 0.05, 0.1, 0.2)}
    soft = {d: tau_ref(cfg, d) for d in (0.0, 0.05, 0.1, 0.2)}
    gain = omx_cfg.array("j_n")[g] / 2 * omx_cfg.array("kp")[g]  # N*m/rad of the plain law
    slope_plain = (plain[0.05][g] - plain[0.0][g]) / 0.05
    slope_in = (soft[0.05][g] - soft[0.0][g]) / 0.05
    slope_out = (soft[0.2][g] - soft[0.1][g]) / 0.1
    assert slope_plain == pytest.approx(-gain, rel=1e-6)
    assert slope_in == pytest.approx(0.1 * slope_plain, rel=1e-6)
    assert slope_out == pytest.approx(slope_plain, rel=1e-6)
    assert soft[0.1][g] == pytest.approx(0.1 * plain[0.1][g], rel=1e-6)  # continuous at the band edge
    for d in plain:  # j1 has no band: the same law in both configs
        assert soft[d][0] == pytest.approx(plain[d][0], rel=1e-9)


def test_force_first_tick_allocates_nothing(omx_cfg):
    cfg, _ = _force_first(omx_cfg, band=0.1, soft=0.1)
    ctl = PairController(cfg)
    rng = np.random.default_rng(1)
    lp, fp = rng.normal(0, 0.1, 5), rng.normal(0, 0.1, 5)
    lc, fc = rng.normal(0, 0.1, 5), rng.normal(0, 0.1, 5)
    ctl.set_mode("autonomous")
    _step_n(ctl, 60, lp, lc, fp, fc)
    peak = _peak_tick_alloc(ctl, lp, lc, fp, fc)
    assert peak < 250, f"a force-first tick allocated up to {peak} B"


def _peak_tick_alloc(ctl, lp, lc, fp, fc, ticks: int = 100) -> int:  # noqa: ANN001
    """The most bytes one tick had allocated at its peak, over `ticks` ticks."""
    tracemalloc.start()
    peak = 0
    for _ in range(ticks):
        tracemalloc.reset_peak()
        before, _ = tracemalloc.get_traced_memory()
        ctl.step(lp, lc, fp, fc)
        peak = max(peak, tracemalloc.get_traced_memory()[1] - before)
    tracemalloc.stop()
    return peak


def test_force_first_fields_are_checked(tmp_path, omx_cfg):
    text = Path(omx_cfg.source).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[joints.gripper]\n", "[joints.gripper]\nauto_soft = 1.5\n"))
    with pytest.raises(ConfigError, match="joints.gripper.auto_soft"):
        load_robot_config(bad)
    bad.write_text(text.replace("[joints.gripper]\n", "[joints.gripper]\nauto_band = -0.1\n"))
    with pytest.raises(ConfigError, match="joints.gripper.auto_band"):
        load_robot_config(bad)


@pytest.mark.parametrize("backend", ["numpy", "c"])
def test_force_joints_run_the_position_law_on_the_others(omx_cfg, backend):
    """force_joints = gripper: with a full reference the arm joints get exactly the unilateral law's torque
    reference (as a position-only reference gives them), the gripper exactly the 4ch law's; the C tick
    (the one that runs wherever it is built) allocates nothing."""
    from services.arm_driver.control import fast

    if backend == "c" and fast._pairfast is None:
        pytest.skip("the C extension is not built here")
    rng = np.random.default_rng(7)
    fp = np.array([0.1, -0.2, 0.3, 0.2, 0.0])  # clear of every wall and keep-out plane
    lp = fp + rng.normal(0, 0.02, 5)
    lc, fc = rng.normal(0, 0.1, 5), rng.normal(0, 0.1, 5)
    ref = (fp + rng.normal(0, 0.05, 5), rng.normal(0, 0.3, 5), rng.normal(0, 0.2, 5))

    def tau_ref(force_joints, position_only: bool = False) -> np.ndarray:  # noqa: ANN001
        ctl = PairController(omx_cfg, backend=backend)
        ctl.set_force_joints(force_joints)
        _step_n(ctl, 20, lp, lc, fp, fc)
        ctl.set_mode("autonomous", position_only=position_only)
        ctl.set_reference(*ref)
        ctl.step(lp, lc, fp, fc)
        return ctl.tau_ref[1].copy()

    four_ch, position, grip = tau_ref(None), tau_ref(None, position_only=True), tau_ref(("gripper",))
    assert np.array_equal(grip[:4], position[:4])
    assert grip[4] == four_ch[4]
    assert not np.allclose(four_ch[:4], position[:4])  # the two laws differ here, so the check can fail
    assert np.array_equal(tau_ref(list(omx_cfg.joints)), four_ch)  # every joint named: the paper's law
    assert np.array_equal(tau_ref(("gripper",), position_only=True), position)  # position-only wins

    ctl = PairController(omx_cfg, backend=backend)
    ctl.set_force_joints(("gripper",))
    assert ctl.force_joints == ("gripper",)
    ctl.set_mode("autonomous")
    ctl.set_reference(*ref)
    _step_n(ctl, 60, lp, lc, fp, fc)
    if backend == "c":
        peak = _peak_tick_alloc(ctl, lp, lc, fp, fc)
        assert peak < 250, f"a force-joints tick allocated up to {peak} B"
    with pytest.raises(ValueError, match=r"force_joints: unknown joint\(s\) 'wrist'.*allowed: j1"):
        ctl.set_force_joints(("gripper", "wrist"))
    assert ctl.force_joints == ("gripper",)  # a refused setting leaves the last one
