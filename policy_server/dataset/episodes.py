"""MCAP episodes -> 100 Hz training samples with DABI (DESIGN.md §8). Never imports Zenoh.

* The MCAP files are the only source of truth: the record channels written by the recorder are read back
  with common.recorded (msgpack as received, camera frames stored once as foxglove.CompressedImage, or the
  msgpack frames of older recordings); the Foxglove views are ignored.
* DABI: the 1 kHz signals are decimated to 100 Hz at each of the 10 phase offsets, giving 10 Episode100 per
  file. Sample i of phase p is tick first + p + 10 i, so its values are exactly the 1 kHz values at that tick.
* Images are matched by time: for each sample, per camera, the newest frame whose capture t_ns <= the sample's
  t_ns. Samples before the first frame of every camera are dropped (nothing to show the policy yet).
* Strict: a missing tick in a state stream, a missing camera frame sequence number, a missing requested camera
  or no state at all is a DatasetError naming the file and what is wrong. A training set with holes teaches
  holes.
* Cache (cache_dir): the decoded 1 kHz signals and resized images of one file are saved as an .npz named by a
  key of the file's content and the load options. The content key is sha256 over (file size, first 1 MiB, last
  1 MiB), and over all bytes when the file is under 64 MiB. Why not the whole file always: episodes with four
  cameras are GBs, and hashing them would cost seconds of the load the cache exists to avoid; why not mtime: a
  copy or a checkout changes mtime without changing content. An MCAP's last MiB holds the summary (chunk index
  with offsets, message counts, time range), so any re-recording or truncation changes the key; the only blind
  spot is a same-size edit in the middle of a large file, which nothing in biact does.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.episode_reader import scan
from common.errors import BiactError, MessageError
from common.messages import CameraFrame, EpisodeEvent, JointStateBlock
from common.recorded import record_schema, recorded_message
from common.timing import ROW_NS, TICK_NS

log = logging.getLogger("biact.dataset")

CACHE_VERSION = 1
_FULL_HASH_BELOW = 64 << 20
_EDGE = 1 << 20


class DatasetError(BiactError):
    """An episode cannot be used for training (gap, missing channel, unreadable file)."""


@dataclass
class Episode100:
    name: str
    source: Path
    phase: int
    t_ns: np.ndarray  # int64 [T]
    arms: list[str]
    joints: list[str]  # "<arm>/<joint>", concatenated over arms
    follower: np.ndarray  # float32 [T, 3, J_total], rows pos, vel, tau
    leader: np.ndarray  # float32 [T, 3, J_total]
    images: dict[str, np.ndarray]  # cam -> uint8 [F, H, W, 3] (shared by all phases of one file)
    frame_index: dict[str, np.ndarray]  # cam -> int64 [T], index into images
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


# ------------------------------------------------------------------------------------------------ cache key


def content_key(path: Path) -> str:
    size = path.stat().st_size
    h = hashlib.sha256(f"{CACHE_VERSION}:{size}:".encode())
    with open(path, "rb") as fh:
        if size < _FULL_HASH_BELOW:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        else:
            h.update(fh.read(_EDGE))
            fh.seek(size - _EDGE)
            h.update(fh.read(_EDGE))
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------ decoding


@dataclass
class _Raw:
    """One file decoded at 1 kHz: the common tick span of all arms, and the frames per camera."""

    tick0: int
    t_ns: np.ndarray  # int64 [N]
    arms: list[str]
    joints: list[str]
    follower: np.ndarray  # float32 [N, 3, J]
    leader: np.ndarray
    frame_t: dict[str, np.ndarray]  # cam -> int64 [F]
    images: dict[str, np.ndarray]  # cam -> uint8 [F, H, W, 3]
    meta: dict[str, Any]
    frame_size: dict[str, tuple[int, int]] = field(default_factory=dict)  # cam -> first frame's (H, W)


@dataclass(frozen=True, slots=True)
class FrameStamp:
    """A camera frame without its image: what matching by time and the gap checks need."""

    seq: int
    t_ns: int
    camera: str
    encoding: str
    width: int
    height: int


def _decode_file(
    path: Path, cameras: Sequence[str] | None, image_size: tuple[int, int], images_too: bool = True
) -> _Raw:
    blocks: dict[str, list[JointStateBlock]] = {}
    frames: dict[str, list[CameraFrame]] = {}
    invalid: list[str] = []
    seen_cameras: set[str] = set()

    resets: list[int] = []  # the sim world's reset tick, from the driver's {reset: 1, tick} mark

    def on_message(ch, msg) -> None:
        schema = record_schema(ch)
        if schema == EpisodeEvent.SCHEMA:
            try:
                ev = recorded_message(ch, msg)
            except MessageError:
                return  # an unreadable event costs nothing here; `biact inspect` reports it
            if ev.event == "mark" and ev.meta.get("reset") and isinstance(ev.meta.get("tick"), int):
                resets.append(int(ev.meta["tick"]))
            return
        if schema not in (JointStateBlock.SCHEMA, CameraFrame.SCHEMA):
            return
        try:
            m = recorded_message(ch, msg)
        except MessageError as exc:
            invalid.append(f"{ch.topic}: {exc}")
            return
        if isinstance(m, JointStateBlock):
            blocks.setdefault(m.arm, []).append(m)
        else:
            seen_cameras.add(m.camera)
            if cameras is None or m.camera in cameras:
                keep = m if images_too else FrameStamp(m.seq, m.t_ns, m.camera, m.encoding, m.width, m.height)
                frames.setdefault(m.camera, []).append(keep)

    try:
        res = scan(path, on_message)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from exc
    if res.header is None:
        raise DatasetError(f"{path}: not an MCAP file ({res.error})")
    if not res.complete:
        log.warning(
            "%s is unfinished (%s): using the %d messages that were recovered", path, res.error, res.messages
        )
    if invalid:
        raise DatasetError(f"{path}: {len(invalid)} invalid message(s), first: {invalid[0]}")
    if not blocks:
        raise DatasetError(f"{path}: no JointStateBlock channel (biact/<rig>/arm/<arm>/state) in the file")
    arms = sorted(blocks)
    spans, per_arm = [], {}
    for arm in arms:
        bl = sorted(blocks[arm], key=lambda b: b.first_tick)
        dt = {b.dt_ns for b in bl}
        if dt != {TICK_NS}:
            raise DatasetError(f"{path}: arm {arm} has dt_ns {sorted(dt)}, expected {TICK_NS} (1 kHz)")
        for a, b in zip(bl, bl[1:], strict=False):
            if b.first_tick != a.first_tick + a.n:
                raise DatasetError(
                    f"{path}: gap in arm {arm}'s state: ticks {a.first_tick + a.n}.."
                    f"{b.first_tick - 1} are missing (inspect the file with `biact inspect`)"
                )
        if len({tuple(b.joints) for b in bl}) != 1:
            raise DatasetError(f"{path}: arm {arm}'s joint names change during the episode")
        per_arm[arm] = bl
        spans.append((bl[0].first_tick, bl[-1].first_tick + bl[-1].n))
    lo, hi = max(s[0] for s in spans), min(s[1] for s in spans)
    if resets:
        # A sim episode starts where its world was reset: the blocks before (the previous episode's last pose,
        # in flight when the file opened) stay in the file and out of the data.
        lo = max(lo, min(resets))
    if hi <= lo:
        raise DatasetError(f"{path}: the arms' state streams do not overlap in time")
    n = hi - lo
    joints: list[str] = []
    fol_parts, lead_parts, t_ns = [], [], None
    for arm in arms:
        bl = per_arm[arm]
        joints += [f"{arm}/{j}" for j in bl[0].joints]
        f = np.concatenate([np.stack([b.follower.pos, b.follower.vel, b.follower.tau], 1) for b in bl])
        lead = np.concatenate([np.stack([b.leader.pos, b.leader.vel, b.leader.tau], 1) for b in bl])
        off = lo - bl[0].first_tick
        fol_parts.append(f[off : off + n].astype(np.float32))
        lead_parts.append(lead[off : off + n].astype(np.float32))
        if t_ns is None:
            tt = np.concatenate([b.t_ns + np.arange(b.n, dtype=np.int64) * b.dt_ns for b in bl])
            t_ns = tt[off : off + n].astype(np.int64)
    follower = np.concatenate(fol_parts, axis=2)
    leader = np.concatenate(lead_parts, axis=2)

    cams = sorted(frames) if cameras is None else list(cameras)
    missing = [c for c in cams if c not in frames]
    if missing:
        raise DatasetError(
            f"{path}: camera(s) {', '.join(missing)} not in the file "
            f"(it has {', '.join(sorted(seen_cameras)) or 'none'})"
        )
    frame_t, images = {}, {}
    h, w = image_size
    for cam in cams:
        fr = sorted(frames[cam], key=lambda m: m.seq)
        if resets:  # frames rendered before the reset show the previous episode's world
            fr = [m for m in fr if m.t_ns >= t_ns[0]]
            if not fr:
                raise DatasetError(f"{path}: camera {cam} has no frame after the sim world's reset")
        for a, b in zip(fr, fr[1:], strict=False):
            if b.seq != a.seq + 1:
                raise DatasetError(f"{path}: camera {cam} frames {a.seq + 1}..{b.seq - 1} are missing")
        fr.sort(key=lambda m: m.t_ns)
        frame_t[cam] = np.array([m.t_ns for m in fr], dtype=np.int64)
        if images_too:
            out = np.empty((len(fr), h, w, 3), dtype=np.uint8)
            for i, m in enumerate(fr):
                out[i] = _decode_image(m, (h, w), path)
            images[cam] = out
    meta: dict[str, Any] = dict(res.metadata.get("episode", {}))
    meta["complete"] = res.complete
    meta["metadata"] = res.metadata
    sizes = {c: (frames[c][0].height, frames[c][0].width) for c in cams}
    return _Raw(lo, t_ns, arms, joints, follower, leader, frame_t, images, meta, sizes)


def _decode_image(m: CameraFrame, size: tuple[int, int], path: Path) -> np.ndarray:
    h, w = size
    if m.encoding == "raw_rgb8":
        rgb = np.frombuffer(m.data, np.uint8).reshape(m.height, m.width, 3)
    else:
        bgr = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DatasetError(f"{path}: camera {m.camera} frame {m.seq} does not decode as {m.encoding}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if rgb.shape[:2] != (h, w):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    return rgb


@dataclass
class Signals1k:
    """One episode file at 1 kHz without images: the state of every arm over their common ticks and the
    capture times of every camera's frames (the LeRobot export streams the images in a second pass)."""

    source: Path
    tick0: int  # tick of sample 0
    t_ns: np.ndarray  # int64 [N]
    arms: list[str]
    joints: list[str]  # "<arm>/<joint>", concatenated over arms
    follower: np.ndarray  # float32 [N, 3, J], rows pos, vel, tau
    leader: np.ndarray
    frame_t: dict[str, np.ndarray]  # camera -> int64 [F] capture times, sorted
    frame_size: dict[str, tuple[int, int]]  # camera -> (height, width) of its first frame
    meta: dict[str, Any]


