"""Fixed-rate loops (after openpilot's common/realtime.py, without its platform imports).

`RateKeeper(rate_hz)` paces a loop on a fixed grid of deadlines: `keep_time()` sleeps until shortly before
the next deadline and spins the rest (time.sleep alone overshoots by tens of µs on Linux), then moves the
deadline forward by exactly one period, so there is no drift. A tick that wakes more than half a period
late counts as a missed deadline. A tick so late that the next grid deadline has already passed RE-BASES
the grid on now: after a VM freeze or a GC pause the loop continues at its normal period instead of firing
a burst of back-to-back ticks to catch up (a burst would send a bus a flood of stale commands). Smaller
delays keep the grid, so a steady wake-up latency (a loaded machine) costs nothing: re-basing on every
slightly late tick would instead turn that latency into a long period on every tick. `monitor_time()` only
measures, for loops paced by their input (policy server, recorder).

Spinning is OFF by default. With the timer slack cut to 1 ns (reduce_timer_slack, applied by the first
keep_time) a sleep overshoots little, which the fixed grid absorbs, so the median period is exact without a
spin. On a shared CPU a spin makes misses worse, not better: a task that stays awake longer each tick is
preempted more often by the other runnable tasks (docs/choices.md has the measurement). On an isolated core,
pass spin_s (the longest spin; the spin used adapts to the measured sleep overshoot).

Real periods are kept in a preallocated ring so `stats()` can report a median and counts without allocating
per tick. `config_realtime_process()` asks for SCHED_FIFO and CPU affinity, and quietly does without when
the process is not permitted (under a hypervisor it may not help at all).

`hold_wake_latency(us)` is the other half of a real-time host setup (cyclictest does it by default): a PM QoS
request through /dev/cpu_dma_latency that keeps every CPU out of idle states slower to leave than `us`. With 0
the idle CPUs poll instead of halting. A halted (v)CPU wakes into cold caches, so a subscriber woken 100 times
a second pays several times the hot-loop cost of a decode, and the 1 kHz loop misses more ticks
(docs/choices.md). The price is power (idle CPUs spin), so it is a per-host setting
(hosts.<name>.wake_latency_us, -1 leaves the kernel's default). The request lives exactly as long as the open
file: the kernel drops it when the process exits or crashes, so it can never outlive the service.
"""

from __future__ import annotations

import ctypes
import gc
import logging
import os
import time
from collections.abc import Iterable

import numpy as np

log = logging.getLogger(__name__)

_RING = 1 << 14  # periods kept for stats(): ~16 s at 1 kHz
_MIN_SPIN_S = 20e-6
_PR_SET_TIMERSLACK = 29
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
_wake_hold: tuple[int, int] | None = None  # (fd, µs) of this process's PM QoS request


