"""`biact export lerobot EPISODES... --out DIR`: episode MCAP files -> a LeRobotDataset (format v3.0).

    biact export lerobot runs/episodes/*.mcap --out runs/lerobot/pick_place [--fps 100] [--dabi]

Each episode file becomes one LeRobot episode (with --dabi, one per decimation phase: 1000/fps of them),
sampled from the 1 kHz log at `fps` on the rig's tick grid, exactly as the training dataset samples it
(policy_server/dataset/episodes.py: the same strict checks, the same first sample, the same image matching):

* `observation.state` = follower (θ, θ̇, τ) and `action` = leader (θ, θ̇, τ) at the same tick, float32
  [3·J]: all angles, then all velocities, then all torques, names `<arm>/<joint>.pos|vel|tau` (rad, rad/s,
  N·m; τ is the RFOB's reaction torque, the force the paper learns).
* `observation.images.<camera>`: per sample the newest frame captured at or before it, one AV1 (or H.264)
  video per camera and file.
* the task string: the episode's task and object (`pick_place: foam_ball`), or --task.

Images are streamed: a first pass reads the signals and frame times, a second decodes each needed frame
once, in order, into the encoder (a long episode never sits in memory as pixels). The dataset is written
under DIR.partial and renamed to DIR when complete, so a failed export leaves nothing that looks finished.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.entry import hw_size
from common.episode_reader import scan
from common.errors import BiactError, MessageError
from common.messages import CameraFrame
from common.recorded import record_schema, recorded_message
from common.timing import TICK_NS

from .episodes import DatasetError, Signals1k, load_signals
from .lerobot_format import VCODECS, LeRobotV3Writer, VideoSpec

log = logging.getLogger("biact.export")

QUANTITIES = ("pos", "vel", "tau")
STATE_KEY, ACTION_KEY = "observation.state", "action"


def image_key(camera: str) -> str:
    return f"observation.images.{camera}"


@dataclass
class ExportOptions:
    fps: int = 100
    """samples per second; must divide the 1 kHz source rate (1000/fps ticks apart)."""
    dabi: bool = False
    """one LeRobot episode per decimation phase (1000/fps per file), as the training dataset's DABI."""
    cameras: list[str] | None = None
    """cameras to export (default: every camera of the first episode)."""
    image_size: tuple[int, int] | None = None
    """(H, W) of the videos; default: the recorded size."""
    vcodec: str = "libsvtav1"
    crf: int = 30
    gop: int = 2
    task: str | None = None
    """task string for every episode; default: the episode's task and object."""
    robot_type: str | None = None
    """info.json robot_type; default: the rig name in the first episode."""

    def __post_init__(self) -> None:
        if not 1 <= self.fps <= 1000 or 1000 % self.fps:
            raise ValueError(f"fps: {self.fps} (allowed: a divisor of 1000, the 1 kHz source rate)")
        if self.vcodec not in VCODECS:
            raise ValueError(f"vcodec: {self.vcodec!r} (allowed: {', '.join(VCODECS)})")
        if not 0 <= self.crf <= 63:
            raise ValueError(f"crf: {self.crf} (allowed: 0 .. 63)")
        if self.gop < 1:
            raise ValueError(f"gop: {self.gop} (allowed: >= 1)")


@dataclass
class _Plan:
    """One LeRobot episode: which 1 kHz samples and which frame of each camera at each of them."""

    source: Signals1k
    phase: int
    rows: np.ndarray  # indices into the file's 1 kHz arrays
    frame_pos: dict[str, np.ndarray]  # camera -> index into its time-sorted frames, per row


def task_string(sig: Signals1k, override: str | None) -> str:
    if override:
        return override
    task, obj = str(sig.meta.get("task", "")).strip(), str(sig.meta.get("object", "")).strip()
    if not task and not obj:
        raise DatasetError(f"{sig.source}: the episode metadata names no task or object; pass --task TEXT")
    return f"{task}: {obj}" if task and obj else task or obj


def plan_episodes(sig: Signals1k, fps: int, dabi: bool, cameras: Sequence[str]) -> list[_Plan]:
    """The samples of each phase on the rig's tick grid (tick % stride == phase), from the first tick every
    camera has a frame for: the same rule as the training dataset."""
    stride = 1000 // fps
    plans = []
    for phase in range(stride) if dabi else (0,):
        rows = np.arange((phase - sig.tick0) % stride, sig.t_ns.shape[0], stride)
        t = sig.t_ns[rows]
        pos = {c: np.searchsorted(sig.frame_t[c], t, side="right") - 1 for c in cameras}
        keep = np.ones(len(rows), dtype=bool)
        for p in pos.values():
            keep &= p >= 0
        if not keep.any():
            raise DatasetError(f"{sig.source}: phase {phase}: no sample has a frame of every camera")
        plans.append(_Plan(sig, phase, rows[keep], {c: p[keep] for c, p in pos.items()}))
    return plans


