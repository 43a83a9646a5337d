"""The compiled controller tick (control/_pairfast.c via fast.py) against the numpy reference (pair.py): the
same outputs and estimates within 1e-12 over 10 s of 1 kHz ticks in every mode, mode changes and blends,
variable dt, walls, keep-out planes and over-speed included; no allocation per tick; and the numpy path chosen
(and said so) where the extension is absent or switched off."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import threading
import tracemalloc

import numpy as np
import pytest

from services.arm_driver.control import MODES, PairController, load_robot_config
from services.arm_driver.control import fast as fast_mod
from services.arm_driver.control.config import KeepoutPlane

pytestmark = pytest.mark.skipif(fast_mod._pairfast is None, reason="the C extension is not built here")

TOL = 1e-12
# (mode, position_only) in the order the schedule walks them; every mode and both autonomous variants
SCHEDULE = [("teleop", False), ("autonomous", False), ("hold", False), ("replay", False),
            ("autonomous", True), ("unilateral", False), ("estop", False), ("idle", False), ("teleop", False),
            ("replay", True), ("hold", False), ("autonomous", False)]


def _pair(cfg):  # noqa: ANN001, ANN202
    c, ref = PairController(cfg), PairController(cfg, backend="numpy")
    assert c.backend == "c" and type(c).__name__ == "CompiledPairController"
    assert ref.backend == "numpy" and type(ref) is PairController
    return c, ref


def _states(cfg, ticks: int, seed: int):  # noqa: ANN001, ANN202
    """Random-walk positions that wander into the soft walls and past the speed limit, with noisy currents and
    occasional jumps (a bus glitch), per tick: (lp, lc, fp, fc, dt)."""
    rng = np.random.default_rng(seed)
    lo, hi = cfg.array("pos_min"), cfg.array("pos_max")
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    n = cfg.n
    x = np.zeros((2, n))
    v = np.zeros((2, n))
    for k in range(ticks):
        v = 0.995 * v + rng.normal(0, 0.4, (2, n))
        x = np.clip(x + v * 1e-3, -1.05, 1.05)  # normalized: beyond +-0.97 or so is inside a wall
        if rng.random() < 0.002:
            x[rng.integers(2)] = rng.uniform(-1.05, 1.05, n)
        pos = mid + half * x
        cur = rng.normal(0, 0.5, (2, n))
        dt = [1e-3, 1e-3, 1e-3, 1.7e-3, 4e-4, 0.02][k % 6] if k % 7 else rng.uniform(2e-4, 3e-3)
        yield pos[0].copy(), cur[0].copy(), pos[1].copy(), cur[1].copy(), dt


def _compare(c, ref, what: str) -> float:  # noqa: ANN001
    worst = 0.0
    for name, a, b in (("i_leader", c.leader.i_cmd, ref.leader.i_cmd), ("i_follower", c.follower.i_cmd,
                                                                          ref.follower.i_cmd),
                       ("pos", c.obs.pos, ref.obs.pos), ("vel", c.obs.vel, ref.obs.vel),
                       ("tau", c.obs.tau_res, ref.obs.tau_res), ("tau_dis", c.obs.tau_dis, ref.obs.tau_dis),
                       ("tau_m", c.obs.tau_m, ref.obs.tau_m), ("tau_ref", c.tau_ref, ref.tau_ref),
                       ("active", c.limiter.active, ref.limiter.active),
                       ("braking", c.limiter.braking, ref.limiter.braking),
                       ("plane_dist", c.limiter.plane_dist, ref.limiter.plane_dist),
                       ("plane_speed", c.limiter.plane_speed, ref.limiter.plane_speed),
                       ("plane_active", c.limiter.plane_active, ref.limiter.plane_active),
                       ("plane_braking", c.limiter.plane_braking, ref.limiter.plane_braking)):
        err = float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b)), initial=0.0))  # no planes: empty
        assert err <= TOL, f"{what}: {name} differs by {err:.3g} (c {a}, numpy {b})"
        worst = max(worst, err)
    return worst


def _run(cfg, ticks: int, seed: int, switch_every: int,  # noqa: ANN001
         force_joints: tuple[str, ...] = ()) -> tuple[float, set[str], int, int]:
    c, ref = _pair(cfg)
    for ctl in (c, ref):
        ctl.set_force_joints(force_joints)
    rng = np.random.default_rng(seed + 1)
    seen, worst, walls, brakes, planes = set(), 0.0, 0, 0, 0
    for k, (lp, lc, fp, fc, dt) in enumerate(_states(cfg, ticks, seed)):
        if k % switch_every == 0:
            mode, pos_only = SCHEDULE[(k // switch_every) % len(SCHEDULE)]
            c.set_mode(mode, position_only=pos_only)
            ref.set_mode(mode, position_only=pos_only)
            seen.add(mode)
        if k == ticks // 2:  # a restart from rest halfway (the driver does this after a torque-off)
            c.reset()
            ref.reset()
        if c.mode in ("autonomous", "replay") and k % 10 == 0:
            r = (fp + rng.normal(0, 0.05, cfg.n), rng.normal(0, 0.5, cfg.n), rng.normal(0, 0.2, cfg.n))
            c.set_reference(*r)
            ref.set_reference(*r)
        use_dt = None if k % 5 == 0 else dt  # the nominal period some ticks, a measured one the others
        il, if_ = c.step(lp, lc, fp, fc, dt=use_dt)
        jl, jf = ref.step(lp, lc, fp, fc, use_dt)
        assert np.shares_memory(il, c._out) and np.shares_memory(jl, ref._out)
        worst = max(worst, _compare(c, ref, f"tick {k}, {c.mode}"))
        walls += int(c.limiter.active.any())
        brakes += int(c.limiter.braking.any())
        planes += int(c.limiter.plane_active.any())
    assert c.ticks == ref.ticks
    assert brakes > 20, f"only {brakes} ticks braked on the envelope: the limiter went untested"
    return worst, seen, walls, planes


def _with_crossing_planes(cfg):  # noqa: ANN001, ANN202
    """cfg with, besides its own keep-out planes, two that the random walk of _states crosses often: one
    through the middle of the box over three joints, one near the upper corner of two (where it meets their
    joint walls)."""
    lo, hi = cfg.array("pos_min"), cfg.array("pos_max")
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    j = cfg.joints
    a1 = ((j[1], 1.0), (j[2], -0.5), (j[3], 0.8))
    b1 = sum(c * mid[j.index(n)] for n, c in a1) + 0.2
    a2 = ((j[2], 1.0 / half[2]), (j[3], 1.0 / half[3]))
    b2 = sum(c * mid[j.index(n)] for n, c in a2) + 1.4
    extra = (KeepoutPlane("test_middle", a1, b1), KeepoutPlane("test_corner", a2, b2))
    return dataclasses.replace(cfg, keepout=cfg.keepout + extra)


@pytest.mark.parametrize("robot", ["omx", "alpha"])
def test_compiled_tick_matches_numpy_over_10s_in_every_mode(robot):
    cfg = load_robot_config(robot)
    cfg = dataclasses.replace(cfg, gains=tuple(dataclasses.replace(g, auto_band=0.05, auto_soft=0.3)
                                               if j == cfg.n - 1 else g for j, g in enumerate(cfg.gains)))
    cfg = _with_crossing_planes(cfg)
    worst, seen, walls, planes = _run(cfg, 10_000, seed=3, switch_every=400)  # the 10 s of ticks
    assert seen == set(MODES), f"schedule missed {set(MODES) - seen}"
    assert walls > 100, f"only {walls} ticks reached a wall or the speed limit: the limiter went untested"
    assert planes > 100, f"only {planes} ticks reached a keep-out plane: the keep-out went untested"
    print(f"{robot}: worst relative difference {worst:.2e} over 10000 ticks, {planes} at a keep-out plane")


def test_compiled_tick_matches_numpy_with_no_keepout_planes():
    cfg = dataclasses.replace(load_robot_config("omx"), keepout=())
    worst, seen, _, planes = _run(cfg, 3_000, seed=4, switch_every=250)
    assert planes == 0 and worst <= TOL and {"teleop", "autonomous", "hold"} <= seen


def test_compiled_tick_matches_numpy_with_force_on_the_gripper_only():
    # autonomous and replay with a full reference: the arm joints on the position law, the gripper on 4ch
    cfg = _with_crossing_planes(load_robot_config("omx"))
    worst, seen, _, _ = _run(cfg, 3_000, seed=6, switch_every=250, force_joints=("gripper",))
    assert {"autonomous", "replay"} <= seen and worst <= TOL


def test_compiled_tick_matches_numpy_with_model_compensation():
    cfg = _with_crossing_planes(dataclasses.replace(load_robot_config("omx"), compensation="model"))
    worst, seen, _, _ = _run(cfg, 2_000, seed=5, switch_every=150)
    assert {"teleop", "autonomous", "hold", "replay", "unilateral", "estop", "idle"} <= seen
    assert worst <= TOL


def _tick_allocations(c, x: list[np.ndarray], ticks: int = 100) -> tuple[np.ndarray, int]:  # noqa: ANN001
    """Per tick, the peak bytes allocated during c.step(*x); and the bytes still held after all the ticks."""
    lp, lc, fp, fc = x
    step = c.step
    peaks = np.zeros(ticks)  # preallocated, so the measuring itself keeps nothing
    tracemalloc.start()
    start, _ = tracemalloc.get_traced_memory()
    for k in range(ticks):
        tracemalloc.reset_peak()
        before, _ = tracemalloc.get_traced_memory()
        step(lp, lc, fp, fc, 1.1e-3)
        peaks[k] = tracemalloc.get_traced_memory()[1] - before
    end, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peaks, end - start


def test_numpy_tick_allocates_no_array(omx_cfg):
    """The numpy reference tick boxes a few Python floats (about 50 B each, freed at once) but builds no
    array: a temporary [2, 5] float64 array alone is about 190 B, and np.matmul(out=) made ~460 B of them
    per tick in the keep-out planes' check until it became np.dot."""
    rng = np.random.default_rng(0)
    x = [rng.normal(0, 0.1, 5) for _ in range(4)]
    for mode in ("teleop", "hold", "autonomous", "unilateral", "replay", "estop", "idle"):
        c = PairController(omx_cfg, backend="numpy")
        c.set_force_joints(("gripper",))  # the position-law mask's path too
        c.set_mode(mode)
        for _ in range(60):
            c.step(*x, dt=1.1e-3)
        peaks, kept = _tick_allocations(c, x)
        assert np.median(peaks) <= 256, f"{mode}: a numpy tick allocated {np.median(peaks):.0f} B (median)"
        assert kept < 256, f"{mode}: {kept} B kept over 100 ticks"


