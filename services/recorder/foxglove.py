"""Foxglove views of recorded messages, so an episode opens usefully in Foxglove.

Foxglove shows msgpack only as raw messages, so the recorder writes the streams people look at in schemas
Foxglove's panels understand (the protobuf encodings are in common/foxglove_wire.py, shared with `biact viz`):

* Camera frames are stored once, as `foxglove.CompressedImage` on the camera's own key (common/recorded.py):
  the record and the view are the same bytes. `camera_storage = "both"` keeps the older layout (msgpack as
  received plus a second copy on `foxglove/<rig>/camera/<name>`), for the side-by-side benchmark.
* Joint signals -> `biact.JointSample` protobuf on `foxglove/<rig>/arm/<arm>/joints` (θ, θ̇, τ of leader and
  follower by default; the currents on request: `foxglove_joint_signals`), one message per sample at a
  configurable stride (100 Hz by default: the rate the policy learns from; Foxglove's Plot panel draws
  one point per message, and the msgpack channel keeps every 1 kHz sample anyway). Paths read like
  `.follower.tau.j1`, so a plot is set up by name, not by array index.
* Episode events -> `foxglove.Log` JSON, so start/stop/mark show in the Log panel.
"""

from __future__ import annotations

import json

from common.foxglove_wire import (
    COMPRESSED_IMAGE_SCHEMA,
    JointSampleEncoder,
    compressed_image,
    parse_compressed_image,
)
from common.messages import JointStateBlock

JOINT_SIGNALS = ("pos", "vel", "tau", "i_cmd", "i_meas")

_TIME_SCHEMA = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}

LOG_SCHEMA = (
    "foxglove.Log",
    "jsonschema",
    json.dumps(
        {
            "title": "foxglove.Log",
            "type": "object",
            "properties": {
                "timestamp": _TIME_SCHEMA,
                "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
                "message": {"type": "string"},
                "name": {"type": "string"},
                "file": {"type": "string"},
                "line": {"type": "integer"},
            },
        }
    ).encode(),
)


def joints_topic(rig: str, arm: str) -> str:
    return f"foxglove/{rig}/arm/{arm}/joints"


def episode_log_topic(rig: str) -> str:
    return f"foxglove/{rig}/episode"


def image_copy_topic(rig: str, camera: str) -> str:
    """The second image copy of the older layout (camera_storage = "both")."""
    return f"foxglove/{rig}/camera/{camera}"


def log_entry(t_ns: int, message: str, name: str, level: int = 2) -> bytes:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    doc = {
        "timestamp": {"sec": sec, "nsec": nsec},
        "level": level,
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    }
    return json.dumps(doc, separators=(",", ":")).encode()


class JointViews:
    """biact.JointSample messages of state blocks, on the 100 Hz grid of the rig's ticks (or any stride).

    One encoder per joint list (a rig's arms usually share one); `samples(block)` picks the samples on ticks
    divisible by the stride (DABI phase 0 at 100 Hz), so the view of every episode samples the same instants.
    Shared by the recorder and `biact viz`."""

    def __init__(self, hz: float, signals: tuple[str, ...] = JOINT_SIGNALS) -> None:
        self.hz, self.signals = hz, signals
        self._encoders: dict[tuple[str, ...], JointSampleEncoder] = {}

    def encoder(self, joints: list[str]) -> JointSampleEncoder:
        key = tuple(joints)
        enc = self._encoders.get(key)
        if enc is None:
            enc = self._encoders[key] = JointSampleEncoder(joints, self.signals)
        return enc

    def samples(self, msg: JointStateBlock) -> list[tuple[int, int, bytes]]:
        """(t_ns, tick, message bytes) of the block's samples on the stride."""
        stride = max(1, round(1e9 / (self.hz * msg.dt_ns)))
        first = (-msg.first_tick) % stride
        if first >= msg.n:
            return []
        arrays = [getattr(side, s) for side in (msg.leader, msg.follower) for s in self.signals]
        enc = self.encoder(msg.joints)
        t0, dt, tick0, mode = msg.t_ns, msg.dt_ns, msg.first_tick, msg.mode
        return [(t0 + i * dt, tick0 + i, enc.encode_row(t0 + i * dt, tick0 + i, mode, arrays, i))
                for i in range(first, msg.n, stride)]


__all__ = [
    "COMPRESSED_IMAGE_SCHEMA",
    "JOINT_SIGNALS",
    "JointViews",
    "LOG_SCHEMA",
    "compressed_image",
    "episode_log_topic",
    "image_copy_topic",
    "joints_topic",
    "log_entry",
    "parse_compressed_image",
]