def _vectors(sig: Signals1k, rows: np.ndarray) -> dict[str, np.ndarray]:
    """[T, 3, J] rows pos, vel, tau -> [T, 3*J]: all angles, then velocities, then torques."""
    return {
        STATE_KEY: sig.follower[rows].reshape(len(rows), -1),
        ACTION_KEY: sig.leader[rows].reshape(len(rows), -1),
    }


def vector_names(joints: Sequence[str]) -> list[str]:
    return [f"{j}.{q}" for q in QUANTITIES for j in joints]


class _FrameFeeder:
    """Pushes one episode's frames into the writer in row order while the file is scanned: each needed
    frame is decoded once and written for every row it covers. Frames normally arrive in capture order;
    one that arrives early waits in `pending` until its turn."""

    def __init__(self, writer: LeRobotV3Writer, plan: _Plan, sizes: dict[str, tuple[int, int]]) -> None:
        self.writer, self.plan, self.sizes = writer, plan, sizes
        self.next_row = dict.fromkeys(plan.frame_pos, 0)
        self.arrived = dict.fromkeys(plan.frame_pos, 0)
        self.pending: dict[str, dict[int, CameraFrame]] = {c: {} for c in plan.frame_pos}
        self.seen_t: dict[str, dict[int, int]] = {c: {} for c in plan.frame_pos}

    def offer(self, frame: CameraFrame) -> None:
        cam = frame.camera
        pos_of_row = self.plan.frame_pos.get(cam)
        if pos_of_row is None:
            return
        times = self.plan.source.frame_t[cam]
        # Index among the time-sorted frames (ties: in arrival order).
        dup = self.seen_t[cam].get(frame.t_ns, 0)
        self.seen_t[cam][frame.t_ns] = dup + 1
        pos = int(np.searchsorted(times, frame.t_ns, side="left")) + dup
        row = self.next_row[cam]
        if row >= len(pos_of_row) or pos < pos_of_row[row]:
            return  # never shown (before the first sample, or skipped by a slower sample rate)
        self.pending[cam][pos] = frame
        self._drain(cam)

    def _drain(self, cam: str) -> None:
        pos_of_row, pending = self.plan.frame_pos[cam], self.pending[cam]
        row = self.next_row[cam]
        while row < len(pos_of_row) and int(pos_of_row[row]) in pending:
            want = int(pos_of_row[row])
            rgb = _decode(pending.pop(want), self.sizes[cam], self.plan.source.source)
            while row < len(pos_of_row) and pos_of_row[row] == want:
                self.writer.write_frame(image_key(cam), rgb)
                row += 1
            for p in [p for p in pending if p < want]:
                del pending[p]
        self.next_row[cam] = row

    def check_done(self) -> None:
        for cam, pos_of_row in self.plan.frame_pos.items():
            row = self.next_row[cam]
            if row < len(pos_of_row):
                raise DatasetError(
                    f"{self.plan.source.source}: camera {cam}: frame {int(pos_of_row[row])} of "
                    f"{len(self.plan.source.frame_t[cam])} did not come back on the second read"
                )


def _decode(frame: CameraFrame, size: tuple[int, int], path: Path) -> np.ndarray:
    import cv2

    if frame.encoding == "raw_rgb8":
        rgb = np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, 3)
    else:
        bgr = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DatasetError(f"{path}: camera {frame.camera} frame {frame.seq} does not decode as "
                               f"{frame.encoding}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    h, w = size
    if rgb.shape[:2] != (h, w):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb)


def _stream(writer: LeRobotV3Writer, plan: _Plan, sizes: dict[str, tuple[int, int]]) -> None:
    feeder = _FrameFeeder(writer, plan, sizes)
    errors: list[str] = []

    def on_message(ch, msg) -> None:
        if record_schema(ch) != CameraFrame.SCHEMA:
            return
        try:
            frame = recorded_message(ch, msg)
        except MessageError as exc:
            errors.append(f"{ch.topic}: {exc}")
            return
        feeder.offer(frame)

    scan(plan.source.source, on_message)
    if errors:
        raise DatasetError(f"{plan.source.source}: {len(errors)} invalid frame(s), first: {errors[0]}")
    feeder.check_done()


def _check_same(first: Signals1k, sig: Signals1k) -> None:
    if sig.joints != first.joints:
        raise DatasetError(
            f"{sig.source}: joints {sig.joints} differ from {first.source.name}'s {first.joints}: "
            "one dataset has one state layout (export them separately)"
        )


