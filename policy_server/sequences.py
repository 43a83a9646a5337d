"""Training windows for recurrent variants: whole 100 Hz episodes, streamed for truncated backpropagation
through time (TBPTT) with the hidden state carried from window to window.

    streams = SequenceStreams(episodes, cfg, n_streams=8, seed=0)
    for window in streams.windows(epoch):       # [B streams, L steps] each, in order
        batch = streams.batch(window)           # state, action, valid, reset, frames, frame_index
        loss = policy({**to_torch(batch), "h0": h, "c0": c}); h, c = policy.final_state

Each epoch shuffles the episodes (every DABI phase is an episode of its own) and deals them out to B streams,
each new one to the currently shortest stream, so the streams end together. A stream is its episodes back to
back; a window is the next L steps of every stream. Where an episode begins inside a window, `reset` marks
the step and the model starts that stream's hidden state from zeros there, so what the model learns is what
it is served as: a state that starts at an episode's first step and runs through all of it.

A step t of an episode pairs the follower state at t (and the frames matched to t) with the leader state at
t + 1, the one-step-ahead target of bilateral IL; an episode of T samples gives T - 1 steps. Frames repeat
between camera frames (a 50 Hz camera under a 100 Hz model), so each window lists each distinct frame once
(`frames`) and indexes it per step and camera (`frame_index`): the backbone sees it once.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from policy_server.configuration_biact import BiActConfig
from policy_server.samples import EpisodeLike, check_episodes, resize_frames, rows_to_vector


@dataclass(frozen=True)
class Window:
    """Stream positions [start, start + L) of an epoch's schedule."""

    epoch: int
    index: int
    start: int


class _Schedule:
    """One epoch: per stream, the (episode, step) at each position, -1 past its end."""

    def __init__(self, lengths: Sequence[int], n_streams: int, rng: np.random.Generator) -> None:
        order = rng.permutation(len(lengths))
        fill = np.zeros(n_streams, dtype=np.int64)
        parts: list[list[int]] = [[] for _ in range(n_streams)]
        for e in order:
            s = int(np.argmin(fill))
            parts[s].append(int(e))
            fill[s] += lengths[e]
        self.length = int(fill.max())
        self.ep = np.full((n_streams, self.length), -1, dtype=np.int64)
        self.t = np.zeros((n_streams, self.length), dtype=np.int64)
        for s, eps in enumerate(parts):
            pos = 0
            for e in eps:
                n = lengths[e]
                self.ep[s, pos:pos + n] = e
                self.t[s, pos:pos + n] = np.arange(n)
                pos += n


