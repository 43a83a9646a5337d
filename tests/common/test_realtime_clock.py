"""common.realtime and common.clock. Only medians, counts and hard invariants are asserted (VM freezes)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from common import keys
from common.clock import DeploymentClock, RealtimeClock, SimClock
from common.messages import Clock
from common.realtime import RateKeeper, hold_wake_latency
from common.transport import TypedPublisher


def test_rate_keeper_median_period_is_the_nominal_period():
    rk = RateKeeper(500.0)
    for _ in range(300):
        rk.keep_time()
    stats = rk.stats()
    assert stats["frames"] == 300
    assert abs(stats["median_period_s"] - 0.002) < 0.0002  # a median, not a tail


def test_after_a_freeze_the_grid_is_rebased_not_caught_up():
    rk = RateKeeper(1000.0)
    for _ in range(20):
        rk.keep_time()
    time.sleep(0.05)  # a 50-period stall, as the VM or a GC pause produces
    assert rk.keep_time() is True  # that tick is late
    before = rk.frame
    t0 = time.perf_counter()
    for _ in range(10):
        rk.keep_time()
    elapsed = time.perf_counter() - t0
    periods = rk.periods()[before:]
    # Catching up would fire these 10 ticks back to back (50 grid points are overdue): well under 1 ms.
    # Re-based, they take their ~10 ms. Only a median-like count is asserted, never a tail.
    assert elapsed > 0.005
    assert np.count_nonzero(periods < 0.0005) <= 5
    assert rk.missed >= 1


def test_small_delays_keep_the_grid():
    rk = RateKeeper(200.0)  # 5 ms period
    for _ in range(3):
        rk.keep_time()
    deadline = rk.next_deadline
    time.sleep(0.007)  # the work of this tick overran its deadline (2 ms after sleeping 5 ms)
    rk.keep_time()
    overshoot = rk.last_tick - deadline
    if overshoot < 0.005:  # less than a period late: still on the original grid
        assert abs(rk.next_deadline - (deadline + 0.005)) < 1e-9
    else:  # the VM froze on top of it: the grid point is gone, so it re-based on now
        assert abs(rk.next_deadline - (rk.last_tick + 0.005)) < 1e-9


def test_monitor_time_only_measures():
    rk = RateKeeper(100.0)
    t0 = time.perf_counter()
    for _ in range(5):
        rk.monitor_time()
    assert time.perf_counter() - t0 < 0.005  # it never sleeps
    for _ in range(5):
        time.sleep(0.01)
        rk.monitor_time()
    assert rk.frame == 10
    assert np.median(rk.periods()[5:]) >= 0.01


def test_config_realtime_process_degrades_quietly():
    # In a child process: SCHED_FIFO must not leak into the test runner (it would starve other processes).
    code = (
        "import json; from common.realtime import config_realtime_process as c;"
        "print(json.dumps([c(), c(cores=[0], priority=1), c(cores=[9999], priority=10**6)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    plain, asked, impossible = json.loads(out.stdout)
    assert {k: plain[k] for k in ("affinity", "fifo", "gc_disabled")} == dict.fromkeys(
        ("affinity", "fifo", "gc_disabled"), False)
    assert set(asked) == {"affinity", "fifo", "gc_disabled", "timer_slack", "wake_latency"}
    assert plain["wake_latency"] is False and asked["wake_latency"] is False  # not asked for: not held
    assert impossible["affinity"] is False and impossible["fifo"] is False


def test_wake_latency_hold_is_visible_while_held_and_refused_cleanly(tmp_path):
    # A child process holds the request and reads the kernel's effective value back through the same
    # device: while held it can be no higher than what was asked. Where the device is not writable (not
    # root) the hold must say no without raising. A path that is not a device is refused the same way.
    code = (
        "import json, os; from common import realtime as r;"
        "ok = r.hold_wake_latency(0); eff = None\n"
        "if ok:\n"
        "    fd = os.open(r.CPU_DMA_LATENCY, os.O_RDONLY)\n"
        "    eff = int.from_bytes(os.read(fd, 4), 'little', signed=True)\n"
        "held = r.wake_latency_held(); r.release_wake_latency()\n"
        f"bad = r.hold_wake_latency(5, path={str(tmp_path / 'missing' / 'x')!r})\n"
        "print(json.dumps([ok, eff, held, r.wake_latency_held(), bad]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    ok, eff, held, after, bad = json.loads(out.stdout)
    writable = os.access("/dev/cpu_dma_latency", os.W_OK)
    assert ok is writable
    if ok:
        assert eff == 0 and held == 0
    assert after is None and bad is False
    with pytest.raises(ValueError, match="must be >= 0"):
        hold_wake_latency(-1)


def test_clocks():
    rt = RealtimeClock()
    assert isinstance(rt, DeploymentClock) and abs(rt.now_ns() - time.time_ns()) < 1_000_000_000
    sim = SimClock()
    assert not sim.started and sim.now_ns() == 0
    sim.set(5_000_000, tick=5)
    assert sim.started and sim.now_ns() == 5_000_000 and sim.tick == 5
    assert sim.wait_until(5_000_000, timeout=0.0)
    assert not sim.wait_until(6_000_000, timeout=0.01)


def test_sim_clock_follows_the_clock_topic(zenoh_pair, wait_for):
    a, b = zenoh_pair
    sim = SimClock().follow(b, "r1")
    pub = TypedPublisher(a, keys.clock("r1"))
    assert wait_for(lambda: pub.matching)
    for tick in range(1, 4):
        pub.put(Clock(rig="r1", tick=tick, t_ns=tick * 1_000_000))
    pub.put_bytes(b"garbage")
    assert sim.wait_until(3_000_000, timeout=5.0)
    assert sim.tick == 3
    assert wait_for(lambda: sim.counters.get("invalid") == 1)
    sim.close()
