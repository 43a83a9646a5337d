"""The driver's tick itself (services.arm_driver.rig): it allocates nothing per tick in any mode, and on
hardware the controller integrates over the period the loop really took, not the nominal 1 ms.

Real MuJoCo physics and SimBuses throughout; the jittered clock is a pacer that hands the controller the
period it also advanced the world by."""

from __future__ import annotations

import threading
import tracemalloc

import numpy as np
import pytest

from common.realtime import RateKeeper
from common.timing import TICK_NS
from services.arm_driver.chunk_executor import TimedChunk
from services.arm_driver.control import load_robot_config
from services.arm_driver.rig import bare_sim_rig, run_rig

HOME = np.array([0.0, -0.2, 0.3, 0.5, 0.2])


@pytest.fixture
def rig():  # noqa: ANN201
    r = bare_sim_rig(load_robot_config("omx"))
    for role in ("leader", "follower"):
        r.sim.world.set_joint_positions(role, HOME)
    yield r
    r.close()


def _chunks(rig, p, n: int = 5) -> None:  # noqa: ANN001
    """n overlapping 1 s plans holding the current pose, one every 10 rows (ensembling keeps them all)."""
    now = rig.now_ns()
    for i in range(n):
        ref = np.zeros((100, 3, p.controller.cfg.n))
        ref[:, 0, :] = p.fp
        p.executor.submit(TimedChunk(now + i * 10_000_000, 10_000_000, ref, False, obs_t_ns=now))


@pytest.mark.parametrize("mode", ["teleop", "hold", "unilateral", "idle", "auto-blend", "auto-ensemble",
                                  "replay"])
def test_the_driver_tick_allocates_nothing(rig, mode: str) -> None:  # noqa: ANN001
    d = rig.driver
    p = d.pairs[0]
    if mode == "auto-ensemble":
        p.executor.ensemble_m, p.executor.max_chunks = 0.1, 100
    d.set_mode(p, {"auto-blend": "autonomous", "auto-ensemble": "autonomous"}.get(mode, mode))
    if mode.startswith("auto") or mode == "replay":
        _chunks(rig, p)
    for _ in range(200):
        rig.tick(rig.now_ns())
        rig.discard_output()
    assert p.law == ("autonomous" if mode.startswith("auto") else mode)
    peaks = np.zeros(300)
    tracemalloc.start()
    try:
        # Traced warm-up past the state-block pool (32 buffers): a buffer holds its last block's ints until it
        # is reused, so only once every buffer went round under tracing does a count of what is kept hold.
        for _ in range(400):
            rig.tick(rig.now_ns())
            rig.discard_output()
        start, _ = tracemalloc.get_traced_memory()
        for k in range(300):
            tracemalloc.reset_peak()
            before, _ = tracemalloc.get_traced_memory()
            d.step(rig.now_ns())  # read -> references -> control -> safety -> write -> record
            peaks[k] = tracemalloc.get_traced_memory()[1] - before
            rig.sim.after_tick(d)  # physics
            rig.discard_output()
        kept = tracemalloc.get_traced_memory()[0] - start
    finally:
        tracemalloc.stop()
    # What remains per tick is Python boxing a few ints and floats (~30 B each, freed at once). A temporary
    # [3, 5] array made and dropped in every tick lifts the median to ~450 B (tried). The median and a
    # count, not the largest tick: tracemalloc counts every thread of the process, and in CI one tick of 300
    # once showed 2076 B among 264-296 (not reproduced alone: most likely another thread of the xdist worker,
    # left by an earlier test file, allocating in that window; the message lists the threads). An allocation
    # the tick makes on every tick, or on every few, still fails this.
    over = int((peaks >= 450).sum())
    threads = sorted(t.name for t in threading.enumerate())
    assert np.median(peaks) < 400 and over <= 3, (
        f"{mode}: median tick allocated {np.median(peaks):.0f} B, {over} of 300 ticks >= 450 B (largest "
        f"{peaks.max():.0f} B); threads in the process: {threads}")
    assert kept < 1024, f"{mode}: {kept} B kept over 300 ticks"


class _JitteredClock:
    """A pacer for a loop that cannot hold its 1 kHz: ticks last 1, 1.5 or 2 ms at random. The world is
    advanced by exactly that much, and the controller is told it (measure=True) or left on the nominal
    period (measure=False)."""

    def __init__(self, world, measure: bool, seed: int = 0) -> None:  # noqa: ANN001
        self.world, self.measure = world, measure
        self.rng = np.random.default_rng(seed)
        self.rate = RateKeeper(1000.0)
        self._dt = 1e-3

    def reset(self) -> None:
        self._next()

    def _next(self) -> None:
        self._dt = float(self.rng.choice([1.0e-3, 1.5e-3, 2.0e-3]))
        self.world.model.opt.timestep = self._dt  # this tick's physics spans the period that really passed

    def dt(self) -> float | None:
        return self._dt if self.measure else None

    def wait(self) -> None:
        self._next()

    def stats(self) -> dict[str, float]:
        return {}


def _velocity_error(measure: bool) -> float:
    r = bare_sim_rig(load_robot_config("omx"))
    world = r.sim.world
    try:
        for role in ("leader", "follower"):
            world.set_joint_positions(role, HOME)
        p = r.driver.pairs[0]
        r.driver.set_mode(p, "teleop")
        k_h = np.array([3.0, 4.0, 3.0, 1.5, 0.05])
        err = []
        t = [0.0]

        def hand_and_log() -> bool:
            t[0] += world.model.opt.timestep
            target = HOME + 0.4 * np.sin(2 * np.pi * 0.8 * t[0])
            world.set_hand_torque("leader", k_h * (target - world.joint_positions("leader")))
            true_vel = world.data.qvel[world.bus("leader").dof_adr] * world.bus("leader").scale
            err.append(p.controller.leader.vel[:4] - true_vel[:4])
            r.discard_output()
            return False

        run_rig(r, _JitteredClock(world, measure), max_ticks=3000, until=hand_and_log)
        # a 25-tick average keeps the estimate's systematic error and drops the encoder-count noise
        e = np.array(err[500:])
        box = np.ones(25) / 25
        smooth = np.array([np.convolve(e[:, j], box, "valid") for j in range(e.shape[1])])
        return float(np.sqrt((smooth**2).mean()))
    finally:
        r.close()


def test_the_measured_period_reaches_the_controller() -> None:
    """With ticks of 1-2 ms, the pseudo-derivative is only right when it divides by the period that passed:
    told the real dt, the velocity estimate tracks the true joint velocity; left on the nominal 1 ms, it
    reads every motion about 1.5x too fast."""
    measured, nominal = _velocity_error(True), _velocity_error(False)
    assert measured < 0.5 * nominal, (measured, nominal)


def test_rate_keeper_reports_the_last_real_period() -> None:
    rk = RateKeeper(1000.0)
    assert rk.last_period() is None
    for _ in range(3):
        rk.keep_time()
    last = rk.last_period()
    assert last is not None and last == pytest.approx(rk.periods()[-1])
    assert last > 0.0 and TICK_NS == 1_000_000
