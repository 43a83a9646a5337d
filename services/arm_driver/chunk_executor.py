"""Executes ActionChunks by time (DESIGN.md 5, "Chunk execution").

Each chunk is a table of leader references (pos, vel, tau) at t0 + i*dt. At every 1 kHz tick the executor
interpolates the table at `now - t0`, so the part of a chunk that latency already put in the past is skipped
by construction. A newer chunk takes over from max(t0, arrival) and is blended in over a short window so the
reference never jumps; ACT's temporal ensembling (w_i = exp(-m*i), oldest first) is the alternative. The
paper's plain chunk buffer is blend_s = 0 without ensembling.

Threading: `submit()` is called from a Zenoh callback thread with an already validated chunk; it only
appends to a deque (atomic in CPython). Everything else runs in the loop thread. `update()` writes into
preallocated arrays.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np


class Coverage(enum.IntEnum):
    """What `update()` found for "now"."""

    EMPTY = 0  # never had a chunk since reset
    COVERED = 1  # a chunk covers now: the reference is fresh
    HOLDING = 2  # chunks ran out less than timeout ago: last reference held (vel 0)
    TIMED_OUT = 3  # nothing has covered now for longer than the timeout: the driver must hold


@dataclass(slots=True)
class TimedChunk:
    """A validated chunk, converted once (in the subscriber thread) to float64 and plain ints."""

    t0_ns: int
    dt_ns: int
    ref: np.ndarray  # [k, 3, J] float64, rows pos, vel, tau
    pos_only: bool
    obs_t_ns: int = 0
    seq: int = 0
    model: str = ""
    start_ns: int = 0  # takeover time, set when the loop adopts it
    rows: list[np.ndarray] = field(default_factory=list)  # ref[i] views, made once: indexing makes a view
    end: int = 0  # end_ns, computed once

    def __post_init__(self) -> None:
        self.rows = list(self.ref)
        self.end = self.end_ns

    @property
    def k(self) -> int:
        return self.ref.shape[0]

    @property
    def end_ns(self) -> int:
        return self.t0_ns + (self.ref.shape[0] - 1) * self.dt_ns

    @classmethod
    def from_message(cls, msg, *, path_velocity: bool = False) -> TimedChunk:
        """path_velocity: a full chunk's velocity row is replaced by the derivative of its position rows,
        as a position-only chunk's is (ChunkExecutor.path_velocity says why)."""
        ref = np.array(msg.ref, dtype=np.float64)  # copy: the decoded view is read-only and owned by Zenoh
        pos_only = list(msg.fields) == ["pos"]
        if pos_only:
            # A position-only chunk carries zeros in vel/tau; give the follower the derivative of its own
            # position path as feed-forward (still information from pos only) and no torque.
            ref[:, 1:, :] = 0.0
            _path_velocity(ref, msg.dt_ns)
        elif path_velocity:
            _path_velocity(ref, msg.dt_ns)
        return cls(int(msg.t0_ns), int(msg.dt_ns), ref, pos_only, int(msg.obs_t_ns), int(msg.seq),
                   str(msg.model))


def _path_velocity(ref: np.ndarray, dt_ns: int) -> None:
    """ref[:, 1] (velocity rows) = the forward difference of ref[:, 0] (positions); the last row 0."""
    ref[:, 1, :] = 0.0
    if ref.shape[0] > 1:
        ref[:-1, 1, :] = np.diff(ref[:, 0, :], axis=0) / (dt_ns * 1e-9)


