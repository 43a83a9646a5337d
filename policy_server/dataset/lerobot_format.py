"""A writer for LeRobot's public dataset format, v3.0 (`codebase_version "v3.0"`), with pyarrow and PyAV only.

    meta/info.json                               fps, features (dtype, shape, names; video info), paths
    meta/stats.json                              per feature: min, max, mean, std, count, q01 q10 q50 q90 q99
    meta/tasks.parquet                           task string (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet     one row per episode: length, tasks, where its rows and video
                                                 frames are (data/*, videos/<key>/*, from/to_timestamp),
                                                 stats/*
    data/chunk-XXX/file-XXX.parquet              one row per frame: the features, timestamp, frame_index,
                                                 episode_index, index (global), task_index
    videos/<key>/chunk-XXX/file-XXX.mp4          one video per camera and file; episodes follow each other in
                                                 it and from_timestamp says where one starts

Episodes are appended to the open data and video files; a new file starts once one passes its size limit
(data_files_size_in_mb, video_files_size_in_mb), and a new chunk every chunks_size files, as LeRobot does.
Video frames carry pts = their index in the file with time base 1/fps, so frame k of an episode is at exactly
from_timestamp + k/fps, which is what LeRobotDataset seeks to. Frames are pushed one at a time
(`write_frame`), so an episode's images are never all in memory.

Statistics: numeric features exactly over the episode (and over the whole dataset for stats.json);
images per channel in [0, 1] over about 100 frames per episode at reduced size, aggregated over episodes by
count, as LeRobot aggregates (its quantiles are count-weighted means of the episodes' quantiles).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
INDEX_FEATURES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
# LeRobot's defaults: AV1 (SVT-AV1, fastest preset), a key frame every 2 frames so any frame decodes after
# at most one other, constant quality 30, 4:2:0 chroma.
VCODECS = {"libsvtav1": "av1", "h264": "h264"}


def _require(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        from common.errors import BiactError

        raise BiactError(
            f"the LeRobot export needs {module.split('.')[0]}: pip install 'biact[lerobot]'"
        ) from None


def _q_key(q: float) -> str:
    return f"q{round(q * 100):02d}"


def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dimension stats of x [N, D] (or [N]) as LeRobot stores them: every value an array, count [1]."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    out = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "count": np.array([x.shape[0]]),
    }
    for q, v in zip(QUANTILES, np.quantile(x, QUANTILES, axis=0), strict=True):
        out[_q_key(q)] = v
    return out


def image_stats(pixels: np.ndarray, count: int) -> dict[str, np.ndarray]:
    """Per-channel stats of sampled pixels [P, 3] in [0, 1], shaped (3, 1, 1); count: the episode's frames."""
    s = feature_stats(pixels)
    return {k: (v if k == "count" else v.reshape(3, 1, 1)) for k, v in s.items()} | {
        "count": np.array([count])
    }


