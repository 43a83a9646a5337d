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

import numpy as np

from common.foxglove_wire import (
    COMPRESSED_IMAGE_SCHEMA,
    JointSampleEncoder,
    compressed_image,
    parse_compressed_image,
)
from common.messages import JointStateBlock
from common.messages.state_fast import wire_side

_F8 = np.dtype("<f8")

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
        self._layouts: dict[tuple[int, int], tuple] = {}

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
        enc = self.encoder(msg.joints)
        t0, dt, tick0, mode = msg.t_ns, msg.dt_ns, msg.first_tick, msg.mode
        wire = self._wire_layout(msg)
        if wire is not None:  # one strided view of the received bytes per sample, no array per signal
            buf, base, strides, shape = wire
            row = shape[2] * 8
            return [(t0 + i * dt, tick0 + i, enc.encode_values(
                        t0 + i * dt, tick0 + i, mode, np.ndarray(shape, _F8, buf, base + i * row, strides)))
                    for i in range(first, msg.n, stride)]
        arrays = [getattr(side, s) for side in (msg.leader, msg.follower) for s in self.signals]
        return [(t0 + i * dt, tick0 + i, enc.encode_row(t0 + i * dt, tick0 + i, mode, arrays, i))
                for i in range(first, msg.n, stride)]

    def _wire_layout(self, msg: JointStateBlock) -> tuple[bytes, int, tuple[int, int, int], tuple] | None:
        """(message bytes, offset of leader's first signal, strides, shape) when both sides of a block decoded
        by the fixed-layout path are views into one message with the view's signals evenly spaced (the
        default pos, vel, tau are): then row i of all of them is one [2, S, J] strided view. Else None."""
        lead, follow = wire_side(msg.leader), wire_side(msg.follower)
        if lead is None or follow is None or lead[0] is not follow[0]:
            return None
        buf, lo, shape = lead
        _, fo, fshape = follow
        # Keyed on the layout's own offset dicts (long-lived, one per layout), held in the entry so their ids
        # cannot be reused while it exists.
        entry = self._layouts.get((id(lo), id(fo)))
        if entry is None or entry[0] is not lo or entry[1] is not fo:
            key = (tuple(lo[s] for s in self.signals), tuple(fo[s] for s in self.signals), shape, fshape)
            if len(self._layouts) >= 256:  # a rig has a few layouts; new names only cost recomputing
                self._layouts.clear()
            entry = self._layouts[(id(lo), id(fo))] = (lo, fo, _even_layout(key))
        layout = entry[2]
        return None if layout is None else (buf, *layout)


def _even_layout(key: tuple) -> tuple[int, tuple[int, int, int], tuple[int, int, int]] | None:
    """(base offset, strides, shape) of the [2, S, J] row view, if the signals' offsets allow one."""
    lo, fo, shape, fshape = key
    if shape != fshape or len(shape) != 2:
        return None
    s = len(lo)
    step = lo[1] - lo[0] if s > 1 else 8
    if step <= 0 or any(b - a != step for side in (lo, fo) for a, b in zip(side, side[1:], strict=False)):
        return None
    side_step = fo[0] - lo[0]
    if side_step <= 0:
        return None
    return lo[0], (side_step, step, 8), (2, s, shape[1])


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