def test_compiled_step_allocates_nothing_and_accepts_what_numpy_accepts(omx_cfg):
    c, ref = _pair(omx_cfg)
    rng = np.random.default_rng(0)
    x = [rng.normal(0, 0.1, 5) for _ in range(4)]
    for mode in ("teleop", "hold", "autonomous", "unilateral", "replay", "estop", "idle"):
        c.set_mode(mode)
        for _ in range(60):
            c.step(*x, dt=1.1e-3)
        peaks, kept = _tick_allocations(c, x)
        # nothing at all: the numpy tick boxes a float scalar or two; the C tick touches no Python object.
        # tracemalloc counts every Python thread of the process, so a thread left by an earlier test in the
        # same worker may show in a tick or two; a tick that allocates does so on every one of the 100
        allocating = int(np.count_nonzero(peaks))
        threads = sorted(t.name for t in threading.enumerate())
        assert np.median(peaks) == 0 and allocating <= 3, (
            f"{mode}: {allocating} of {len(peaks)} C ticks allocated (up to {peaks.max():.0f} B); "
            f"threads {threads}")
        assert kept < 256, f"{mode}: {kept} B kept over 100 ticks"
    # lists, float32 and a broadcast scalar take the coercing path and give what numpy's copyto gives
    c, ref = _pair(omx_cfg)
    c.set_mode("teleop")
    ref.set_mode("teleop")
    for args in ([list(v) for v in x], [v.astype(np.float32) for v in x], [0.1, x[1], x[2][::-1].copy(), 0.0],
                 [x[0][::1], x[1], np.asfortranarray(x[2]), x[3]]):
        a, b = c.step(*args), ref.step(*args)
        assert np.allclose(a[0], b[0], rtol=0, atol=TOL) and np.allclose(a[1], b[1], rtol=0, atol=TOL)
    before = c._out.copy()
    with pytest.raises(ValueError, match="leader_pos: expected 5 floats"):
        c.step(np.zeros(4), x[1], x[2], x[3])
    with pytest.raises(TypeError):
        c.step(x[0], x[1], x[2])
    with pytest.raises(TypeError):
        c.step(*x, period=1e-3)
    assert np.array_equal(c._out, before), "a rejected call changed the commanded current"


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k != fast_mod.ENV}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**e, **env})


