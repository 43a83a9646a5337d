"""How one tick reads its rig's buses: one after another on the loop thread, or all at once.

    io = BusReader(pairs, how="auto")             # "sequential" | "concurrent" | "auto"
    faults = io.read()                             # every pair's lp/lv/lc and fp/fv/fc filled
    for pair_index, exc in faults: ...             # the driver takes its fault path, on the loop thread

A real robot PC runs two 7-motor pairs on four U2D2 adapters. One bus's read is mostly waiting: the request
and the status packet cross the wire, and the serial read blocks in select()/read() with the GIL released. In
sequence four such waits add up past the 1 ms tick; overlapped they cost about one. So on hardware each port
gets a lane: the loop thread serves the first lane itself and wakes one persistent worker thread per other
lane (buses that share a port stay in one lane, in order: a port carries one transaction at a time).

Sim buses (SimBus) compute in Python under the GIL: threads would only add wake-ups, so "auto" keeps them in
sequence. Writes stay sequential on the loop thread in both cases (a sync write is transmit-only: no wait to
overlap).

Safety: a worker never takes the fault path itself. It records the BusFault of its bus (the bus has already
cut its own torque) and the loop thread, once every lane is done and no bus is in use, estops the pair (zero
current, torque off on both of its buses) exactly as the sequential read does. Any other exception is raised
on the loop thread, so the service's exit path turns torque off. A lane that does not finish within
`stall_s` raises too.

Per tick the concurrent read allocates no arrays and runs no per-joint Python: workers wait on their own
lock (released by the loop thread, no Condition and no Event objects made per wait) and write into the pair's
preallocated buffers.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

from common.motor_bus import BusFault, MotorBus

MODES = ("auto", "sequential", "concurrent")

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


class BusReader:
    """Reads every pair's leader and follower for one tick (module docstring)."""

    def __init__(self, pairs: Sequence[Any], how: str = "auto", *, stall_s: float = 2.0) -> None:
        """Lanes by serial port, in pair order. how: "auto" (concurrent when every bus is on a serial port
        and there is more than one port), "sequential" or "concurrent"."""
        if how not in MODES:
            raise ValueError(f"bus_io={how!r}: allowed {', '.join(MODES)}")
        self.how = how
        self.stall_s = stall_s
        self._faults: list[tuple[int, BusFault]] = []
        self._lanes: tuple[_Lane, ...] = ()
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
        self.concurrent = len(lanes) > 1 and (self.how == "concurrent" or (self.how == "auto" and hardware))
        groups = list(lanes.values())
        if self.concurrent:
            self._own = tuple(groups[0])
            self._lanes = tuple(_Lane(jobs, f"bus-read-{k}") for k, jobs in enumerate(groups[1:], 1))
            for lane in self._lanes:
                lane.start()
        else:
            self._own = tuple(job for jobs in groups for job in jobs)
        self.lanes = 1 + len(self._lanes)

    @property
    def mode(self) -> str:
        return f"concurrent ({self.lanes} lanes)" if self.concurrent else "sequential"

    def read(self) -> list[tuple[int, BusFault]]:
        """One read of every bus; returns the (pair index, BusFault) of the buses that failed, in lane order
        (empty on a clean tick: the same list object each time, cleared here)."""
        faults = self._faults
        faults.clear()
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
        self.concurrent = False
        self.lanes = 1
