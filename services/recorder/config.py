"""Recorder configuration (TOML). Every field has a default, so an empty file (or none) is a valid config.

rig = "omx"
out = "runs/episodes"          # `--out` overrides
compression = "none"           # none | lz4 | zstd: JPEG (~98 % of the bytes) does not compress, so the
                               # default spends no CPU on it; zstd shrinks state-only recordings 2-3x
chunk_size = 4194304           # bytes: a chunk also closes when it reaches this size
flush_interval_s = 0.25        # a chunk closes at least this often: bounds what a kill -9 loses
fsync_interval_s = 0.0         # > 0 also forces data to the device this often (power loss); 0 = off
queue_max_bytes = 268435456    # receive -> writer hand-off; beyond it messages drop (counted, logged)
queue_max_items = 20000
gil_switch_interval_s = 0.0005 # the recorder process's GIL switch interval (sys.setswitchinterval); 0 =
                               # Python's default. Zenoh's receive thread and the writer share the GIL: at
                               # the default a writer that released it for a write can wait that long to
                               # get it back while samples keep arriving, and the queue fills
camera_storage = "foxglove"    # JPEG/PNG frames: "foxglove" = stored once as foxglove.CompressedImage
                               # (Foxglove shows it, our readers rebuild the CameraFrame); "msgpack" = the
                               # bytes as received, no image view; "both" = the older layout, both copies
foxglove_image_hz = 0.0        # "both" only: 0 = a copy of every frame; else at most this rate per camera
foxglove_joint_hz = 100.0      # biact.JointSample views for Foxglove's Plot panel; 0 = off, 1000 = all
foxglove_joint_signals = ["pos", "vel", "tau"]  # in the view (+ "i_cmd", "i_meas"; all are in the record)
robot_configs = []             # TOML files (robot config, gains) copied into each episode's metadata
notes = ""                     # operator notes written into each episode's metadata
stop_linger_s = 0.5            # after a stop, marks naming the episode still go in (sim stage results)
resume_window_s = 60.0         # on start, an orphaned episode whose last message is this recent is taken
                               # as still running: the recorder resumes it as a continuation; 0 = never
[transport]                    # common.transport.TransportConfig
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.config import load_config
from common.names import is_name
from common.transport import TransportConfig

from .episode_file import COMPRESSIONS

CAMERA_STORAGE = ("foxglove", "msgpack", "both")


@dataclass
class RecorderConfig:
    rig: str = "sim"
    out: str = "runs/episodes"
    compression: str = "none"
    chunk_size: int = 4 * 1024 * 1024
    flush_interval_s: float = 0.25
    fsync_interval_s: float = 0.0
    queue_max_bytes: int = 256 * 1024 * 1024
    queue_max_items: int = 20000
    gil_switch_interval_s: float = 0.0005
    camera_storage: str = "foxglove"
    foxglove_image_hz: float = 0.0
    foxglove_joint_hz: float = 100.0
    foxglove_joint_signals: list[str] = field(default_factory=lambda: ["pos", "vel", "tau"])
    robot_configs: list[str] = field(default_factory=list)
    notes: str = ""
    stop_linger_s: float = 0.5
    resume_window_s: float = 60.0
    transport: TransportConfig = field(default_factory=TransportConfig)
    source: str = field(default="<defaults>", init=False)  # the file it came from, for the metadata

    def __post_init__(self) -> None:
        # "field: problem (allowed)" ValueErrors: common.config turns them into ConfigError(file, field, ...).
        if not is_name(self.rig):
            raise ValueError(f"rig: {self.rig!r} must match [a-z][a-z0-9_]{{0,31}}")
        if self.compression not in COMPRESSIONS:
            raise ValueError(
                f"compression: unknown value {self.compression!r} (allowed: {', '.join(COMPRESSIONS)})"
            )
        if self.chunk_size < 1024:
            raise ValueError(f"chunk_size: {self.chunk_size} is too small (allowed: >= 1024 bytes)")
        if not 0.01 <= self.flush_interval_s <= 1.0:
            raise ValueError(
                f"flush_interval_s: {self.flush_interval_s} (allowed: 0.01 .. 1.0 s; a kill may lose "
                "up to this much, and the design allows at most 1 s)"
            )
        if not 0.0 <= self.stop_linger_s <= 10.0:
            raise ValueError(f"stop_linger_s: {self.stop_linger_s} (allowed: 0 .. 10 s)")
        if not 0.0 <= self.resume_window_s <= 3600.0:
            raise ValueError(f"resume_window_s: {self.resume_window_s} (allowed: 0 .. 3600 s)")
        if self.queue_max_bytes < 1 << 20:
            raise ValueError(f"queue_max_bytes: {self.queue_max_bytes} (allowed: >= 1 MiB)")
        if self.queue_max_items < 16:
            raise ValueError(f"queue_max_items: {self.queue_max_items} (allowed: >= 16)")
        if self.gil_switch_interval_s != 0 and not 1e-5 <= self.gil_switch_interval_s <= 0.1:
            raise ValueError(f"gil_switch_interval_s: {self.gil_switch_interval_s} (allowed: 0 = Python's "
                             "default, or 0.00001 .. 0.1 s)")
        if self.camera_storage not in CAMERA_STORAGE:
            allowed = ", ".join(CAMERA_STORAGE)
            raise ValueError(f"camera_storage: unknown value {self.camera_storage!r} (allowed: {allowed})")
        if self.foxglove_image_hz < 0:
            raise ValueError(f"foxglove_image_hz: {self.foxglove_image_hz} (allowed: >= 0, 0 = every frame)")
        if self.foxglove_joint_hz < 0:
            raise ValueError(f"foxglove_joint_hz: {self.foxglove_joint_hz} (allowed: >= 0, 0 = off)")
        allowed = ("pos", "vel", "tau", "i_cmd", "i_meas")
        bad = [x for x in self.foxglove_joint_signals if x not in allowed]
        if bad or not self.foxglove_joint_signals or len(set(self.foxglove_joint_signals)) != len(
            self.foxglove_joint_signals
        ):
            raise ValueError(
                f"foxglove_joint_signals: {self.foxglove_joint_signals} (allowed: a non-empty subset of "
                f"{', '.join(allowed)})"
            )
        self.foxglove_joint_signals = [x for x in allowed if x in self.foxglove_joint_signals]
        for p in self.robot_configs:
            if not Path(p).is_file():
                raise ValueError(f"robot_configs: {p} is not a file (allowed: paths to TOML files)")


def load_recorder_config(path: Path | None) -> RecorderConfig:
    """RecorderConfig from a TOML file (typed and checked by common.config); defaults when path is None."""
    if path is None:
        return RecorderConfig()
    cfg = load_config(path, RecorderConfig)
    cfg.source = str(path)
    return cfg