def aggregate_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Count-weighted merge of per-episode stats (parallel variance; quantiles as weighted means)."""
    counts = np.array([float(p["count"][0]) for p in parts])
    total = counts.sum()
    w = counts / total
    shape = (-1,) + (1,) * (parts[0]["mean"].ndim)
    wb = w.reshape(shape)
    means = np.stack([p["mean"] for p in parts])
    mean = (wb * means).sum(0)
    var = (wb * (np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {
        "min": np.min(np.stack([p["min"] for p in parts]), 0),
        "max": np.max(np.stack([p["max"] for p in parts]), 0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": np.array([int(total)]),
    }
    for q in QUANTILES:
        k = _q_key(q)
        out[k] = (wb * np.stack([p[k] for p in parts])).sum(0)
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file + 1 >= chunks_size else (chunk, file + 1)


@dataclass
class VideoSpec:
    height: int
    width: int


class _Video:
    """The open mp4 of one camera: frames appended with consecutive pts (time base 1/fps)."""

    def __init__(self, path: Path, spec: VideoSpec, fps: int, vcodec: str, crf: int, gop: int) -> None:
        # SVT-AV1 prints its whole configuration at info level for every file; warnings and errors only.
        os.environ.setdefault("SVT_LOG", "2")
        av = _require("av")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.frames = 0
        self._av = av
        self._container = av.open(str(path), "w")
        options = {"g": str(gop), "crf": str(crf)}
        if vcodec == "libsvtav1":
            options["preset"] = "12"
        self._stream = self._container.add_stream(vcodec, rate=fps, options=options)
        self._stream.width, self._stream.height = spec.width, spec.height
        self._stream.pix_fmt = "yuv420p"
        self._stream.time_base = Fraction(1, fps)

    def write(self, rgb: np.ndarray) -> None:
        frame = self._av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts = self.frames
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    @property
    def size(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()


@dataclass
class _EpisodeState:
    index: int
    task: str
    extra: dict[str, Any]
    cameras: dict[str, dict[str, Any]] = field(default_factory=dict)  # key -> where its frames went
    frames: dict[str, int] = field(default_factory=dict)
    pixels: dict[str, list[np.ndarray]] = field(default_factory=dict)


class LeRobotV3Writer:
    """Builds one dataset under `root`. Per episode: begin_episode, write_frame per camera and frame (in
    frame order), end_episode with the numeric features; then finish() writes the metadata."""

    def __init__(
        self,
        root: Path,
        *,
        fps: int,
        vectors: dict[str, list[str]],
        cameras: dict[str, VideoSpec],
        robot_type: str | None = None,
        vcodec: str = "libsvtav1",
        crf: int = 30,
        gop: int = 2,
        chunks_size: int = 1000,
        data_files_size_in_mb: int = 100,
        video_files_size_in_mb: int = 200,
    ) -> None:
        if vcodec not in VCODECS:
            raise ValueError(f"vcodec: {vcodec!r} (allowed: {', '.join(VCODECS)})")
        for key, spec in cameras.items():
            if spec.width % 2 or spec.height % 2:
                raise ValueError(
                    f"camera {key}: {spec.width}x{spec.height} has an odd side; 4:2:0 video needs even sides "
                    "(choose an --image-size)"
                )
        self.pa = _require("pyarrow")
        self.pq = _require("pyarrow.parquet")
        _require("av")
        self.root = Path(root)
        self.fps, self.vectors, self.cameras = int(fps), dict(vectors), dict(cameras)
        self.robot_type, self.vcodec, self.crf, self.gop = robot_type, vcodec, crf, gop
        self.chunks_size = chunks_size
        self.data_mb, self.video_mb = data_files_size_in_mb, video_files_size_in_mb
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self.episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        self.total_frames = 0
        self._data_file = (0, 0)
        self._data_writer = None
        self._data_path: Path | None = None
        self._video_file = {k: (0, 0) for k in cameras}
        self._videos: dict[str, _Video] = {}
        self._video_info: dict[str, dict[str, Any]] = {}
        self._numeric: dict[str, list[np.ndarray]] = {k: [] for k in (*vectors, *INDEX_FEATURES)}
        self._ep: _EpisodeState | None = None

    # ---------------------------------------------------------------------------------------- features
    def features(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for key, names in self.vectors.items():
            out[key] = {"dtype": "float32", "shape": [len(names)], "names": list(names)}
        for key, spec in self.cameras.items():
            out[key] = {
                "dtype": "video",
                "shape": [spec.height, spec.width, 3],
                "names": ["height", "width", "channels"],
                "info": self._video_info.get(key, {}),
            }
        for key, dtype in INDEX_FEATURES.items():
            out[key] = {"dtype": dtype, "shape": [1], "names": None}
        return out

    # ---------------------------------------------------------------------------------------- episodes
    def begin_episode(self, task: str, extra: dict[str, Any] | None = None) -> int:
        if self._ep is not None:
            raise RuntimeError("begin_episode before the previous episode ended")
        index = len(self.episodes)
        ep = _EpisodeState(index, task, dict(extra or {}))
        for key, spec in self.cameras.items():
            video = self._videos.get(key)
            if video is not None and video.size >= self.video_mb * 1e6:
                video.close()
                self._video_file[key] = _next_file(*self._video_file[key], self.chunks_size)
                video = None
            if video is None:
                chunk, file = self._video_file[key]
                path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
                video = self._videos[key] = _Video(path, spec, self.fps, self.vcodec, self.crf, self.gop)
            chunk, file = self._video_file[key]
            ep.cameras[key] = {"chunk": chunk, "file": file, "first": video.frames}
            ep.frames[key] = 0
            ep.pixels[key] = []
        self._ep = ep
        return index

    def write_frame(self, key: str, rgb: np.ndarray) -> None:
        """The episode's next frame of camera `key`: uint8 [H, W, 3] RGB of the camera's size."""
        ep = self._ep
        assert ep is not None, "write_frame outside an episode"
        spec = self.cameras[key]
        if rgb.shape != (spec.height, spec.width, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"camera {key}: frame {rgb.shape} {rgb.dtype}, expected ({spec.height}, "
                             f"{spec.width}, 3) uint8")
        self._videos[key].write(rgb)
        k = ep.frames[key]
        ep.frames[key] = k + 1
        if k % 10 == 0:  # stats sample: every 10th frame, at most about 150 px a side
            step = max(1, max(spec.height, spec.width) // 150)
            ep.pixels[key].append(rgb[::step, ::step].reshape(-1, 3).astype(np.float32) / 255.0)

    def end_episode(self, vectors: dict[str, np.ndarray]) -> dict[str, Any]:
        """Close the episode with its numeric features ({key: float [T, D]}); every camera must have had
        exactly T frames. Returns the episode's metadata row."""
        ep = self._ep
        assert ep is not None, "end_episode outside an episode"
        self._ep = None
        lengths = {len(v) for v in vectors.values()}
        if set(vectors) != set(self.vectors) or len(lengths) != 1:
            raise ValueError(f"episode {ep.index}: vectors {sorted(vectors)} of lengths {sorted(lengths)}")
        n = lengths.pop()
        if n < 1:
            raise ValueError(f"episode {ep.index} has no frames")
        for key, got in ep.frames.items():
            if got != n:
                raise ValueError(f"episode {ep.index}: camera {key} got {got} frames for {n} rows")
        task_index = self.tasks.setdefault(ep.task, len(self.tasks))
        frame_index = np.arange(n, dtype=np.int64)
        columns: dict[str, np.ndarray] = {k: np.asarray(v, dtype=np.float32) for k, v in vectors.items()}
        columns["timestamp"] = (frame_index / self.fps).astype(np.float32)
        columns["frame_index"] = frame_index
        columns["episode_index"] = np.full(n, ep.index, dtype=np.int64)
        columns["index"] = np.arange(self.total_frames, self.total_frames + n, dtype=np.int64)
        columns["task_index"] = np.full(n, task_index, dtype=np.int64)
        where = self._write_rows(columns)
        stats = {k: feature_stats(v) for k, v in columns.items()}
        for key in self.cameras:
            stats[key] = image_stats(np.concatenate(ep.pixels[key]), n)
        row: dict[str, Any] = {
            "episode_index": ep.index,
            "tasks": [ep.task],
            "length": n,
            "data/chunk_index": where[0],
            "data/file_index": where[1],
            "dataset_from_index": self.total_frames,
            "dataset_to_index": self.total_frames + n,
        }
        for key, at in ep.cameras.items():
            row[f"videos/{key}/chunk_index"] = at["chunk"]
            row[f"videos/{key}/file_index"] = at["file"]
            row[f"videos/{key}/from_timestamp"] = at["first"] / self.fps
            row[f"videos/{key}/to_timestamp"] = (at["first"] + n) / self.fps
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        for feat, s in stats.items():
            for name, value in s.items():
                row[f"stats/{feat}/{name}"] = np.asarray(value).tolist()
        row.update(ep.extra)
        self.episodes.append(row)
        self.episode_stats.append(stats)
        for k in self._numeric:
            self._numeric[k].append(columns[k])
        self.total_frames += n
        return row

    def _write_rows(self, columns: dict[str, np.ndarray]) -> tuple[int, int]:
        pa = self.pa
        if self._data_writer is not None and self._data_path.stat().st_size >= self.data_mb * 1e6:
            self._data_writer.close()
            self._data_writer = None
            self._data_file = _next_file(*self._data_file, self.chunks_size)
        arrays, fields = [], []
        for key, names in self.vectors.items():
            flat = pa.array(columns[key].reshape(-1), type=pa.float32())
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, len(names)))
            fields.append(pa.field(key, pa.list_(pa.float32(), len(names))))
        for key, dtype in INDEX_FEATURES.items():
            arrays.append(pa.array(columns[key], type=getattr(pa, dtype)()))
            fields.append(pa.field(key, getattr(pa, dtype)()))
        table = pa.Table.from_arrays(arrays, schema=pa.schema(fields))
        if self._data_writer is None:
            chunk, file = self._data_file
            self._data_path = self.root / DATA_PATH.format(chunk_index=chunk, file_index=file)
            self._data_path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = self.pq.ParquetWriter(self._data_path, table.schema, compression="snappy")
        self._data_writer.write_table(table)
        return self._data_file

    # ---------------------------------------------------------------------------------------- finish
    def finish(self) -> Path:
        """Close every file and write meta/: info, stats, tasks, episodes. Returns the dataset root."""
        if self._ep is not None:
            raise RuntimeError("finish() inside an episode")
        if not self.episodes:
            raise ValueError("no episodes were written")
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        for key, video in self._videos.items():
            video.close()
            self._video_info[key] = self._probe(key)
        pa, pq = self.pa, self.pq
        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)

        stats = {k: feature_stats(np.concatenate(v)) for k, v in self._numeric.items()}
        for key in self.cameras:
            stats[key] = aggregate_stats([s[key] for s in self.episode_stats])
        (meta / "stats.json").write_text(json.dumps(_jsonable(stats), indent=2))

        # tasks.parquet as pandas writes DataFrame({"task_index": ...}, index=tasks): the task strings are
        # the index, which LeRobot looks tasks up by (`tasks.iloc[i].name`).
        tasks = sorted(self.tasks, key=self.tasks.get)
        table = pa.table({"task_index": pa.array([self.tasks[t] for t in tasks], pa.int64()),
                          "__index_level_0__": pa.array(tasks, pa.string())})
        table = table.replace_schema_metadata({b"pandas": json.dumps(_pandas_index_metadata()).encode()})
        pq.write_table(table, meta / "tasks.parquet")

        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        cols = list(self.episodes[0])
        pq.write_table(pa.Table.from_pydict({c: [e[c] for e in self.episodes] for c in cols}), path)

        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.cameras else None,
            "features": self.features(),
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        return self.root

    def _probe(self, key: str) -> dict[str, Any]:
        av = _require("av")
        path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            return {
                "video.height": s.height,
                "video.width": s.width,
                "video.codec": s.codec_context.codec.canonical_name,  # "av1", "h264" (not the library)
                "video.pix_fmt": s.pix_fmt,
                "video.is_depth_map": False,
                "video.fps": self.fps,
                "video.channels": 3,
                "has_audio": False,
            }

    def abort(self) -> None:
        """Close what is open and delete the partial dataset (an export that failed leaves nothing)."""
        if self._data_writer is not None:
            self._data_writer.close()
        for video in self._videos.values():
            with contextlib.suppress(Exception):  # tearing down a failed export
                video.close()
        shutil.rmtree(self.root, ignore_errors=True)


def _pandas_index_metadata() -> dict[str, Any]:
    return {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
             "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": "biact"},
        "pandas_version": "2.2.0",
    }