def load_signals(path: Path | str, cameras: Sequence[str] | None = None) -> Signals1k:
    """The 1 kHz signals and frame times of one file, with the same checks as load_episodes (a gap, a
    missing camera or no state is a DatasetError naming the file), but no image decoded or kept."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    raw = _decode_file(path, cameras, (1, 1), images_too=False)
    return Signals1k(path, raw.tick0, raw.t_ns, raw.arms, raw.joints, raw.follower, raw.leader,
                     raw.frame_t, raw.frame_size, raw.meta)


# ------------------------------------------------------------------------------------------------ cache


def _cache_path(cache_dir: Path, key: str, cameras: Sequence[str] | None, size: tuple[int, int]) -> Path:
    opts = hashlib.sha256(json.dumps([sorted(cameras) if cameras else None, list(size)]).encode()).hexdigest()
    return Path(cache_dir) / f"{key[:32]}-{opts[:12]}.npz"


def _save(raw: _Raw, path: Path) -> None:
    arrays = {"t_ns": raw.t_ns, "follower": raw.follower, "leader": raw.leader, "tick0": np.int64(raw.tick0)}
    for cam in raw.images:
        arrays[f"img/{cam}"] = raw.images[cam]
        arrays[f"ft/{cam}"] = raw.frame_t[cam]
    info = {"arms": raw.arms, "joints": raw.joints, "cams": list(raw.images), "meta": raw.meta}
    arrays["info"] = np.frombuffer(json.dumps(info).encode(), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # uncompressed: images are already small, and load speed is the point
    os.replace(tmp, path)


def _load(path: Path) -> _Raw:
    with np.load(path) as z:
        info = json.loads(z["info"].tobytes())
        cams = info["cams"]
        return _Raw(
            int(z["tick0"]),
            z["t_ns"],
            info["arms"],
            info["joints"],
            z["follower"],
            z["leader"],
            {c: z[f"ft/{c}"] for c in cams},
            {c: z[f"img/{c}"] for c in cams},
            info["meta"],
        )


# ------------------------------------------------------------------------------------------------ public API


def _phases(raw: _Raw, path: Path, dabi: bool) -> list[Episode100]:
    stride = ROW_NS // TICK_NS
    out = []
    # Ticks on the 100 Hz grid of the whole rig (tick % 10 == phase), not of this file's first tick, so
    # phase p
    # means the same sampling instants in every episode.
    for phase in range(stride) if dabi else (0,):
        start = (phase - raw.tick0) % stride
        idx = np.arange(start, raw.t_ns.shape[0], stride)
        t = raw.t_ns[idx]
        fidx = {}
        keep = np.ones(len(idx), dtype=bool)
        for cam, ft in raw.frame_t.items():
            fi = np.searchsorted(ft, t, side="right") - 1
            keep &= fi >= 0
            fidx[cam] = fi
        first = int(np.argmax(keep)) if keep.any() else len(idx)
        if not keep[first:].all():  # cannot happen: frame availability only grows with time
            raise DatasetError(f"{path}: frame matching is not monotonic")
        sl = slice(first, None)
        meta = dict(
            raw.meta, phase=phase, first_tick=int(raw.tick0 + idx[first]) if first < len(idx) else None
        )
        out.append(
            Episode100(
                name=f"{path.stem}@{phase}",
                source=path,
                phase=phase,
                t_ns=t[sl].copy(),
                arms=list(raw.arms),
                joints=list(raw.joints),
                follower=raw.follower[idx[sl]],
                leader=raw.leader[idx[sl]],
                images=raw.images,
                frame_index={c: fi[sl].astype(np.int64) for c, fi in fidx.items()},
                meta=meta,
            )
        )
    return out


def load_episodes(
    paths: Iterable[Path | str],
    *,
    cameras: Sequence[str] | None = None,
    image_size: tuple[int, int] = (360, 640),
    dabi: bool = True,
    cache_dir: Path | str | None = None,
) -> list[Episode100]:
    """Episode100 per file and phase (10 per file with dabi, 1 without). See the module docstring."""
    episodes: list[Episode100] = []
    files = [Path(p) for p in paths]
    if not files:
        raise DatasetError("no episode files given")
    try:
        from tqdm import tqdm

        it = tqdm(files, desc="episodes", unit="file", disable=len(files) < 3)
    except ImportError:  # pragma: no cover - tqdm is a dependency
        it = files
    for path in it:
        if not path.is_file():
            raise DatasetError(f"{path}: no such file")
        raw = None
        cpath = None
        if cache_dir is not None:
            cpath = _cache_path(Path(cache_dir), content_key(path), cameras, tuple(image_size))
            if cpath.exists():
                try:
                    raw = _load(cpath)
                except (OSError, ValueError, KeyError) as exc:
                    log.warning("cache %s unreadable (%s): decoding %s again", cpath, exc, path)
        if raw is None:
            raw = _decode_file(path, cameras, tuple(image_size))
            if cpath is not None:
                _save(raw, cpath)
        episodes.extend(_phases(raw, path, dabi))
    return episodes


def split_by_episode(
    episodes: Sequence[Episode100], val_fraction: float, seed: int
) -> tuple[list[Episode100], list[Episode100]]:
    """(train, val): whole files go to one side, so no phase of a validation recording is trained on."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    sources = sorted({str(e.source) for e in episodes})
    rng = np.random.default_rng(seed)
    order = [sources[i] for i in rng.permutation(len(sources))]
    n_val = round(val_fraction * len(sources))
    if val_fraction > 0 and len(sources) > 1:
        n_val = min(max(n_val, 1), len(sources) - 1)
    val_src = set(order[:n_val])
    train = [e for e in episodes if str(e.source) not in val_src]
    val = [e for e in episodes if str(e.source) in val_src]
    return train, val


def normalization_stats(episodes: Sequence[Episode100], std_floor: float = 1e-2) -> dict[str, np.ndarray]:
    """Mean and std per dimension of follower and leader ([3, J] each), std floored (ACT uses 1e-2)."""
    if not episodes:
        raise ValueError("no episodes")
    out: dict[str, np.ndarray] = {}
    for side in ("follower", "leader"):
        x = np.concatenate([getattr(e, side) for e in episodes]).astype(np.float64)
        out[f"{side}_mean"] = x.mean(0).astype(np.float32)
        out[f"{side}_std"] = np.maximum(x.std(0), std_floor).astype(np.float32)
    return out
