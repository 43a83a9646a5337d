"""Zenoh -> Foxglove for one rig: what `biact viz` serves, decimated to what a viewer needs.

    Zenoh callback (per sample): classify the key, copy the bytes into an inbox. Nothing else, so the rig's
        publishers (congestion control BLOCK) never wait on a viewer.
    bridge thread (VIEW_HZ):     decode what is due, encode the Foxglove views, log them to the channels.
                                 Work for a channel nobody subscribes to is skipped.

Channels (the topics a recorded episode uses, so one Foxglove layout serves live and recorded data):

    foxglove/<rig>/arm/<arm>/joints  biact.JointSample (protobuf)  leader, follower θ θ̇ τ, currents; joint_hz
    biact/<rig>/camera/<name>        foxglove.CompressedImage      the JPEG as sent (no re-encode); image_hz
    foxglove/<rig>/arm/<arm>/chunk   biact.ChunkView (JSON)        the newest chunk: planned leader trajectory
    foxglove/<rig>/episode           foxglove.Log (JSON)           start / stop / discard / mark
    foxglove/<rig>/cmd               foxglove.Log (JSON)           mode commands
    foxglove/<rig>/rig               biact.RigView (JSON)          modes, faults, episode state, rates; 2 Hz

Blocks wait in a bounded inbox per arm (the oldest dropped past it, counted); a camera and a chunk keep only
their newest message (older ones are decimated, not lost from the rig).
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import keys
from common.errors import MessageError
from common.foxglove_wire import COMPRESSED_IMAGE_SCHEMA, compressed_image
from common.messages import ActionChunk, CameraFrame, Command, EpisodeEvent, JointStateBlock, decode
from services.recorder.foxglove import LOG_SCHEMA, JointViews, episode_log_topic, joints_topic, log_entry

log = logging.getLogger("biact.viz")

VIEW_HZ = 100.0  # the bridge thread's rate: one 100 Hz joint sample per block goes out as it arrives
INBOX_BLOCKS = 200  # per arm: 2 s of blocks at 100/s
RIG_VIEW_HZ = 2.0


def chunk_topic(rig: str, arm: str) -> str:
    return f"foxglove/{rig}/arm/{arm}/chunk"


def cmd_topic(rig: str) -> str:
    return f"foxglove/{rig}/cmd"


def rig_topic(rig: str) -> str:
    return f"foxglove/{rig}/rig"


_STAMP = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
CHUNK_SCHEMA = {
    "title": "biact.ChunkView",
    "description": "The newest ActionChunk of an arm: k planned leader references per joint (x = chunk step)",
    "type": "object",
    "properties": {
        "timestamp": _STAMP,
        "model": {"type": "string"},
        "obs_age_ms": {"type": "number", "description": "t0 - observation time"},
        "dt_ms": {"type": "number"},
        "fields": {"type": "array", "items": {"type": "string"}},
        "pos": {"type": "object", "additionalProperties": {"type": "array", "items": {"type": "number"}}},
        "vel": {"type": "object", "additionalProperties": {"type": "array", "items": {"type": "number"}}},
        "tau": {"type": "object", "additionalProperties": {"type": "array", "items": {"type": "number"}}},
    },
}
RIG_SCHEMA = {
    "title": "biact.RigView",
    "type": "object",
    "properties": {
        "timestamp": _STAMP,
        "modes": {"type": "object", "additionalProperties": {"type": "string"}},
        "faults": {"type": "object", "additionalProperties": {"type": "array", "items": {"type": "string"}}},
        "episode": {
            "type": "object",
            "properties": {
                "recording": {"type": "boolean"},
                "name": {"type": "string"},
                "task": {"type": "string"},
                "elapsed_s": {"type": "number"},
                "marks": {"type": "integer"},
            },
        },
        "rates_hz": {"type": "object", "additionalProperties": {"type": "number"}},
        "viz": {"type": "object", "additionalProperties": {"type": "integer"}},
    },
}


def _stamp(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


@functools.lru_cache(maxsize=1024)
def _parse(key: str) -> keys.KeyInfo | None:
    try:
        return keys.parse(key)
    except ValueError:
        return None


@dataclass
class _Episode:
    recording: bool = False
    name: str = ""
    task: str = ""
    started_ns: int = 0
    last_ns: int = 0
    marks: int = 0


@dataclass
class _Rate:
    """Messages per second of one stream over the last rig view period."""

    count: int = 0
    hz: float = 0.0


@dataclass
class VizStats:
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("received", "ignored", "invalid", "inbox_dropped", "frames_decimated", "published"), 0))


class VizBridge:
    """Subscribes to one rig and logs its views to Foxglove channels of `context` (served by a WebSocket
    server or written by any other Foxglove sink)."""

    def __init__(self, session: Any, rig: str, context: Any, *, joint_hz: float = 100.0,
                 image_hz: float = 30.0) -> None:
        import foxglove

        if joint_hz <= 0 or image_hz <= 0:
            raise ValueError(f"joint_hz={joint_hz}, image_hz={image_hz}: both must be > 0")
        self._fg = foxglove
        self.rig, self.ctx = rig, context
        self.joint_views = JointViews(joint_hz)
        self.image_period_ns = int(1e9 / image_hz)
        self.stats = VizStats()
        self._lock = threading.Lock()
        self._blocks: dict[str, deque[bytes]] = {}
        self._frames: dict[str, bytes] = {}  # camera key -> newest bytes not yet looked at
        self._chunks: dict[str, bytes] = {}
        self._events: deque[tuple[str, bytes]] = deque(maxlen=256)
        self._channels: dict[str, Any] = {}
        self._last_frame_ns: dict[str, int] = {}
        self._modes: dict[str, str] = {}
        self._faults: dict[str, list[str]] = {}
        self._rates: dict[str, _Rate] = {}
        self._episode = _Episode()
        self.latest_t_ns = 0
        self._stop = threading.Event()
        # Channels a layout expects before the first message: episode log, commands, rig view.
        self._channel(episode_log_topic(rig), "json", LOG_SCHEMA)
        self._channel(cmd_topic(rig), "json", LOG_SCHEMA)
        rig_schema = ("biact.RigView", "jsonschema", json.dumps(RIG_SCHEMA).encode())
        self._channel(rig_topic(rig), "json", rig_schema)
        self._sub = session.declare_subscriber(keys.rig_all(rig), self._on_sample)
        self._thread = threading.Thread(target=self._run, name="viz-bridge", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ Zenoh's thread: copy and return
    def _on_sample(self, sample: Any) -> None:
        try:
            c = self.stats.counters
            c["received"] += 1
            key = str(sample.key_expr)
            info = _parse(key)
            if info is None or info.kind not in ("state", "camera", "chunk", "episode", "cmd"):
                c["ignored"] += 1
                return
            data = sample.payload.to_bytes()
            with self._lock:
                if info.kind == "state":
                    box = self._blocks.get(key)
                    if box is None:
                        box = self._blocks[key] = deque(maxlen=INBOX_BLOCKS)
                    if len(box) == box.maxlen:
                        c["inbox_dropped"] += 1
                    box.append(data)
                elif info.kind == "camera":
                    if key in self._frames:
                        c["frames_decimated"] += 1
                    self._frames[key] = data
                elif info.kind == "chunk":
                    self._chunks[key] = data
                else:
                    self._events.append((key, data))
        except Exception:  # noqa: BLE001 - never raise into Zenoh's thread
            self.stats.counters["invalid"] += 1

    # ------------------------------------------------------------------ bridge thread
    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        with contextlib.suppress(Exception):  # already closed with its session
            self._sub.undeclare()

    def _run(self) -> None:
        period = 1.0 / VIEW_HZ
        next_view = time.monotonic()
        next_rig = next_view
        while not self._stop.wait(max(0.0, next_view - time.monotonic())):
            next_view += period
            now = time.monotonic()
            if next_view < now:  # late (a VM freeze): never burst to catch up
                next_view = now + period
            try:
                self.step()
                if now >= next_rig:
                    next_rig = now + 1.0 / RIG_VIEW_HZ
                    self._publish_rig(rates=True)
            except Exception:  # noqa: BLE001 - a bug on one message must not stop the viewer
                self.stats.counters["invalid"] += 1
                log.exception("viz bridge step failed")

    def step(self) -> None:
        """One pass: everything that arrived since the last one (called by the bridge thread)."""
        with self._lock:
            blocks = {k: list(v) for k, v in self._blocks.items() if v}
            for v in self._blocks.values():
                v.clear()
            frames, self._frames = self._frames, {}
            chunks, self._chunks = self._chunks, {}
            events = list(self._events)
            self._events.clear()
        for key, items in blocks.items():
            for data in items:
                self._state(key, data)
        for key, data in frames.items():
            self._frame(key, data)
        for key, data in chunks.items():
            self._chunk(key, data)
        for key, data in events:
            self._event(key, data)

    def _decode(self, key: str, data: bytes, cls: type) -> Any | None:
        try:
            msg = decode(data, cls)
        except MessageError:
            self.stats.counters["invalid"] += 1
            return None
        info = _parse(key)
        name = getattr(msg, "arm", None) or getattr(msg, "camera", None)
        if msg.rig != self.rig or (info.name is not None and name != info.name):
            self.stats.counters["invalid"] += 1  # acted on only on its own key (DESIGN.md §11)
            return None
        self._count(key)
        return msg

    def _count(self, key: str) -> None:
        r = self._rates.get(key)
        if r is None:
            r = self._rates[key] = _Rate()
        r.count += 1

    def _channel(self, topic: str, encoding: str, schema: tuple[str, str, bytes]) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            name, s_enc, data = schema
            ch = self._channels[topic] = self._fg.Channel(
                topic,
                schema=self._fg.Schema(name=name, encoding=s_enc, data=data),
                message_encoding=encoding,
                context=self.ctx,
            )
        return ch

    def _log(self, ch: Any, data: bytes, t_ns: int) -> None:
        ch.log(data, log_time=int(t_ns))
        self.stats.counters["published"] += 1

    def _state(self, key: str, data: bytes) -> None:
        msg = self._decode(key, data, JointStateBlock)
        if msg is None:
            return
        self.latest_t_ns = max(self.latest_t_ns, msg.t_ns + (msg.n - 1) * msg.dt_ns)
        self._modes[msg.arm] = msg.mode
        self._faults[msg.arm] = list(msg.faults)
        enc = self.joint_views.encoder(msg.joints)
        self._chunk_channel(msg.arm)  # advertised with the arm, so a layout finds it before any policy runs
        topic = joints_topic(self.rig, msg.arm)
        ch = self._channels.get(topic)
        if ch is not None and ch.schema().data != enc.schema[2]:  # the arm's joints changed: new channel
            ch.close()
            del self._channels[topic]
        ch = self._channel(topic, "protobuf", enc.schema)
        if not ch.has_sinks():
            return
        for t_ns, _, sample in self.joint_views.samples(msg):
            self._log(ch, sample, t_ns)

    def _frame(self, key: str, data: bytes) -> None:
        ch = self._channel(key, "protobuf", COMPRESSED_IMAGE_SCHEMA)
        if not ch.has_sinks():
            return
        msg = self._decode(key, data, CameraFrame)
        if msg is None:
            return
        last = self._last_frame_ns.get(key)
        if last is not None and 0 <= msg.t_ns - last < self.image_period_ns:
            self.stats.counters["frames_decimated"] += 1
            return
        self._last_frame_ns[key] = msg.t_ns
        payload, fmt = msg.data, msg.encoding
        if fmt == "raw_rgb8":  # Foxglove's CompressedImage takes JPEG/PNG: compress once here
            import cv2

            rgb = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 3)
            payload = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
            fmt = "jpeg"
        self._log(ch, compressed_image(msg.t_ns, msg.camera, payload, fmt), msg.t_ns)

    def _chunk_channel(self, arm: str) -> Any:
        schema = ("biact.ChunkView", "jsonschema", json.dumps(CHUNK_SCHEMA).encode())
        return self._channel(chunk_topic(self.rig, arm), "json", schema)

    def _chunk(self, key: str, data: bytes) -> None:
        ch = self._chunk_channel(_parse(key).name)
        if not ch.has_sinks():
            return
        msg = self._decode(key, data, ActionChunk)
        if msg is None:
            return
        ref = np.asarray(msg.ref, dtype=np.float64)
        doc: dict[str, Any] = {
            "timestamp": _stamp(msg.t0_ns),
            "model": msg.model,
            "obs_age_ms": (msg.t0_ns - msg.obs_t_ns) / 1e6,
            "dt_ms": msg.dt_ns / 1e6,
            "fields": list(msg.fields),
        }
        for r, f in enumerate(("pos", "vel", "tau")):
            doc[f] = {j: ref[:, r, c].tolist() for c, j in enumerate(msg.joints)}
        self._log(ch, json.dumps(doc, separators=(",", ":")).encode(), msg.t0_ns)

    def _event(self, key: str, data: bytes) -> None:
        info = _parse(key)
        if info.kind == "episode":
            ev = self._decode(key, data, EpisodeEvent)
            if ev is None:
                return
            ep = self._episode
            # Elapsed time on the rig's clock (its state blocks'): an operator stamps events with its own
            # clock, which in sim is not the sim time.
            now = self.latest_t_ns or ev.t_ns
            if ev.event == "start":
                self._episode = _Episode(True, ev.episode, ev.task, now, now)
            elif ev.event in ("stop", "discard"):
                ep.recording, ep.last_ns = False, now
            elif ev.event == "mark":
                ep.marks += 1
            text = f"{ev.event} {ev.episode}" + (f" {ev.meta}" if ev.meta else "")
            ch = self._channels[episode_log_topic(self.rig)]
            self._log(ch, log_entry(ev.t_ns, text, "episode"), ev.t_ns)
        else:
            cmd = self._decode(key, data, Command)
            if cmd is None:
                return
            why = f": {cmd.reason}" if cmd.reason else ""
            text = f"mode {cmd.mode} for {', '.join(cmd.arms) or 'all arms'}{why}"
            self._log(self._channels[cmd_topic(self.rig)], log_entry(cmd.t_ns, text, "cmd"), cmd.t_ns)
        self._publish_rig()

    def _publish_rig(self, rates: bool = False) -> None:
        """The rig view; rates=True (the 2 Hz tick) also turns the counts since the last tick into rates."""
        t = self.latest_t_ns or time.time_ns()
        if rates:
            for r in self._rates.values():
                r.hz, r.count = r.count * RIG_VIEW_HZ, 0
        ep = self._episode
        doc = {
            "timestamp": _stamp(t),
            "modes": dict(self._modes),
            "faults": dict(self._faults),
            "episode": {
                "recording": ep.recording,
                "name": ep.name,
                "task": ep.task,
                "elapsed_s": ((t if ep.recording else ep.last_ns) - ep.started_ns) / 1e9 if ep.name else 0.0,
                "marks": ep.marks,
            },
            "rates_hz": {k: round(r.hz, 1) for k, r in self._rates.items()},
            "viz": dict(self.stats.counters),
        }
        self._log(self._channels[rig_topic(self.rig)], json.dumps(doc, separators=(",", ":")).encode(), t)