class ChunkExecutor:
    """Turns a stream of chunks for one arm into a reference at each tick."""

    def __init__(self, n_joints: int, *, timeout_s: float = 0.3, blend_s: float = 0.05,
                 ensemble_m: float | None = None, max_chunks: int = 100, path_velocity: bool = False) -> None:
        """path_velocity: run full chunks with the derivative of their predicted angles as the velocity
        reference instead of their own velocity rows. A model's velocity rows are regressed on their own and
        need not agree with its angle rows: a tiny Bi-ACT's come out a fraction of its path's speed, and the
        follower law's K_d*(v_ref - v) then brakes every motion toward the path (the follower lags the
        angles it was given). The recorded leader's velocity is its angle's derivative, so this loses
        nothing a consistent model predicts. The torque rows are used as they are."""
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        if blend_s < 0:
            raise ValueError(f"blend_s must be >= 0, got {blend_s}")
        self.n_joints = n_joints
        self.timeout_ns = int(timeout_s * 1e9)
        self.blend_ns = int(blend_s * 1e9)
        self.ensemble_m = ensemble_m
        self.path_velocity = bool(path_velocity)
        self.max_chunks = max(2, max_chunks) if ensemble_m is not None else 2
        self._inbox: deque[TimedChunk] = deque(maxlen=64)
        self._chunks: list[TimedChunk] = []  # oldest first
        # Outputs, overwritten in place every tick.
        self.pos = np.zeros(n_joints)
        self.vel = np.zeros(n_joints)
        self.tau = np.zeros(n_joints)
        self.pos_only = False
        self.state = Coverage.EMPTY
        self.adopted = 0  # chunks taken from the inbox
        self.latest_obs_t_ns = -1  # obs time of the newest adopted chunk
        self._newest: TimedChunk | None = None  # newest chunk received, adopted or not (lockstep uses it)
        self._refused_obs_t_ns = -1  # observation answered by the newest chunk the safety check refused
        self._last_cover_ns: int | None = None
        self._row = np.zeros((3, n_joints))
        self._acc = np.zeros((3, n_joints))
        self._blend_row = np.zeros((3, n_joints))
        self._tmp = np.zeros((3, n_joints))
        # row views made once (update() must not allocate: indexing an array builds a new view object)
        self._views = {id(a): (a[0], a[1], a[2]) for a in (self._row, self._acc)}

    # ---- producer side (any thread) ----
    def submit(self, chunk: TimedChunk) -> None:
        self._inbox.append(chunk)
        newest = self._newest
        if newest is None or chunk.t0_ns >= newest.t0_ns:  # a late, older plan never counts as the newest
            self._newest = chunk

    # ---- loop side ----
    def reset(self) -> None:
        """Forget every chunk (entering autonomous afresh): an old plan must never be resumed."""
        self._inbox.clear()
        self._chunks.clear()
        self.latest_obs_t_ns = -1
        self._newest = None
        self._refused_obs_t_ns = -1
        self.state = Coverage.EMPTY
        self._last_cover_ns = None

    def newest(self) -> TimedChunk | None:
        """The newest chunk received since the last reset, adopted or not (any thread)."""
        return self._newest

    def note_refused(self, obs_t_ns: int) -> None:
        """A chunk for this pair that the safety check refused (any thread). It moves nothing, but it is the
        server's answer to that observation: a lockstep world goes on (the arm keeps its last plan, then the
        watchdog holds it) instead of waiting out its timeout for an answer that already came. Otherwise the
        same state gets the same refused answer, block after block, each after a full timeout."""
        if obs_t_ns > self._refused_obs_t_ns:
            self._refused_obs_t_ns = obs_t_ns

    def newest_obs_t_ns(self) -> int:
        """Observation time answered by the newest chunk received, adopted, refused or neither (any thread);
        -1: none."""
        c = self._newest
        t = max(self.latest_obs_t_ns, self._refused_obs_t_ns)
        return max(t, c.obs_t_ns) if c is not None else t

    def pending(self) -> int:
        return len(self._inbox)

    def update(self, now_ns: int) -> Coverage:
        self._adopt(now_ns)
        covered = self._blended(now_ns) if self.ensemble_m is None else self._ensembled(now_ns)
        if covered:
            self._last_cover_ns = now_ns
            self.state = Coverage.COVERED
        elif self._last_cover_ns is None:
            self.state = Coverage.EMPTY
        else:
            self.vel.fill(0.0)  # hold the last pose (and its grip torque) while waiting
            if now_ns - self._last_cover_ns > self.timeout_ns:
                self.state = Coverage.TIMED_OUT
            else:
                self.state = Coverage.HOLDING
        return self.state

    def _adopt(self, now_ns: int) -> None:
        while self._inbox:
            c = self._inbox.popleft()
            if self._chunks and c.t0_ns < self._chunks[-1].t0_ns:
                continue  # older plan arrived late (reordering): the newer one stays in charge
            c.start_ns = max(c.t0_ns, now_ns)
            self._chunks.append(c)
            self.adopted += 1
            self.latest_obs_t_ns = max(self.latest_obs_t_ns, c.obs_t_ns)
        # Drop what can never cover again, and anything beyond the cap (oldest first).
        chunks = self._chunks
        while chunks and (len(chunks) > self.max_chunks or (len(chunks) > 1 and chunks[0].end < now_ns)):
            chunks.pop(0)

    def _interp(self, c: TimedChunk, now_ns: int, out: np.ndarray) -> bool:
        """out[3, J] = c.ref interpolated at now; False when now is outside c's coverage."""
        rel = now_ns - c.t0_ns
        if rel < 0 or now_ns > c.end:
            return False
        i, rem = divmod(rel, c.dt_ns)
        if rem == 0 or i + 1 >= len(c.rows):
            np.copyto(out, c.rows[i])
        else:
            f = rem / c.dt_ns
            np.multiply(c.rows[i], 1.0 - f, out=out)
            np.multiply(c.rows[i + 1], f, out=self._tmp)
            out += self._tmp
        return True

    def _emit(self, row: np.ndarray, pos_only: bool) -> None:
        pos, vel, tau = self._views[id(row)]
        np.copyto(self.pos, pos)
        np.copyto(self.vel, vel)
        np.copyto(self.tau, tau)
        self.pos_only = pos_only

    def _blended(self, now_ns: int) -> bool:
        chunks = self._chunks
        # The active chunk is the newest whose plan has begun.
        for idx in range(len(chunks) - 1, -1, -1):
            c = chunks[idx]
            if c.t0_ns > now_ns:
                continue
            if not self._interp(c, now_ns, self._row):
                return False
            if self.blend_ns > 0 and idx > 0 and now_ns - c.start_ns < self.blend_ns:
                prev = chunks[idx - 1]
                if self._interp(prev, now_ns, self._blend_row):
                    a = (now_ns - c.start_ns) / self.blend_ns
                    self._row *= a
                    np.multiply(self._blend_row, 1.0 - a, out=self._tmp)
                    self._row += self._tmp
            self._emit(self._row, c.pos_only)
            return True
        return False

    def _ensembled(self, now_ns: int) -> bool:
        m = float(self.ensemble_m or 0.0)
        wsum = 0.0
        i = 0
        pos_only = False
        self._acc.fill(0.0)
        for c in self._chunks:  # oldest first: i = 0 gets the largest weight, as in ACT
            if self._interp(c, now_ns, self._row):
                w = math.exp(-m * i)
                np.multiply(self._row, w, out=self._tmp)
                self._acc += self._tmp
                wsum += w
                i += 1
                pos_only = c.pos_only
        if i == 0:
            return False
        self._acc /= wsum
        self._emit(self._acc, pos_only)
        return True