def export_lerobot(paths: Sequence[Path | str], out: Path | str, opts: ExportOptions,
                   *, progress: bool = True) -> Path:
    """Write the dataset to `out` (which must not exist, or be an empty folder). Returns `out`."""
    files = [Path(p) for p in paths]
    if not files:
        raise DatasetError("no episode files given")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise BiactError(f"{out} exists and is not an empty folder (choose a new --out)")
    from tqdm import tqdm

    signals: list[Signals1k] = []
    for path in tqdm(files, desc="read", unit="file", disable=not progress or len(files) < 2):
        signals.append(load_signals(path, opts.cameras))
    first = signals[0]
    cameras = list(opts.cameras) if opts.cameras is not None else sorted(first.frame_t)
    for sig in signals[1:]:
        _check_same(first, sig)
        missing = [c for c in cameras if c not in sig.frame_t]
        if missing:
            raise DatasetError(f"{sig.source}: camera(s) {', '.join(missing)} not in the file "
                               f"(it has {', '.join(sorted(sig.frame_t)) or 'none'})")
    sizes = {c: opts.image_size or first.frame_size[c] for c in cameras}
    tasks = [task_string(s, opts.task) for s in signals]
    plans = [(s, task, plan_episodes(s, opts.fps, opts.dabi, cameras)) for s, task in zip(signals, tasks,
                                                                                           strict=True)]
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    names = vector_names(first.joints)
    writer = LeRobotV3Writer(
        partial,
        fps=opts.fps,
        vectors={STATE_KEY: names, ACTION_KEY: names},
        cameras={image_key(c): VideoSpec(*sizes[c]) for c in cameras},
        robot_type=opts.robot_type or str(first.meta.get("rig", "")) or None,
        vcodec=opts.vcodec,
        crf=opts.crf,
        gop=opts.gop,
    )
    total = sum(len(p) for _, _, p in plans)
    sources: list[dict[str, Any]] = []
    try:
        bar = tqdm(total=total, desc="export", unit="ep", disable=not progress)
        for sig, task, eps in plans:
            for plan in eps:
                first_tick = int(sig.tick0 + plan.rows[0])
                extra = {"source/file": sig.source.name, "source/phase": plan.phase}
                index = writer.begin_episode(task, extra | {"source/first_tick": first_tick})
                _stream(writer, plan, sizes)
                writer.end_episode(_vectors(sig, plan.rows))
                sources.append({"episode_index": index, "file": str(sig.source), "phase": plan.phase,
                                "first_tick": int(sig.tick0 + plan.rows[0]), "rows": int(len(plan.rows))})
                bar.update(1)
        bar.close()
        writer.finish()
        provenance = {
            "exporter": "biact export lerobot",
            "fps": opts.fps,
            "dabi": opts.dabi,
            "source_rate_hz": 1e9 / TICK_NS,
            "joints": first.joints,
            "units": {"pos": "rad", "vel": "rad/s", "tau": "N*m (RFOB reaction torque)"},
            "state": "follower (pos, vel, tau) of every joint, grouped by quantity",
            "action": "leader (pos, vel, tau) at the same tick: the reference of the bilateral follower law",
            "episodes": sources,
        }
        (partial / "meta" / "biact.json").write_text(json.dumps(provenance, indent=2))
    except BaseException:
        writer.abort()
        raise
    if out.exists():
        out.rmdir()
    os.replace(partial, out)
    return out


# ------------------------------------------------------------------------------------------------ CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("episodes", nargs="+", type=Path, metavar="EPISODE.mcap", help="episode file(s)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="dataset folder to create (must not exist or be empty)")
    parser.add_argument("--fps", type=int, default=100,
                        help="samples per second, a divisor of 1000 (default 100, the rate Bi-ACT learns at)")
    parser.add_argument("--dabi", action="store_true",
                        help="one episode per decimation phase (1000/fps per file), as DABI trains")
    parser.add_argument("--cameras", metavar="A,B", help="cameras to export (default: all)")
    parser.add_argument("--image-size", type=hw_size, metavar="HxW", help="video size (default: as recorded)")
    parser.add_argument("--vcodec", choices=sorted(VCODECS), default="libsvtav1",
                        help="video codec (default libsvtav1: AV1, LeRobot's default)")
    parser.add_argument("--crf", type=int, default=30, help="constant quality, lower is better (default 30)")
    parser.add_argument("--task", help="task string for every episode (default: the episode's task: object)")
    parser.add_argument("--robot-type", help="info.json robot_type (default: the recorded rig name)")


def run(args: argparse.Namespace) -> int:
    cams = [c.strip() for c in args.cameras.split(",") if c.strip()] if args.cameras else None
    opts = ExportOptions(fps=args.fps, dabi=args.dabi, cameras=cams, image_size=args.image_size,
                         vcodec=args.vcodec, crf=args.crf, task=args.task, robot_type=args.robot_type)
    out = export_lerobot(args.episodes, args.out, opts)
    info = json.loads((out / "meta" / "info.json").read_text())
    print(f"{out}: LeRobot dataset {info['codebase_version']}, {info['total_episodes']} episode(s), "
          f"{info['total_frames']} frames at {info['fps']} fps, {info['total_tasks']} task(s), cameras: "
          f"{', '.join(k for k, f in info['features'].items() if f['dtype'] == 'video') or 'none'}")
    return 0