_REPORT = ("import numpy as np\n"
           "from services.arm_driver.control import PairController, load_robot_config\n"
           "c = PairController(load_robot_config('omx')); c.set_mode('teleop')\n"
           "c.step(np.zeros(5), np.zeros(5), np.full(5, 0.1), np.zeros(5))\n"
           "print(type(c).__name__, c.backend, '|', c.backend_reason, '|', float(c.follower.i_cmd[0]))\n")
# what an install without a compiler looks like: the extension module cannot be imported
_NO_EXTENSION = "import sys; sys.modules['services.arm_driver.control._pairfast'] = None\n"


def test_numpy_path_runs_where_the_extension_is_absent_or_switched_off():
    default = _python(_REPORT)
    assert default.returncode == 0, default.stderr
    assert default.stdout.startswith("CompiledPairController c |")
    i_c = float(default.stdout.split("|")[-1])

    off = _python(_REPORT, BIACT_CONTROLLER="numpy")
    assert off.returncode == 0, off.stderr
    assert off.stdout.startswith("PairController numpy |") and "BIACT_CONTROLLER" in off.stdout

    absent = _python(_NO_EXTENSION + _REPORT)
    assert absent.returncode == 0, absent.stderr
    assert absent.stdout.startswith("PairController numpy |") and "extension not built" in absent.stdout
    assert abs(float(absent.stdout.split("|")[-1]) - i_c) <= TOL  # and it computes the same

    required = _python(_NO_EXTENSION + _REPORT, BIACT_CONTROLLER="c")
    assert required.returncode != 0 and "backend 'c' asked for" in required.stderr

    bad = _python(_REPORT, BIACT_CONTROLLER="fortran")
    assert bad.returncode != 0 and "BIACT_CONTROLLER='fortran': allowed auto, c, numpy" in bad.stderr
    with pytest.raises(ValueError, match="backend='gpu': allowed"):
        PairController(load_robot_config("omx"), backend="gpu")
