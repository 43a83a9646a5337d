"""How one tick reads its rig's buses: one after another on the loop thread, or all at once.

    io = BusReader(pairs, how="auto")             # "sequential" | "multiplexed" | "concurrent" | "auto"
    faults = io.read()                             # every pair's lp/lv/lc and fp/fv/fc filled
    for pair_index, exc in faults: ...             # the driver takes its fault path, on the loop thread

A real robot PC runs two 7-motor pairs on four U2D2 adapters. One bus's read is mostly waiting: the request
and the status packet cross the wire. In sequence four such waits add up past the 1 ms tick; overlapped they
cost about one. Two ways to overlap them (buses that share a port stay in one lane, in order: a port carries
one transaction at a time):

- "concurrent" (what "auto" picks on hardware): one persistent worker thread per lane besides the first,
  which the loop thread serves itself; the serial reads block in select()/read() with the GIL released.
- "multiplexed": the loop thread sends every lane's request, then waits for all the replies in one select()
  and finishes each bus's read as its packet completes (DynamixelBus read_begin / read_poll / read_end). No
  thread hand-offs and no turns on the GIL: it costs the host less CPU per tick, but on an oversubscribed CPU
  its one thread gets a smaller share than the lanes' threads do, and its median tick was slower there
  (docs/choices.md has both). A bus that does not read that way (a plain sync read, the SDK path), or whose
  overlapped attempt failed, is read whole by read_end() with the same retries and fallbacks as read().
`biact bench dxl` prints both side by side.

Sim buses (SimBus) compute in Python under the GIL: there is nothing to overlap, so "auto" keeps them in
sequence. Writes stay sequential on the loop thread in every mode (a sync write is transmit-only: no wait to
overlap).

Safety: the fault path is never taken inside the read. A BusFault of one bus (the bus has already cut its own
torque) is recorded, and the loop thread, once every bus is done and none is in use, estops the pair (zero
current, torque off on both of its buses) exactly as the sequential read does. Any other exception is raised
on the loop thread, so the service's exit path turns torque off. A concurrent lane that does not finish within
`stall_s` raises too.

Per tick neither overlapped read allocates arrays or runs per-joint Python: the replies land in each bus's
preallocated buffer and are converted into the pair's preallocated arrays; concurrent workers wait on their
own lock (released by the loop thread, no Condition and no Event objects made per wait).
"""

from __future__ import annotations

import select
import threading
import time
from collections.abc import Sequence
from typing import Any

from common.motor_bus import BusFault, MotorBus

MODES = ("auto", "sequential", "multiplexed", "concurrent")

# (pair index, bus, pos out, vel out, cur out): one read of one bus
Job = tuple[int, MotorBus, Any, Any, Any]


def _port_of(bus: MotorBus) -> object:
    """What two buses must not use at the same time: the serial port (DynamixelBus), else the bus itself."""
    return getattr(bus, "port_name", None) or id(bus)


def _is_hardware(bus: MotorBus) -> bool:
    # A bus whose reads block in the kernel (the GIL released) has a serial port; SimBus has none.
    return getattr(bus, "port_name", None) is not None


def _run_jobs(jobs: Sequence[Job], faults: list[tuple[int, BusFault]]) -> None:
    """Read every bus of a lane in order. A pair whose leader faults still reads its follower (so the record
    shows where it stood); the fault is kept for the loop thread."""
    for index, bus, pos, vel, cur in jobs:
        try:
            bus.read(pos, vel, cur)
        except BusFault as exc:
            faults.append((index, exc))


class _Lane(threading.Thread):
    """One worker: waits on `go`, reads its buses, releases `done`. Exceptions other than BusFault are kept
    and re-raised on the loop thread."""

    def __init__(self, jobs: Sequence[Job], name: str) -> None:
        super().__init__(name=name, daemon=True)
        self.jobs = tuple(jobs)
        self.go = threading.Lock()
        self.done = threading.Lock()
        self.go.acquire()
        self.done.acquire()
        self.faults: list[tuple[int, BusFault]] = []
        self.error: BaseException | None = None
        self.stopping = False

    def run(self) -> None:
        go, done, jobs, faults = self.go, self.done, self.jobs, self.faults
        while True:
            go.acquire()
            if self.stopping:
                done.release()
                return
            try:
                _run_jobs(jobs, faults)
            except BaseException as exc:  # noqa: BLE001 - handed to the loop thread, which raises it
                self.error = exc
            done.release()


