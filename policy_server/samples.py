"""From Episode100 objects (policy_server.dataset) to training samples, and between state arrays and vectors.

A sample at step t of an episode is:
    state   follower[t] rows `in_fields`, flattened field-major  -> [Ds]
    images  the frame matched to t for each camera, resized to the model's image size -> uint8 [N, H, W, 3]
    action  leader[t+1 : t+1+k] rows `out_fields`, flattened    -> [k, Da]
    pad     True for rows past the episode end (their values repeat the last row and are masked in the loss)
The chunk starts one step after the observation, so row 0 of a served chunk applies at obs_t + dt: the server
stamps exactly what the model was trained for, and the arm driver aligns rows to its own clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from policy_server.configuration_biact import BiActConfig
from policy_server.variants import ALL_FIELDS


class EpisodeLike(Protocol):
    """The fields of policy_server.dataset.Episode100 this module reads."""

    name: str
    arms: list[str]
    joints: list[str]
    t_ns: np.ndarray
    follower: np.ndarray  # float32 [T, 3, J_total]
    leader: np.ndarray
    images: dict[str, np.ndarray]  # uint8 [F, H, W, 3]
    frame_index: dict[str, np.ndarray]  # int64 [T]


def rows_to_vector(x: np.ndarray, fields: Sequence[str]) -> np.ndarray:
    """[..., 3, J] (rows pos, vel, tau) -> [..., len(fields) * J], field-major."""
    idx = [ALL_FIELDS.index(f) for f in fields]
    sel = x[..., idx, :]
    return sel.reshape(*sel.shape[:-2], len(idx) * sel.shape[-1])


def vector_to_rows(v: np.ndarray, fields: Sequence[str], n_joints: int) -> np.ndarray:
    """[..., len(fields) * J] -> [..., 3, J] with zeros in the rows the variant does not predict."""
    out = np.zeros((*v.shape[:-1], 3, n_joints), dtype=np.float32)
    parts = v.reshape(*v.shape[:-1], len(fields), n_joints)
    for i, f in enumerate(fields):
        out[..., ALL_FIELDS.index(f), :] = parts[..., i, :]
    return out


def resize_frames(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 [F, h, w, 3] -> uint8 [F, H, W, 3] (area interpolation: the frames are always shrunk)."""
    h, w = size
    if frames.shape[1:3] == (h, w):
        return frames
    import cv2

    return np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])


def check_episodes(episodes: Sequence[EpisodeLike], cameras: Sequence[str]) -> None:
    if not episodes:
        raise ValueError("no episodes to train on")
    first = episodes[0]
    for ep in episodes:
        if list(ep.joints) != list(first.joints) or list(ep.arms) != list(first.arms):
            raise ValueError(f"episode {ep.name!r} has joints {ep.joints}, {first.name!r} has {first.joints}")
        missing = [c for c in cameras if c not in ep.images]
        if missing:
            raise ValueError(f"episode {ep.name!r} lacks cameras {missing} (has {sorted(ep.images)})")
        if ep.follower.shape != ep.leader.shape or ep.follower.shape[1:] != (3, len(ep.joints)):
            raise ValueError(
                f"episode {ep.name!r}: follower {ep.follower.shape} / leader {ep.leader.shape} "
                f"do not match [T, 3, {len(ep.joints)}]"
            )


