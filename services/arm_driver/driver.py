"""The arm driver's 1 kHz logic: one `step()` per tick, in named phases, for one or more leader/follower
pairs.

    commands -> read buses (all at once on hardware) -> references (chunks, watchdog)
             -> control (filters, observers, mode law, limiter)
             -> safety -> write buses -> record (state block)

It holds no Zenoh session and reads no clock: the caller passes `now_ns`, and messages arrive through
thread-safe inboxes (`submit_command`, each pair's ChunkExecutor.submit), so the same object runs in the
service, in a test and in a benchmark. The bilateral controller (services.arm_driver.control.PairController)
owns the filters, the observers, the mode law and the limiter (soft walls, velocity and current caps); nothing
here overrides its currents, this layer only decides WHICH law runs and cuts everything to zero on a fault.

Faults: a BusFault (bounded retries exhausted, or a motor's hardware-error flag) or a non-finite current
estops the pair: zero current at once, then torque off. A later Command re-arms it (the ACL lets only
operators send them).
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.chunk_schedule import CHUNK_MODES
from common.motor_bus import BusFault, MotorBus
from services.arm_driver.bus_io import BusReader
from services.arm_driver.chunk_executor import ChunkExecutor, Coverage, TimedChunk
from services.arm_driver.safety import ArmLimits, check_chunk, check_command_arms
from services.arm_driver.state_block import StateBlockAccumulator

# refusals of a chunk meant for another arm or rig: not an answer this pair's lockstep world waits for
NOT_FOR_THIS_PAIR = frozenset({"wrong_arm", "wrong_joints"})

log = logging.getLogger("biact.arm_driver")

# CHUNK_MODES (re-exported here): the modes whose leader reference comes from chunks


@dataclass
class Pair:
    """One leader/follower pair and everything the loop keeps for it (buffers preallocated)."""

    name: str
    joints: tuple[str, ...]
    leader: MotorBus
    follower: MotorBus
    controller: Any  # PairController
    executor: ChunkExecutor
    limits: ArmLimits
    block: StateBlockAccumulator
    mode: str = "idle"  # what was commanded
    law: str = "idle"  # what the controller runs now (hold while a chunk stream is missing)
    pos_only: bool = False  # the law runs position-only (chunks with fields ["pos"])
    faults: list[str] = field(default_factory=list)
    fault_tuple: tuple[str, ...] = ()
    estopped: bool = False
    enabled: bool = False  # torque on (we track it: the MotorBus contract has no getter)
    counters: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        j = len(self.joints)
        self.lp, self.lv, self.lc = np.zeros(j), np.zeros(j), np.zeros(j)
        self.fp, self.fv, self.fc = np.zeros(j), np.zeros(j), np.zeros(j)
        self.il, self.if_ = np.zeros(j), np.zeros(j)  # what the controller asked for
        self.l_sent, self.f_sent = np.zeros(j), np.zeros(j)  # what the buses actually commanded
        self.zero = np.zeros(j)
        for k in ("bus_faults", "watchdog_holds", "estops", "non_finite_current", "commands"):
            self.counters.setdefault(k, 0)
        self.joint_list = list(self.joints)  # the wire message's joints, made once
        self.bind_signals()

    def bind_signals(self) -> None:
        """The per-tick record sources, (pos, vel, tau, i_cmd, i_meas) of each arm, bound once per controller:
        building these tuples every tick would allocate in the loop."""
        c = self.controller
        self.rec_leader = (self.lp, c.leader.vel, c.leader.tau, self.l_sent, self.lc)
        self.rec_follower = (self.fp, c.follower.vel, c.follower.tau, self.f_sent, self.fc)


class ArmDriver:
    """Runs every pair of one rig, one tick per `step(now_ns)`."""

    def __init__(
        self,
        rig: str,
        pairs: list[Pair],
        out: queue.SimpleQueue,
        make_controller: Callable[[], Any] | None = None,
        bus_io: str = "auto",
    ) -> None:
        """bus_io: how a tick reads the buses (services.arm_driver.bus_io): "auto" (all at once on
        hardware, a thread per port; in sequence in sim), "sequential", "multiplexed" or "concurrent"."""
        self.rig = rig
        self.pairs = pairs
        self.by_name = {p.name: p for p in pairs}
        self.out = out  # state blocks (and, from the backend, clock/world/events) for the publisher thread
        self.make_controller = make_controller
        self.tick = 0
        self.now_ns = 0
        self._commands: deque[Any] = deque(maxlen=256)
        self.counters: dict[str, int] = {"commands_rejected": 0}
        self.io = BusReader(pairs, bus_io)

    # ---- inboxes (any thread) ----
    def submit_command(self, cmd: Any) -> None:
        self._commands.append(cmd)

    def has_commands(self) -> bool:
        return bool(self._commands)

    def offer_chunk(self, p: Pair, msg: Any, now_ns: int) -> str | None:
        """A decoded ActionChunk for pair p (any thread): checked against the arm's limits and queued for the
        loop, or refused with the reason (also a counter name). The one way a chunk reaches a pair."""
        reason = check_chunk(msg, p.limits, now_ns)
        if reason is None:
            p.executor.submit(TimedChunk.from_message(msg, path_velocity=p.executor.path_velocity))
        elif reason not in NOT_FOR_THIS_PAIR:
            p.executor.note_refused(int(msg.obs_t_ns))
        return reason

    # ---- the tick ----
    def step(self, now_ns: int, dt: float | None = None) -> None:
        """One tick at deployment time now_ns; dt: the measured period for the controller (None: nominal)."""
        self.now_ns = now_ns
        if self._commands:
            self._commands_phase()
        self._read()
        for p in self.pairs:
            self._reference(p, now_ns)
            self._control(p, dt)
            self._safety(p)
            self._write(p)
            self._record(p, now_ns)
        self.tick += 1

    # ---- phases ----
    def _commands_phase(self) -> None:
        while self._commands:
            cmd = self._commands.popleft()
            if check_command_arms(cmd.arms, list(self.by_name)):
                self.counters["commands_rejected"] += 1
                continue
            for p in self.pairs if not cmd.arms else [self.by_name[a] for a in cmd.arms]:
                p.counters["commands"] += 1
                self.set_mode(p, cmd.mode, reason=cmd.reason)

    def _read(self) -> None:
        # Every bus of the rig, overlapped on hardware; the fault path runs here, on the loop thread, once
        # no bus is in use any more.
        faults = self.io.read()
        if faults:
            pairs = self.pairs
            for index, exc in faults:
                self._bus_fault(pairs[index], exc)

    def _reference(self, p: Pair, now_ns: int) -> None:
        if p.mode not in CHUNK_MODES or p.estopped:
            return
        state = p.executor.update(now_ns)
        if state in (Coverage.COVERED, Coverage.HOLDING):
            p.controller.set_reference(p.executor.pos, p.executor.vel, p.executor.tau)
            want, pos_only = p.mode, p.executor.pos_only  # position-only chunks: follower PD on pos only
        else:
            # No chunk yet, or none for longer than the timeout: hold the pose (the watchdog).
            want, pos_only = "hold", False
            if p.law != "hold" and state == Coverage.TIMED_OUT:
                p.counters["watchdog_holds"] += 1
        if want != p.law or pos_only != p.pos_only:
            p.law, p.pos_only = want, pos_only
            p.controller.set_mode(want, position_only=pos_only)

    def _control(self, p: Pair, dt: float | None) -> None:
        if p.estopped:
            return
        try:
            il, if_ = p.controller.step(p.lp, p.lc, p.fp, p.fc, dt)
            np.copyto(p.il, il)
            np.copyto(p.if_, if_)
        except Exception as exc:  # noqa: BLE001 - a controller bug estops the pair instead of the process
            p.il[:] = 0.0
            p.if_[:] = 0.0
            self._fault(p, f"controller:{type(exc).__name__}")
            log.exception("controller of %s failed; estop", p.name)

    def _safety(self, p: Pair) -> None:
        if p.estopped:
            return
        # A dot product is NaN or inf exactly when an element is (the currents are clipped to their caps, so
        # finite ones cannot overflow), and unlike np.isfinite(...).all() it makes no temporary array.
        if not (math.isfinite(p.il.dot(p.il)) and math.isfinite(p.if_.dot(p.if_))):
            p.counters["non_finite_current"] += 1
            p.il[:] = 0.0
            p.if_[:] = 0.0
            self._fault(p, "non_finite_current")

    def _write(self, p: Pair) -> None:
        if p.estopped:
            return
        try:
            np.copyto(p.l_sent, p.leader.write_current(p.il))
            np.copyto(p.f_sent, p.follower.write_current(p.if_))
        except BusFault as exc:
            self._bus_fault(p, exc)

    def _record(self, p: Pair, now_ns: int) -> None:
        p.block.append(self.tick, now_ns, p.law if not p.estopped else "estop", p.fault_tuple, p.rec_leader,
                       p.rec_follower)

    # ---- modes and faults ----
    def set_mode(self, p: Pair, mode: str, reason: str = "") -> None:
        if mode == "estop":
            self.estop(p, reason or "command")
            return
        if (p.estopped or not p.enabled) and not self._rearm(p):
            return
        if mode in CHUNK_MODES:
            p.executor.reset()  # an old plan must never be resumed
            law = "hold"  # until a chunk covers now
        else:
            law = mode
        p.mode = mode
        if law != p.law or p.pos_only:
            p.law, p.pos_only = law, False
            p.controller.set_mode(law)
        log.info("%s: mode %s (%s)", p.name, mode, reason or "-")

    def estop(self, p: Pair, why: str) -> None:
        """Current to zero at once, then torque off. Idempotent."""
        if not p.estopped:
            p.counters["estops"] += 1
            log.warning("%s: ESTOP (%s)", p.name, why)
        p.estopped = True
        p.enabled = False
        p.mode = p.law = "estop"
        p.l_sent[:] = 0.0
        p.f_sent[:] = 0.0
        for bus in (p.leader, p.follower):
            with contextlib.suppress(Exception):  # best effort: a dead bus or closed session
                bus.write_current(p.zero)
            try:
                bus.disable()
            except Exception:  # noqa: BLE001
                log.exception("torque off failed on %s", p.name)
        try:
            p.controller.set_mode("estop")
        except Exception:  # noqa: BLE001 - the buses are already off; the controller's view is cosmetic
            log.debug("controller refused estop", exc_info=True)

    def _rearm(self, p: Pair) -> bool:
        try:
            p.leader.enable()
            p.follower.enable()
        except BusFault as exc:
            log.warning("%s: cannot leave estop: %s", p.name, exc)
            return False
        was_estopped = p.estopped
        p.estopped = False
        p.enabled = True
        p.faults.clear()
        p.fault_tuple = ()
        if was_estopped:
            self._fresh_controller(p)  # the arm may have moved while torque was off
        return True

    def _fresh_controller(self, p: Pair) -> None:
        """Filters restart from the next measurement; the law starts from idle (then set_mode blends in)."""
        if self.make_controller is not None:
            p.controller = self.make_controller()
            p.bind_signals()
        else:
            p.controller.set_mode("idle")
            p.controller.reset()
        p.law, p.pos_only = "idle", False

    def _fault(self, p: Pair, what: str) -> None:
        if what not in p.faults:
            p.faults.append(what)
            p.fault_tuple = tuple(p.faults)
        self.estop(p, what)

    def _bus_fault(self, p: Pair, exc: BusFault) -> None:
        p.counters["bus_faults"] += 1
        if not p.estopped:
            ids = f"{list(exc.motor_ids)}" if exc.motor_ids else ""
            self._fault(p, f"bus:{exc}{ids}"[:120])

    def replace_pair_hardware(self, p: Pair, leader: MotorBus, follower: MotorBus) -> None:
        """After a world reset or rebuild (new episode): the buses are torque-off and the arm may have been
        teleported, so take fresh filters and re-enter the commanded mode. An estopped pair stays estopped."""
        p.leader, p.follower = leader, follower
        self.io.bind(self.pairs)
        p.enabled = False
        self._fresh_controller(p)
        if p.estopped:
            p.law = "estop"
            return
        mode, p.mode = p.mode, "idle"
        self.set_mode(p, mode, reason="new episode")

    # ---- shutdown ----
    def torque_off(self) -> None:
        """Every exit path ends here (finally, signal handlers): zero current and torque off on every bus."""
        for p in self.pairs:
            for bus in (p.leader, p.follower):
                with contextlib.suppress(Exception):  # best effort: a dead bus or closed session
                    bus.write_current(p.zero)
                try:
                    bus.disable()
                except Exception:  # noqa: BLE001
                    log.exception("torque off failed on %s", p.name)

    def close(self) -> None:
        """Stop the bus reader's worker threads (after torque off; the loop has stopped)."""
        self.io.close()

    def flush(self) -> None:
        for p in self.pairs:
            p.block.flush(p.law, p.fault_tuple)