class _Multiplexed:
    """The "multiplexed" read (module docstring): every lane's first bus starts at once, replies are waited
    for in one select(), and a lane's next bus starts when the one before it is done."""

    def __init__(self, lanes: Sequence[Sequence[Job]]) -> None:
        self.lanes = tuple(tuple(jobs) for jobs in lanes)
        self._waiting: dict[int, tuple[int, int]] = {}  # fd -> (lane, position in the lane)
        self._found: list[tuple[int, int, int, BusFault]] = []  # (lane, position, pair index, fault)

    def _start(self, lane: int, k: int) -> None:
        """Start the lane's k-th read and every later one that cannot be overlapped (read whole here)."""
        jobs = self.lanes[lane]
        while k < len(jobs):
            index, bus, pos, vel, cur = jobs[k]
            begin = getattr(bus, "read_begin", None)
            try:
                fd = begin() if begin is not None else None
                if fd is not None:
                    self._waiting[fd] = (lane, k)
                    return
                if begin is not None:
                    bus.read_end(pos, vel, cur)
                else:
                    bus.read(pos, vel, cur)
            except BusFault as exc:
                self._found.append((lane, k, index, exc))
            k += 1

    def _end(self, lane: int, k: int) -> None:
        index, bus, pos, vel, cur = self.lanes[lane][k]
        try:
            bus.read_end(pos, vel, cur)
        except BusFault as exc:
            self._found.append((lane, k, index, exc))
        self._start(lane, k + 1)

    def read(self, faults: list[tuple[int, BusFault]]) -> None:
        waiting, found = self._waiting, self._found
        found.clear()
        try:
            for lane in range(len(self.lanes)):
                self._start(lane, 0)
            clock = time.perf_counter
            lanes = self.lanes
            while waiting:
                # wait for the next reply, or until the earliest read is due
                due = min(lanes[lane][k][1].read_deadline for lane, k in waiting.values())
                ready = select.select(tuple(waiting), (), (), max(0.0, due - clock()))[0]
                for fd in ready:
                    lane, k = waiting[fd]
                    try:
                        done = lanes[lane][k][1].read_poll()
                    except BusFault as exc:  # the port is gone: that bus's fault, the others read on
                        del waiting[fd]
                        self._found.append((lane, k, lanes[lane][k][0], exc))
                        self._start(lane, k + 1)
                        continue
                    if done:
                        del waiting[fd]
                        self._end(lane, k)
                if not ready:  # nothing more arrived by the earliest deadline: those reads failed
                    now = clock()
                    for fd, (lane, k) in list(waiting.items()):
                        if lanes[lane][k][1].read_deadline <= now:
                            lanes[lane][k][1].read_expire()
                            del waiting[fd]
                            self._end(lane, k)
        finally:
            # An exception left reads in flight: their buses' next read_begin() (or read()) starts afresh.
            waiting.clear()
        if found:
            found.sort(key=lambda f: (f[0], f[1]))  # lane order, as the sequential read reports them
            faults.extend((index, exc) for _, _, index, exc in found)


class BusReader:
    """Reads every pair's leader and follower for one tick (module docstring)."""

    def __init__(self, pairs: Sequence[Any], how: str = "auto", *, stall_s: float = 2.0) -> None:
        """Lanes by serial port, in pair order. how: "auto" (concurrent when every bus is on a serial port
        and there is more than one port), "sequential", "multiplexed" or "concurrent"."""
        if how not in MODES:
            raise ValueError(f"bus_io={how!r}: allowed {', '.join(MODES)}")
        self.how = how
        self.stall_s = stall_s
        self._faults: list[tuple[int, BusFault]] = []
        self._lanes: tuple[_Lane, ...] = ()
        self._mux: _Multiplexed | None = None
        self.bind(pairs)

    def bind(self, pairs: Sequence[Any]) -> None:
        """(Re)build the lanes from the pairs' current buses (at start, and after a sim world's rebuild)."""
        self.close()
        lanes: dict[object, list[Job]] = {}
        for i, p in enumerate(pairs):
            for bus, out in ((p.leader, (p.lp, p.lv, p.lc)), (p.follower, (p.fp, p.fv, p.fc))):
                lanes.setdefault(_port_of(bus), []).append((i, bus, *out))
        buses = [b for p in pairs for b in (p.leader, p.follower)]
        hardware = all(_is_hardware(b) for b in buses)
        groups = list(lanes.values())
        self.concurrent = len(lanes) > 1 and (self.how == "concurrent" or (self.how == "auto" and hardware))
        multiplexed = len(lanes) > 1 and self.how == "multiplexed"
        self._mux = _Multiplexed(groups) if multiplexed else None
        if self.concurrent:
            self._own = tuple(groups[0])
            self._lanes = tuple(_Lane(jobs, f"bus-read-{k}") for k, jobs in enumerate(groups[1:], 1))
            for lane in self._lanes:
                lane.start()
        else:
            self._own = tuple(job for jobs in groups for job in jobs)
        self.lanes = len(groups) if self._mux is not None else 1 + len(self._lanes)

    @property
    def overlapped(self) -> bool:
        """Whether this reader overlaps the buses' waits (multiplexed or concurrent)."""
        return self.concurrent or self._mux is not None

    @property
    def mode(self) -> str:
        if self._mux is not None:
            return f"multiplexed ({self.lanes} lanes)"
        return f"concurrent ({self.lanes} lanes)" if self.concurrent else "sequential"

    def read(self) -> list[tuple[int, BusFault]]:
        """One read of every bus; returns the (pair index, BusFault) of the buses that failed, in lane order
        (empty on a clean tick: the same list object each time, cleared here)."""
        faults = self._faults
        faults.clear()
        if self._mux is not None:
            self._mux.read(faults)
            return faults
        lanes = self._lanes
        if not lanes:
            _run_jobs(self._own, faults)
            return faults
        for lane in lanes:
            lane.go.release()
        try:
            _run_jobs(self._own, faults)
        finally:
            # every lane must be done before anyone (the fault path included) touches a bus again
            stalled = [lane.name for lane in lanes if not lane.done.acquire(timeout=self.stall_s)]
        if stalled:
            raise RuntimeError(f"bus read stalled for more than {self.stall_s} s in {', '.join(stalled)}")
        for lane in lanes:
            if lane.error is not None:
                err, lane.error = lane.error, None
                raise err
            if lane.faults:
                faults.extend(lane.faults)
                lane.faults.clear()
        return faults

    def close(self) -> None:
        """Stop the workers (idempotent; reads go on in sequence). The loop must not be reading."""
        lanes, self._lanes = self._lanes, ()
        for lane in lanes:
            lane.stopping = True
            lane.go.release()
        for lane in lanes:
            lane.join(timeout=self.stall_s)
        if lanes:
            self._own = (*self._own, *(job for lane in lanes for job in lane.jobs))
        self._mux = None  # its jobs are in _own already: a multiplexed reader reads them in sequence now
        self.concurrent = False
        self.lanes = 1