class SequenceStreams:
    def __init__(self, episodes: Sequence[EpisodeLike], cfg: BiActConfig, *, n_streams: int, seed: int = 0
                 ) -> None:
        check_episodes(episodes, cfg.cameras)
        if n_streams < 1:
            raise ValueError(f"n_streams={n_streams}: must be >= 1")
        self.cfg = cfg
        self.seq_len = int(cfg.seq_len)
        self.n_streams = min(n_streams, len(episodes))
        self.seed = seed
        self.states = [rows_to_vector(ep.follower, cfg.in_fields).astype(np.float32) for ep in episodes]
        self.actions = [rows_to_vector(ep.leader, cfg.out_fields).astype(np.float32) for ep in episodes]
        self.lengths = [max(0, len(s) - 1) for s in self.states]
        if not any(self.lengths):
            raise ValueError("every episode is shorter than 2 steps: nothing to learn a next step from")
        # frames are resized once per source file (the DABI phases of one file share their image arrays)
        resized: dict[int, int] = {}
        self.frame_sets: list[np.ndarray] = []  # one uint8 [F, H, W, 3] per distinct (file, camera)
        self.frame_set: list[list[int]] = []  # per episode, per camera: its index in frame_sets
        self.frame_index: list[np.ndarray] = []  # per episode: int64 [T, N]
        for ep in episodes:
            ids = []
            for c in cfg.cameras:
                key = id(ep.images[c])
                if key not in resized:
                    resized[key] = len(self.frame_sets)
                    self.frame_sets.append(resize_frames(ep.images[c], cfg.image_size))
                ids.append(resized[key])
            self.frame_set.append(ids)
            n = len(ep.t_ns)
            idx = [np.asarray(ep.frame_index[c], dtype=np.int64)[:n] for c in cfg.cameras]
            self.frame_index.append(np.stack(idx, axis=1) if idx else np.zeros((n, 0), dtype=np.int64))
        self._schedules: dict[int, _Schedule] = {}

    # ---- the schedule ----
    def _schedule(self, epoch: int) -> _Schedule:
        if epoch not in self._schedules:
            self._schedules = {epoch: _Schedule(self.lengths, self.n_streams,
                                                np.random.default_rng((self.seed, epoch)))}
        return self._schedules[epoch]

    def windows_in(self, epoch: int) -> int:
        return -(-self._schedule(epoch).length // self.seq_len)

    def windows(self, epoch: int, first: int = 0) -> Iterator[Window]:
        for i in range(first, self.windows_in(epoch)):
            yield Window(epoch, i, i * self.seq_len)

    def locate(self, step: int) -> tuple[int, int]:
        """(epoch, window) of the step-th window counted from the start of training (for --resume)."""
        epoch = 0
        while step >= self.windows_in(epoch):
            step -= self.windows_in(epoch)
            epoch += 1
        return epoch, step

    def steps_per_epoch(self) -> int:
        return self.windows_in(0)

    # ---- one window ----
    def batch(self, w: Window) -> dict[str, np.ndarray]:
        sch = self._schedule(w.epoch)
        seq, b = self.seq_len, self.n_streams
        ep = np.full((b, seq), -1, dtype=np.int64)
        t = np.zeros((b, seq), dtype=np.int64)
        end = min(w.start + seq, sch.length)
        ep[:, : end - w.start] = sch.ep[:, w.start:end]
        t[:, : end - w.start] = sch.t[:, w.start:end]
        valid = ep >= 0
        cfg = self.cfg
        state = np.zeros((b, seq, cfg.state_dim), dtype=np.float32)
        action = np.zeros((b, seq, cfg.action_dim), dtype=np.float32)
        n_cam = len(cfg.cameras)
        keys = np.zeros((b, seq, n_cam, 2), dtype=np.int64)  # (frame set, frame) per step and camera
        for i, j in zip(*np.nonzero(valid), strict=True):
            e, s = int(ep[i, j]), int(t[i, j])
            state[i, j] = self.states[e][s]
            action[i, j] = self.actions[e][s + 1]
            for c in range(n_cam):
                keys[i, j, c] = (self.frame_set[e][c], self.frame_index[e][s, c])
        reset = valid & (t == 0)
        if w.start == 0:
            reset[:, 0] = True  # every stream starts an episode at the epoch's first step
        h, wd = cfg.image_size
        if n_cam:
            flat = keys.reshape(-1, 2)
            uniq, inverse = np.unique(flat, axis=0, return_inverse=True)
            frames = np.stack([self.frame_sets[fs][fi] for fs, fi in uniq])
            frame_index = inverse.reshape(b, seq, n_cam)
        else:
            frames = np.zeros((0, h, wd, 3), dtype=np.uint8)
            frame_index = np.zeros((b, seq, 0), dtype=np.int64)
        return {"state": state, "action": action, "valid": valid, "reset": reset, "frames": frames,
                "frame_index": frame_index}

    # ---- for normalization and backbone calibration ----
    def all_states(self) -> np.ndarray:
        return np.concatenate(self.states)

    def all_actions(self) -> np.ndarray:
        return np.concatenate(self.actions)

    def some_images(self, n: int, seed: int = 0) -> np.ndarray:
        """n random frames of every camera, uint8 [n, N, H, W, 3], for calibrating frozen batch norm."""
        rng = np.random.default_rng(seed)
        e = rng.integers(0, len(self.states), size=n)
        out = []
        for k in e:
            t = int(rng.integers(0, max(1, self.lengths[k])))
            out.append(np.stack([self.frame_sets[fs][self.frame_index[k][t, c]]
                                 for c, fs in enumerate(self.frame_set[k])]))
        return np.stack(out)