class ChunkDataset:
    """Indexable samples (see module docstring) over a list of episodes. Images are resized once, shared by
    the DABI phases of one file (they share the image arrays)."""

    def __init__(self, episodes: Sequence[EpisodeLike], cfg: BiActConfig, *, augment: bool = False,
                 seed: int = 0) -> None:
        """augment (the training split): cfg.frame_lag_max frame lag and cfg.image_shift_px shift per camera,
        drawn per sample from a generator seeded with `seed` (so a run is reproducible); validation samples
        are never augmented."""
        check_episodes(episodes, cfg.cameras)
        self.cfg = cfg
        self.k = cfg.chunk_size
        self.frame_lag_max = int(cfg.frame_lag_max) if augment else 0
        self.shift_px = int(cfg.image_shift_px) if augment else 0
        self._rng = np.random.default_rng(seed)
        self.states = [rows_to_vector(ep.follower, cfg.in_fields).astype(np.float32) for ep in episodes]
        self.actions = [rows_to_vector(ep.leader, cfg.out_fields).astype(np.float32) for ep in episodes]
        resized: dict[int, np.ndarray] = {}
        self.frames: list[dict[str, np.ndarray]] = []
        self.frame_index: list[dict[str, np.ndarray]] = []
        for ep in episodes:
            cams = {}
            for c in cfg.cameras:
                key = id(ep.images[c])
                if key not in resized:
                    resized[key] = resize_frames(ep.images[c], cfg.image_size)
                cams[c] = resized[key]
            self.frames.append(cams)
            self.frame_index.append({c: np.asarray(ep.frame_index[c], dtype=np.int64) for c in cfg.cameras})
        # every step with at least one future leader row
        self.index = [(e, t) for e, s in enumerate(self.states) for t in range(len(s) - 1)]

    def __len__(self) -> int:
        return len(self.index)

    def sample(self, i: int) -> dict[str, np.ndarray]:
        e, t = self.index[i]
        act = self.actions[e]
        end = min(t + 1 + self.k, len(act))
        chunk = act[t + 1 : end]
        n_pad = self.k - len(chunk)
        if n_pad:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], n_pad, axis=0)])
        pad = np.zeros(self.k, dtype=bool)
        pad[self.k - n_pad :] = True
        h, w = self.cfg.image_size
        imgs = (
            np.stack([self._shifted(self.frames[e][c][self._frame(e, c, t)]) for c in self.cfg.cameras])
            if self.cfg.cameras
            else np.zeros((0, h, w, 3), dtype=np.uint8)
        )
        return {"state": self.states[e][t], "images": imgs, "action": chunk, "action_is_pad": pad}

    def _frame(self, e: int, cam: str, t: int) -> int:
        """Index of the frame shown at step t: the matched one, or with augmentation one up to frame_lag_max
        frames older (never before the episode's first frame)."""
        i = int(self.frame_index[e][cam][t])
        if self.frame_lag_max > 0:
            i = max(0, i - int(self._rng.integers(0, self.frame_lag_max + 1)))
        return i

    def _shifted(self, img: np.ndarray) -> np.ndarray:
        """img [H, W, 3] translated by (dy, dx), each uniform in [-shift_px, shift_px], with the edge pixels
        repeated into the uncovered border; img itself (not a copy) without augmentation."""
        s = self.shift_px
        if s <= 0:
            return img
        dy, dx = (int(v) for v in self._rng.integers(-s, s + 1, size=2))
        h, w = img.shape[:2]
        rows = np.clip(np.arange(h) - dy, 0, h - 1)
        cols = np.clip(np.arange(w) - dx, 0, w - 1)
        return img[rows[:, None], cols[None, :]]

    def batch(self, indices: Sequence[int]) -> dict[str, Any]:
        """Stacked numpy arrays for these sample indices (to_torch moves them)."""
        items = [self.sample(i) for i in indices]
        return {k: np.stack([it[k] for it in items]) for k in items[0]}

    def all_states(self) -> np.ndarray:
        return np.concatenate(self.states)

    def all_actions(self) -> np.ndarray:
        return np.concatenate(self.actions)

    def some_images(self, n: int, seed: int = 0) -> np.ndarray:
        """n random samples' images, uint8 [n, N, H, W, 3], for calibrating frozen batch norm."""
        rng = np.random.default_rng(seed)
        idx = rng.choice(len(self), size=min(n, len(self)), replace=False)
        return np.stack([self.sample(int(i))["images"] for i in idx])


def to_torch(batch: dict[str, np.ndarray], device: Any) -> dict[str, Any]:
    import torch

    return {
        k: torch.from_numpy(np.ascontiguousarray(v)).to(device, non_blocking=True) for k, v in batch.items()
    }