def reduce_timer_slack() -> bool:
    """Set this thread's timer slack to 1 ns (Linux prctl). The default 50 µs slack lets the kernel
    batch a sleep's wake-up that much late on top of its own latency, so the loop would have to spin for
    longer. Per-thread and harmless; False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class RateKeeper:
    """Paces (keep_time) or measures (monitor_time) a loop at rate_hz. Not thread-safe: one loop owns it."""

    def __init__(self, rate_hz: float, *, spin_s: float = 0.0, lag_tolerance: float = 0.1) -> None:
        """spin_s is the LONGEST spin before a deadline (default 0: see the module docstring). The spin
        actually used adapts to the measured sleep overshoot (about 1.5x its moving average + 20 µs)."""
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.spin_s = max(0.0, float(spin_s))
        self._spin = self.spin_s  # adaptive, <= spin_s
        self._overshoot = self.spin_s / 2  # moving average of sleep overshoot, s
        self._slack_done = False
        self.frame = 0  # ticks completed
        self.missed = 0  # deadlines overshot by more than half a period
        self.remaining = 0.0  # seconds left before the deadline when the last tick's work finished
        self._lag_tol = float(lag_tolerance)
        self._lag_limit = self.period * (1.0 + self._lag_tol)
        self._avg_dt = self.period
        self._start = time.perf_counter()
        self._next = self._start + self.period
        self._last = self._start
        self._dts = np.zeros(_RING)
        self._max_dt = 0.0

    @property
    def next_deadline(self) -> float:
        """The next deadline, on the time.perf_counter() clock."""
        return self._next

    @property
    def last_tick(self) -> float:
        """When the last tick returned, on the time.perf_counter() clock."""
        return self._last

    @property
    def lagging(self) -> bool:
        """True while the moving average of real periods exceeds the period by more than lag_tolerance."""
        return self._avg_dt > self._lag_limit

    def keep_time(self) -> bool:
        """Wait for the next deadline. Returns True if this tick was late (missed its deadline)."""
        if not self._slack_done:  # in the loop's own thread: timer slack is per thread
            reduce_timer_slack()
            self._slack_done = True
        now = time.perf_counter()
        self.remaining = self._next - now
        deadline = self._next
        sleep_s = self.remaining - self._spin
        if sleep_s > 0:
            time.sleep(sleep_s)
            now = time.perf_counter()
            # Clamp so one VM freeze does not inflate the estimate; adapt slowly (~50 ticks).
            over = min(now - (deadline - self._spin), self.spin_s)
            self._overshoot += 0.02 * (over - self._overshoot)
            self._spin = min(self.spin_s, max(_MIN_SPIN_S, 1.5 * self._overshoot + _MIN_SPIN_S))
        else:
            now = time.perf_counter()
        while now < deadline:  # spin: sub-100 µs wake-up precision that sleep() cannot give
            now = time.perf_counter()
        return self._advance(now, deadline)

    def _advance(self, now: float, deadline: float) -> bool:
        overshoot = now - deadline
        late = overshoot > 0.5 * self.period
        if late:
            self.missed += 1
        if overshoot >= self.period:
            self._next = now + self.period  # re-base: the grid point is gone, do not catch up
        else:
            self._next = deadline + self.period
        self._record(now)
        return late

    def monitor_time(self) -> bool:
        """Record one tick without waiting (for input-paced loops). Returns True if the period was overrun."""
        now = time.perf_counter()
        self.remaining = self._next - now
        return self._advance(now, self._next)

    def _record(self, now: float) -> None:
        dt = now - self._last
        self._last = now
        self._dts[self.frame % _RING] = dt
        self.frame += 1
        if dt > self._max_dt:
            self._max_dt = dt
        self._avg_dt += 0.05 * (dt - self._avg_dt)  # ~20-tick moving average, as openpilot's lagging

    def last_period(self) -> float | None:
        """The real period of the last tick in seconds (from the tick before it), None before the second
        tick: what a controller on hardware integrates over."""
        return float(self._dts[(self.frame - 1) % _RING]) if self.frame > 1 else None

    def reset(self) -> None:
        """Start a fresh grid and fresh statistics from now (e.g. after a deliberate pause)."""
        self.__init__(self.rate_hz, spin_s=self.spin_s, lag_tolerance=self._lag_tol)

    def periods(self) -> np.ndarray:
        """The most recent real periods in seconds (up to 16384), oldest first (a copy)."""
        n = min(self.frame, _RING)
        if self.frame <= _RING:
            return self._dts[:n].copy()
        i = self.frame % _RING
        return np.concatenate([self._dts[i:], self._dts[:i]])

    def stats(self) -> dict[str, float]:
        """median_period_s, ticks_over_1p5 (periods > 1.5x nominal), missed, max_dt_s, frames, over the kept
        window (missed and max_dt_s over the whole run)."""
        dts = self.periods()
        return {
            "frames": float(self.frame),
            "median_period_s": float(np.median(dts)) if dts.size else 0.0,
            "ticks_over_1p5": float(np.count_nonzero(dts > 1.5 * self.period)),
            "missed": float(self.missed),
            "max_dt_s": float(self._max_dt),
            "lagging": float(self.lagging),
            "spin_s": float(self._spin),
        }


def hold_wake_latency(us: int = 0, path: str = CPU_DMA_LATENCY) -> bool:
    """Ask that no CPU take longer than `us` µs to leave idle, for the rest of this process's life (see the
    module docstring). Idempotent: a second call replaces the first request. False (with a log line saying
    why) where the file is missing or not writable: the service runs on, only with slower wake-ups."""
    global _wake_hold
    if us < 0:
        raise ValueError(f"wake latency {us} µs: must be >= 0 (-1 in a config means: do not hold)")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        log.info("wake latency %d µs not held: %s: %s (needs write access; runs on with the default)",
                 us, path, exc.strerror or exc)
        return False
    try:
        os.write(fd, int(us).to_bytes(4, "little", signed=True))
    except OSError as exc:
        os.close(fd)
        log.info("wake latency %d µs not held: writing %s: %s", us, path, exc.strerror or exc)
        return False
    release_wake_latency()
    _wake_hold = (fd, int(us))
    return True


def wake_latency_held() -> int | None:
    """The µs this process currently requests, or None."""
    return None if _wake_hold is None else _wake_hold[1]


def release_wake_latency() -> None:
    """Withdraw this process's request (closing the file is the withdrawal)."""
    global _wake_hold
    if _wake_hold is not None:
        fd, _wake_hold = _wake_hold[0], None
        os.close(fd)


def config_realtime_process(
    cores: int | Iterable[int] | None = None,
    priority: int | None = None,
    *,
    disable_gc: bool = False,
    wake_latency_us: int | None = None,
) -> dict[str, bool]:
    """Pin to cores, ask for SCHED_FIFO at priority and hold the wake latency (when not None); each step is
    skipped quietly (log) when the OS or the permissions say no. Returns what was applied: {"affinity",
    "fifo", "gc_disabled", "timer_slack", "wake_latency"} -> bool. Timer slack is always reduced (per
    thread, see reduce_timer_slack).

    disable_gc is opt-in: openpilot turns gc off in its loops, but a long-running Python service that makes
    reference cycles would then leak, so only a loop known to be cycle-free should ask for it."""
    applied = {"affinity": False, "fifo": False, "gc_disabled": False, "timer_slack": reduce_timer_slack(),
               "wake_latency": False}
    if wake_latency_us is not None:
        applied["wake_latency"] = hold_wake_latency(wake_latency_us)
    if cores is not None:
        cpus = {cores} if isinstance(cores, int) else set(cores)
        try:
            os.sched_setaffinity(0, cpus)
            applied["affinity"] = True
        except (AttributeError, OSError, ValueError) as exc:
            log.debug("cpu affinity %s not applied: %s", sorted(cpus), exc)
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            applied["fifo"] = True
        except (AttributeError, OSError, ValueError) as exc:
            log.debug("SCHED_FIFO priority %s not applied: %s", priority, exc)
    if disable_gc:
        gc.disable()
        applied["gc_disabled"] = True
    return applied
