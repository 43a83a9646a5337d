"""The recorder's logic, without Zenoh: raw messages in (`offer`), one MCAP file per episode out.

    Zenoh callback ──offer(key, bytes, recv_ns)──> BoundedQueue ──writer thread──> EpisodeFile (.mcap.tmp)
                                                                  │                   └─ finish -> .mcap
                                                                  │                      + index.jsonl
                                                                  └─ EpisodeEvent start/stop/discard/mark

The receive path only copies the payload and stamps the receive time; decoding, Foxglove views and disk I/O
all happen on the writer thread, so a slow disk fills the queue (high-water mark in status) instead of
stalling Zenoh. Every message is decoded once to validate it and to read seq/t_ns; the bytes written are the
bytes received. A message that does not belong on the key it came on (common.keys.misplaced: another schema,
rig, arm or camera) is counted and dropped like an invalid one: never recorded, never obeyed (an episode
event on a command or camera key, or naming another rig, used to start and stop episodes). Problems are logged
at most once per key per second (common.ratelog), every one is counted in status.

MCAP layout of an episode (common/recorded.py reads it back for inspect, the dataset, export and replay):
* topic = the Zenoh key (`biact/<rig>/arm/<arm>/state` ...), message encoding "msgpack", no schema record;
  channel metadata `schema` = the biact schema name. log_time = receive time (recorder's clock),
  publish_time = the message's t_ns, sequence = its seq (mod 2**32).
* camera frames (JPEG/PNG) are stored once, as foxglove.CompressedImage (protobuf) on the camera's key, with
  rig/camera/encoding/size in the channel metadata (`camera_storage = "foxglove"`, the default); "msgpack"
  keeps the bytes as received and no image view, "both" the older layout (msgpack + a Foxglove copy on
  `foxglove/<rig>/camera/<name>`).
* views: `foxglove/<rig>/arm/<arm>/joints` biact.JointSample (protobuf), `foxglove/<rig>/episode`
  foxglove.Log (JSON).
* metadata records: `episode` (name, task, rig, start event meta, notes), `recorder` (versions, host, config),
  `config:<file>` (robot config / gains TOML text), and `episode_end` (counts, drops) when finished.

Episodes say what happened to them: the `status` of `episode_end` and of the index entry is
* `ok`: the whole episode, start to stop, with no tick or frame missing;
* `gap`: start to stop, but ticks or frames are missing or a camera restarted (`gaps` says where and how
  much);
* `interrupted`: the file ends before the episode did: the arm driver restarted (its first_tick went back:
  a new run, whose blocks go into a continuation file) or the recorder was stopped; `reason` says which;
* `continuation`: a later part of an interrupted episode (`<name>-part<k>.mcap`; `continues` names the file
  before it, `gap_s` the time between them without data), ended by the episode's stop;
* `recovered`: an orphaned `.mcap.tmp` of a killed recorder, finalized at the next start (recovery.py);
  if that episode was still running (its last message less than `resume_window_s` before the restart),
  the recorder resumes it as a continuation, confirmed by the episode's stop or a mark naming it (a start of
  another episode first means it had ended while the recorder was down: the unconfirmed part is dropped);
* `failed`: a write error ended it (the `.tmp` keeps what was written).
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import platform
import re
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from common import keys, recorded
from common.errors import MessageError
from common.messages import CameraFrame, EpisodeEvent, JointStateBlock, decode
from common.messages.frame_fast import fast_frame
from common.messages.frame_fast import learn as learn_frame
from common.ratelog import RateLimitedLog

from . import foxglove
from .config import RecorderConfig
from .episode_file import EpisodeFile, EpisodeWriteError, FileOptions
from .queue import BoundedQueue
from .recovery import end_summary, finalize_orphan, find_orphans

log = logging.getLogger("biact.recorder")

INDEX_NAME = "index.jsonl"
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def software_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform(), "host": socket.gethostname()}
    for dist in ("biact", "mcap", "eclipse-zenoh", "mujoco", "numpy"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


@functools.lru_cache(maxsize=4096)
def recorded_kind(key: str) -> str | None:
    """The topic kind if the TOPICS table says the recorder keeps it, else None (status, liveliness, unknown
    keys). Cached: a rig has a few dozen keys and every message asks (the parse cost more than the write)."""
    try:
        info = keys.parse(key)
    except ValueError:
        return None
    return info.kind if keys.TOPIC_BY_KIND[info.kind].recorded else None


@dataclass
class _Stream:
    """Continuity of one state or camera channel within an episode file."""

    next: int | None = None  # the next first_tick (state) or seq (camera) expected
    last_recv_ns: int = 0
    period_ns: float = 0.0  # moving average of the receive interval (to size a restart's gap in messages)
    gaps: int = 0
    missing: int = 0  # ticks (state) or frames (camera)
    restarts: int = 0  # camera restarts (seq back to the start); a driver restart ends the file instead
    lost_s: float = 0.0  # time without data across those restarts

    def as_dict(self) -> dict[str, Any]:
        return {"gaps": self.gaps, "missing": self.missing, "restarts": self.restarts,
                "lost_s": round(self.lost_s, 3)}


@dataclass
class _Episode:
    name: str
    file: EpisodeFile
    task: str
    start_ns: int
    requested: str = ""  # the name the operator's events use
    rig: str = ""
    start_meta: dict = field(default_factory=dict)
    part: int = 1  # 2, 3 ... for continuations
    continues: str = ""  # file this one continues
    gap_s: float = 0.0  # time without data between that file and this one
    confirmed: bool = True  # False: a resumed episode nobody has named since the recorder came back
    continued_in: str = ""  # the continuation that took over when this file was interrupted
    reason: str = ""  # why it ended other than by its stop
    counts: dict[str, int] = field(default_factory=dict)
    streams: dict[str, _Stream] = field(default_factory=dict)
    marks: int = 0
    dropped_at_start: int = 0
    last_image_ns: dict[str, int] = field(default_factory=dict)
    last_recv_ns: int = 0
    frame_channels: dict[str, tuple[tuple[str, int, int], int]] = field(default_factory=dict)
    joint_channels: dict[str, tuple[list[str], int]] = field(default_factory=dict)
    closing_at: float | None = None  # monotonic deadline of the after-stop window (late marks), None: open
    end_ns: int = 0
    end_meta: dict = field(default_factory=dict)

    @property
    def base(self) -> str:
        """The episode's own name, without the -part<k> of a continuation."""
        return self.name.rsplit("-part", 1)[0] if self.part > 1 else self.name

    def names(self, name: str) -> bool:
        return bool(name) and name in (self.requested, self.name, self.base)

    def gaps(self) -> dict[str, dict[str, Any]]:
        return {k: st.as_dict() for k, st in self.streams.items() if st.gaps or st.restarts}


@dataclass
class _Resumable:
    """An orphan's episode that may still be running: what a continuation of it needs."""

    file: str
    name: str
    requested: str
    task: str
    rig: str
    meta: dict[str, str]
    last_recv_ns: int


class Recorder:
    """Owns the queue and the writer thread. `offer` may be called from any thread; the rest from one."""

    def __init__(self, cfg: RecorderConfig, out_dir: Path, *, clock_ns=time.time_ns) -> None:
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.clock_ns = clock_ns
        self.queue = BoundedQueue(cfg.queue_max_bytes, cfg.queue_max_items)
        self.options = FileOptions(
            cfg.chunk_size, cfg.flush_interval_s, cfg.compression, cfg.fsync_interval_s
        )
        self.counters: dict[str, int] = {
            "received": 0,
            "written": 0,
            "invalid": 0,
            "misplaced": 0,
            "not_recorded": 0,
            "idle": 0,
            "dropped_write_error": 0,
            "episodes_finished": 0,  # every finished file, whatever its status
            "episodes_ok": 0,  # ... of which status ok; the others count as episodes_<status>
            "episodes_discarded": 0,
            "episodes_failed": 0,
            "episodes_recovered": 0,
            "driver_restarts": 0,
            "continuations_dropped": 0,
            "events_ignored": 0,
            "internal_errors": 0,
        }
        self.faults: list[str] = []
        self.last_error = ""
        self.finished: list[Path] = []
        self._episode: _Episode | None = None
        self._resumable: _Resumable | None = None
        self._failed_episode: str | None = (
            None  # name of the episode ended by a write error, until next start
        )
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._versions = software_versions()
        self._config_texts = {Path(p).name: Path(p).read_text() for p in cfg.robot_configs}
        self._last_drop_log = 0.0
        self._drops_logged = 0
        self._warn = RateLimitedLog(log)
        self._info = RateLimitedLog(log, level=logging.INFO)
        self._joint_views = (
            foxglove.JointViews(cfg.foxglove_joint_hz, tuple(cfg.foxglove_joint_signals))
            if cfg.foxglove_joint_hz > 0
            else None
        )

    # ------------------------------------------------------------------------------------------ receive side
    def offer(self, key: str, data: bytes, recv_ns: int | None = None) -> bool:
        """Hand one received message to the writer thread. Never blocks; False if it was dropped (queue
        full)."""
        self.counters["received"] += 1
        ok = self.queue.put((key, data, self.clock_ns() if recv_ns is None else recv_ns), len(data))
        if not ok:
            now = time.monotonic()
            if now - self._last_drop_log > 1.0:  # rate-limited, but every drop is counted
                self._last_drop_log = now
                log.error(
                    "recorder queue full (%d items, %.1f MB): dropped %d message(s) so far",
                    len(self.queue),
                    self.queue.nbytes / 1e6,
                    self.queue.dropped,
                )
        return ok

    # ------------------------------------------------------------------------------------------ thread
    # control
    def start(self) -> None:
        if self.cfg.gil_switch_interval_s > 0:  # process-wide: this process's job is recording (config.py)
            sys.setswitchinterval(self.cfg.gil_switch_interval_s)
        self.recover_orphans()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    def recover_orphans(self) -> list[Path]:
        """Finalize every orphaned episode file in out_dir (status `recovered`, with its index entry); the
        newest one whose last message is within resume_window_s is remembered for resuming. Call before
        start()'s thread runs (start() does)."""
        done = []
        newest: _Resumable | None = None
        for orphan in find_orphans(self.out_dir):
            now = self.clock_ns()
            try:
                rec = finalize_orphan(orphan, self.options, now_ns=now)
            except (OSError, EpisodeWriteError) as exc:
                self._fault(f"cannot recover orphaned episode file {orphan.name}: {exc}; it is left as it is")
                continue
            entry = {**end_summary(rec, now), "file": rec.path.name, "rig": self.cfg.rig,
                     "recovered_from": orphan.name, "counts": rec.counts}
            try:
                append_index(self.out_dir, entry)
            except OSError as exc:
                self._fault(f"recovered {rec.path.name} but {INDEX_NAME} could not be updated: {exc}")
            self.counters["episodes_recovered"] += 1
            done.append(rec.path)
            last = rec.last_recv_ns
            window_ns = self.cfg.resume_window_s * 1e9
            recent = last is not None and now - last <= window_ns
            if recent and (newest is None or last > newest.last_recv_ns):
                meta = rec.episode_meta
                newest = _Resumable(rec.path.name, meta.get("episode", rec.name).rsplit("-part", 1)[0],
                                    meta.get("requested_name", ""), meta.get("task", ""),
                                    meta.get("rig", self.cfg.rig), meta, last)
        self._resumable = newest
        if newest is not None:
            log.warning("episode %s may still be running: the next message resumes it as a continuation",
                        newest.name)
        return done

    def close(self, timeout: float = 10.0) -> None:
        """Drain the queue, finish an open episode (its file is complete, status 'interrupted'), stop the
        thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        ep = self._episode
        if ep is not None:
            if ep.closing_at is not None:
                self._finish_episode(ep.end_ns, status="ok", end_meta=ep.end_meta)
            else:
                ep.reason = "the recorder was stopped" + (
                    "" if ep.confirmed else " before anything confirmed the resumed episode was running")
                self._finish_episode(self.clock_ns(), status="interrupted")
        self._warn.flush()
        self._info.flush()

    @property
    def recording(self) -> str | None:
        return self._episode.name if self._episode else None

    def snapshot(self) -> tuple[str, dict[str, int], dict[str, float], list[str]]:
        """(state, counters, stats, faults) for the Status reply."""
        counters = dict(self.counters)
        counters["dropped_queue_full"] = self.queue.dropped
        counters["queue_high_water_items"] = self.queue.high_water_items
        counters["queue_high_water_bytes"] = self.queue.high_water_bytes
        counters["log_lines_held_back"] = self._warn.held_back + self._info.held_back
        ep = self._episode
        stats = {
            "queue_items": float(len(self.queue)),
            "queue_mb": self.queue.nbytes / 1e6,
            "episode_mb": ep.file.bytes_written / 1e6 if ep else 0.0,
        }
        state = f"recording {ep.name}" if ep else ("failed" if self._failed_episode else "idle")
        return state, counters, stats, list(self.faults)

    def _run(self) -> None:
        wait = min(0.05, self.cfg.flush_interval_s / 2)
        while True:
            batch = self.queue.get_batch(wait)
            for key, data, recv_ns in batch:
                try:
                    self._handle(key, data, recv_ns)
                except Exception as exc:  # noqa: BLE001 - a bug on one message must not stop the recording
                    self.counters["internal_errors"] += 1
                    self.last_error = f"{key}: {type(exc).__name__}: {exc}"
                    if self.counters["internal_errors"] == 1:
                        log.exception(
                            "recorder failed on a message of %s (further failures only counted)", key
                        )
                if self._episode is not None and self._episode.file.messages % 64 == 0:
                    self._flush_if_due()  # also inside a long batch, so chunk age stays bounded
            self._flush_if_due()
            ep = self._episode
            if ep is not None and ep.closing_at is not None and time.monotonic() >= ep.closing_at:
                self._finish_episode(ep.end_ns, status="ok", end_meta=ep.end_meta)
            if not batch and self._stop.is_set() and not len(self.queue):
                return

    def _flush_if_due(self) -> None:
        if self._episode is not None:
            try:
                self._episode.file.maybe_flush()
            except EpisodeWriteError as exc:
                self._write_failed(exc)

    # ------------------------------------------------------------------------------------------ per message
    def _handle(self, key: str, data: bytes, recv_ns: int) -> None:
        kind = recorded_kind(key)
        if kind is None:
            self.counters["not_recorded"] += 1
            return
        # A camera frame in a layout already accepted once needs only seq and t_ns checked, and its image
        # stays a view of the received bytes (common/messages/frame_fast.py); anything else decodes in full.
        msg = fast_frame(data) if kind == "camera" else None
        if msg is None:
            try:
                msg = decode(data)
            except MessageError as exc:
                self.counters["invalid"] += 1
                self.last_error = f"{key}: {exc}"
                self._warn(key, f"invalid message dropped: {exc}")
                return
            if kind == "camera" and type(msg) is CameraFrame:
                learn_frame(data, msg)
        reason = keys.misplaced(key, msg)
        if reason is not None:
            self.counters["misplaced"] += 1
            name = f"misplaced.{reason}"
            self.counters[name] = self.counters.get(name, 0) + 1
            what = f"{msg.SCHEMA} of rig {msg.rig!r} does not belong here ({reason})"
            self.last_error = f"{key}: {what}"
            self._warn(key, f"message dropped: {what}")
            return
        if isinstance(msg, EpisodeEvent):
            self._event(key, data, recv_ns, msg)
            return
        ep = self._episode
        if ep is None and self._resumable is not None:
            self._resume(recv_ns)
            ep = self._episode
        if ep is None or ep.closing_at is not None:
            self.counters["dropped_write_error" if self._failed_episode else "idle"] += 1
            return
        if isinstance(msg, JointStateBlock):
            st = ep.streams.get(key)
            if st is not None and st.next is not None and msg.first_tick < st.next:
                self._driver_restarted(ep, key, msg, recv_ns)
                ep = self._episode
                if ep is None:
                    return
        try:
            self._write(ep, key, data, recv_ns, msg)
        except EpisodeWriteError as exc:
            self._write_failed(exc)

    def _write(self, ep: _Episode, key: str, data: bytes, recv_ns: int, msg: Any) -> None:
        f = ep.file
        if isinstance(msg, CameraFrame) and self._stored_once(msg):
            self._write_frame_once(ep, key, recv_ns, msg)
        else:
            cid = f.channel_id(key) or f.channel(
                key, "msgpack", None, {"schema": msg.SCHEMA, "v": str(msg.VERSION)}
            )
            f.add(cid, recv_ns, data, msg.t_ns, msg.seq)
            if isinstance(msg, CameraFrame) and self.cfg.camera_storage == "both":
                self._foxglove_image_copy(ep, msg, recv_ns)
        ep.counts[key] = ep.counts.get(key, 0) + 1
        ep.last_recv_ns = recv_ns
        self.counters["written"] += 1
        if isinstance(msg, CameraFrame):
            self._continuity(ep, key, msg.seq, 1, recv_ns, restart_ok=True)
        elif isinstance(msg, JointStateBlock):
            self._continuity(ep, key, msg.first_tick, msg.n, recv_ns, restart_ok=False)
            if self._joint_views is not None:
                self._foxglove_joints(ep, msg, recv_ns)

    def _continuity(self, ep: _Episode, key: str, first: int, n: int, recv_ns: int, *,
                    restart_ok: bool) -> None:
        """Gaps (first beyond the next expected) and, for cameras, restarts (seq back to the start: a new
        camera process) with the real time without frames. A driver's tick going back never gets here: it
        ends the file (_driver_restarted)."""
        st = ep.streams.get(key)
        if st is None:
            st = ep.streams[key] = _Stream()
        elif st.next is not None:
            dt = recv_ns - st.last_recv_ns
            if first > st.next:
                st.gaps += 1
                st.missing += first - st.next
                self._warn(key, f"{first - st.next} missing in episode {ep.name} ({st.next}..{first - 1})")
            elif first < st.next and restart_ok:
                st.restarts += 1
                st.lost_s += dt / 1e9
                lost = max(0, round(dt / st.period_ns) - 1) if st.period_ns > 0 else 0
                st.missing += lost
                self._warn(key, f"publisher restarted in episode {ep.name} (seq {st.next - 1} -> {first}): "
                                f"{dt / 1e9:.3f} s without data, about {lost} missing")
            if first == st.next and dt > 0:  # consecutive: update the receive period
                st.period_ns = dt if st.period_ns <= 0 else st.period_ns + 0.05 * (dt - st.period_ns)
        st.next = first + n
        st.last_recv_ns = recv_ns

    def _stored_once(self, msg: CameraFrame) -> bool:
        return self.cfg.camera_storage == "foxglove" and msg.encoding in recorded.STORED_ONCE

    def _write_frame_once(self, ep: _Episode, key: str, recv_ns: int, msg: CameraFrame) -> None:
        """The frame as foxglove.CompressedImage on its own key: the record Foxglove shows and our readers
        rebuild (common/recorded.py). A new size or encoding mid-episode opens a second channel of the key."""
        f = ep.file
        shape = (msg.encoding, msg.width, msg.height)
        known = ep.frame_channels.get(key)
        if known is not None and known[0] == shape:
            cid = known[1]
        else:
            cid = f.channel(
                key,
                recorded.FRAME_CHANNEL_ENCODING,
                recorded.FRAME_SCHEMA,
                recorded.frame_channel_metadata(msg),
                cache_key=f"{key}#{msg.encoding}:{msg.width}x{msg.height}",
            )
            ep.frame_channels[key] = (shape, cid)
        f.add_parts(cid, recv_ns, recorded.frame_record_parts(msg), msg.t_ns, msg.seq)

    def _foxglove_image_copy(self, ep: _Episode, msg: CameraFrame, recv_ns: int) -> None:
        """The older layout's second copy of a JPEG/PNG frame, next to the msgpack record."""
        if msg.encoding not in recorded.STORED_ONCE:
            return
        if self.cfg.foxglove_image_hz > 0:
            last = ep.last_image_ns.get(msg.camera)
            if last is not None and msg.t_ns - last < 1e9 / self.cfg.foxglove_image_hz:
                return
            ep.last_image_ns[msg.camera] = msg.t_ns
        topic = foxglove.image_copy_topic(msg.rig, msg.camera)
        cid = ep.file.channel(topic, "protobuf", foxglove.COMPRESSED_IMAGE_SCHEMA)
        ep.file.add(
            cid,
            recv_ns,
            foxglove.compressed_image(msg.t_ns, msg.camera, msg.data, msg.encoding),
            msg.t_ns,
            msg.seq,
        )

    def _foxglove_joints(self, ep: _Episode, msg: JointStateBlock, recv_ns: int) -> None:
        views = self._joint_views
        assert views is not None
        samples = views.samples(msg)
        if not samples:
            return
        known = ep.joint_channels.get(msg.arm)
        if known is not None and known[0] == msg.joints:
            cid = known[1]
        else:  # first block of the arm, or its joints changed: the channel of this joint list
            topic = foxglove.joints_topic(msg.rig, msg.arm)
            shape = topic + "#" + ",".join(msg.joints)
            cid = ep.file.channel(topic, "protobuf", views.encoder(msg.joints).schema, cache_key=shape)
            ep.joint_channels[msg.arm] = (list(msg.joints), cid)
        for t, tick, data in samples:
            ep.file.add(cid, recv_ns, data, t, tick)

    # ------------------------------------------------------------------------------------------ episodes
    def _event(self, key: str, data: bytes, recv_ns: int, ev: EpisodeEvent) -> None:
        name = ev.episode or "-"
        self._info(f"{key} {ev.event}", f"episode event {ev.event} {name} (task {ev.task or '-'})")
        closing = self._episode is not None and self._episode.closing_at is not None
        if closing and ev.event in ("start", "stop"):
            ep = self._episode
            self._finish_episode(ep.end_ns, status="ok", end_meta=ep.end_meta)
            if ev.event == "stop":
                self.counters["events_ignored"] += 1
                return
        res = self._resumable
        if res is not None and self._episode is None and ev.event != "start" and ev.episode in (
                res.requested, res.name):
            self._resume(recv_ns)  # its stop (or a mark) came before any data: resume to record it
        if ev.event == "start":
            self._resumable = None  # a new episode: whatever ran while the recorder was down has ended
            ep = self._episode
            if ep is not None and not ep.confirmed:
                # The resumed episode was never named since: it had ended while the recorder was down, so
                # what this file holds is idle time, not that episode. The recovered file keeps its part.
                ep.file.abandon(delete=True)
                self._episode = None
                self.counters["continuations_dropped"] += 1
                log.warning("episode %s had ended while the recorder was down: its continuation %s is "
                            "dropped", ep.base, ep.name)
            elif ep is not None:
                log.warning("start of %s while %s is recording: finishing %s first", ev.episode, ep.name,
                            ep.name)
                self._finish_episode(recv_ns, status="ok")
            self._start_episode(ev, recv_ns)
            if self._episode is None:
                return
        ep = self._episode
        if ep is None:
            self.counters["events_ignored"] += 1
            self._warn(f"{key} {ev.event}", f"{ev.event} event for {name} ignored: no episode is recording")
            return
        if ev.event in ("stop", "mark") and ep.names(ev.episode):
            ep.confirmed = True
        try:
            self._write(ep, key, data, recv_ns, ev)
            cid = ep.file.channel(foxglove.episode_log_topic(ev.rig), "json", foxglove.LOG_SCHEMA)
            text = f"{ev.event} {ev.episode}" + (f" {ev.meta}" if ev.meta else "")
            ep.file.add(cid, recv_ns, foxglove.log_entry(ev.t_ns, text, "episode"), ev.t_ns, ev.seq)
        except EpisodeWriteError as exc:
            self._write_failed(exc)
            return
        if ev.event == "mark":
            ep.marks += 1
        elif ev.event == "stop":
            if ev.episode and not ep.names(ev.episode):
                log.warning("stop names %s but %s is recording: stopping %s", ev.episode, ep.name, ep.name)
            ep.confirmed = True
            # Data stops here; the file stays open stop_linger_s for the marks that report on the episode
            # (the sim driver sends its final stage mark right after the stop), then it is finished.
            ep.closing_at, ep.end_ns, ep.end_meta = (
                time.monotonic() + self.cfg.stop_linger_s,
                recv_ns,
                dict(ev.meta),
            )
            if self.cfg.stop_linger_s <= 0:
                self._finish_episode(recv_ns, status="ok", end_meta=ev.meta)
        elif ev.event == "discard":
            ep.file.abandon(delete=True)
            self._episode = None
            self.counters["episodes_discarded"] += 1
            log.info("episode %s discarded", ep.name)

    # ---- interruptions and continuations
    def _driver_restarted(self, ep: _Episode, key: str, msg: JointStateBlock, recv_ns: int) -> None:
        """A state block whose first_tick went back: a new arm-driver run. Its samples must not be appended
        to the old run's (the tick would go back inside the file, and `ok` would hide it), so the file ends
        `interrupted` and the episode goes on in a continuation."""
        st = ep.streams[key]
        gap_s = (recv_ns - st.last_recv_ns) / 1e9
        self.counters["driver_restarts"] += 1
        ep.reason = (f"arm driver restarted: {key} first_tick went back from {st.next - msg.n} to "
                     f"{msg.first_tick} after {gap_s:.3f} s without data")
        log.warning("episode %s: %s; the episode goes on in a continuation", ep.name, ep.reason)
        self._continue(ep, recv_ns, gap_s, ep.reason, confirmed=True)

    def _resume(self, recv_ns: int) -> None:
        """The first message after the recorder restarted, with a resumable orphan: continue its episode."""
        res = self._resumable
        assert res is not None
        self._resumable = None
        gap_s = (recv_ns - res.last_recv_ns) / 1e9
        log.warning("resuming episode %s after a recorder restart (%.3f s without data)", res.name, gap_s)
        self._open(res.name, res.requested, res.task, res.rig, res.meta, recv_ns,
                   part=int(res.meta.get("part") or 1) + 1, continues=res.file, gap_s=gap_s,
                   reason="the recorder restarted", confirmed=False)

    def _continue(self, ep: _Episode, recv_ns: int, gap_s: float, reason: str, *, confirmed: bool) -> None:
        name, _ = self._episode_path(f"{ep.base}-part{ep.part + 1}")
        ep.continued_in = f"{name}.mcap"
        self._finish_episode(ep.last_recv_ns or recv_ns, status="interrupted")
        self._open(ep.base, ep.requested, ep.task, ep.rig, ep.start_meta, recv_ns, part=ep.part + 1,
                   continues=f"{ep.name}.mcap", gap_s=gap_s, reason=reason, confirmed=confirmed)

    def _episode_path(self, requested: str) -> tuple[str, Path]:
        base = _SAFE.sub("_", requested).strip("._") if requested else ""
        if not base:
            n = sum(1 for _ in self.out_dir.glob("*.mcap")) + 1
            base = f"ep{n:04d}"
        name, i = base, 1
        while any((self.out_dir / f"{name}{sfx}").exists() for sfx in (".mcap", ".mcap.tmp", ".mcap.orphan")):
            name, i = f"{base}-{i}", i + 1
        return name, self.out_dir / f"{name}.mcap"

    def _start_episode(self, ev: EpisodeEvent, recv_ns: int) -> None:
        meta = {"start_t_ns": ev.t_ns, **ev.meta}
        self._open(ev.episode, ev.episode, ev.task, ev.rig, meta, recv_ns)

    def _open(self, requested: str, operator_name: str, task: str, rig: str, meta: dict, recv_ns: int, *,
              part: int = 1, continues: str = "", gap_s: float = 0.0, reason: str = "",
              confirmed: bool = True) -> None:
        name, path = self._episode_path(requested if part == 1 else f"{requested}-part{part}")
        self._failed_episode = None
        try:
            f = EpisodeFile(path, self.options)
            episode_meta = {
                "episode": name,
                "requested_name": operator_name,
                "task": task,
                "rig": rig,
                "start_recv_ns": recv_ns,
                "notes": self.cfg.notes,
            }
            if part > 1:
                episode_meta.update({"part": part, "continues": continues, "gap_s": round(gap_s, 3),
                                     "continues_because": reason})
            skip = {"episode", "requested_name", "task", "rig", "start_recv_ns", "part", "continues", "gap_s",
                    "continues_because"}
            episode_meta.update({k: v for k, v in meta.items() if k not in skip or k == "notes"})
            f.metadata("episode", {k: str(v) for k, v in episode_meta.items()})
            f.metadata(
                "recorder",
                {
                    **self._versions,
                    "config": self.cfg.source,
                    "compression": self.cfg.compression,
                    "flush_interval_s": str(self.cfg.flush_interval_s),
                },
            )
            for fname, text in self._config_texts.items():
                f.metadata(f"config:{fname}", {"file": fname, "toml": text})
        except EpisodeWriteError as exc:
            self._failed_episode = name
            self.counters["episodes_failed"] += 1
            self._fault(f"cannot start episode {name}: {exc}")
            return
        self._episode = _Episode(name, f, task, recv_ns, requested=operator_name, rig=rig,
                                 start_meta={k: v for k, v in meta.items() if k not in skip},
                                 part=part, continues=continues, gap_s=gap_s, confirmed=confirmed,
                                 dropped_at_start=self.queue.dropped)
        log.info("recording episode %s -> %s", name, f.tmp_path)

    def _finish_episode(self, end_ns: int, *, status: str, end_meta: dict | None = None) -> None:
        ep = self._episode
        assert ep is not None
        self._episode = None
        dropped = self.queue.dropped - ep.dropped_at_start
        gaps = ep.gaps()
        if status == "ok":  # whole from its start to its stop: say so only when nothing is missing
            status = "continuation" if ep.part > 1 else ("gap" if gaps or dropped else "ok")
        summary: dict[str, Any] = {
            "episode": ep.name,
            "status": status,
            "end_recv_ns": end_ns,
            "duration_s": round((end_ns - ep.start_ns) / 1e9, 3),
            "messages": sum(ep.counts.values()),
            "dropped_queue_full": dropped,
            "marks": ep.marks,
        }
        if ep.reason and status == "interrupted":
            summary["reason"] = ep.reason
        if ep.part > 1:
            summary.update({"part": ep.part, "continues": ep.continues, "gap_s": round(ep.gap_s, 3)})
        if ep.continued_in:
            summary["continued_in"] = ep.continued_in
        if gaps:
            summary["gaps"] = gaps
        summary.update({f"stop.{k}": v for k, v in (end_meta or {}).items()})
        try:
            ep.file.metadata(
                "episode_end",
                {**{k: v if isinstance(v, str) else json.dumps(v) if isinstance(v, dict) else str(v)
                    for k, v in summary.items()}, "counts": json.dumps(ep.counts, sort_keys=True)},
            )
            path = ep.file.finish()
        except EpisodeWriteError as exc:
            self._episode = ep
            self._write_failed(exc)
            return
        if dropped:
            self._fault(f"episode {ep.name}: {dropped} message(s) dropped because the queue was full")
        log.info(
            "episode %s finished (%s): %s, %d messages, %.1f MB, %.1f s",
            ep.name,
            status,
            path.name,
            summary["messages"],
            path.stat().st_size / 1e6,
            summary["duration_s"],
        )
        entry = {
            **summary,
            "file": path.name,
            "task": ep.task,
            "rig": self.cfg.rig,
            "start_recv_ns": ep.start_ns,
            "bytes": path.stat().st_size,
            "counts": ep.counts,
        }
        try:
            append_index(self.out_dir, entry)
        except OSError as exc:
            self._fault(f"episode {ep.name} is complete but {INDEX_NAME} could not be updated: {exc}")
        # Counted last: whoever sees episodes_finished go up (status, tests, the demo) finds the index entry.
        self.finished.append(path)
        self.counters[f"episodes_{status}"] = self.counters.get(f"episodes_{status}", 0) + 1
        self.counters["episodes_finished"] += 1

    def _write_failed(self, exc: EpisodeWriteError) -> None:
        ep = self._episode
        self._episode = None
        name = ep.name if ep else "?"
        self._failed_episode = name
        if ep is not None:
            ep.file.abandon(delete=False)  # keep the .tmp: every closed chunk in it is readable
        self.counters["episodes_failed"] += 1
        self._fault(
            f"episode {name} ended: {exc}; the partial file {ep.file.tmp_path if ep else ''} keeps what "
            "was written, earlier episodes are untouched"
        )
        with contextlib.suppress(OSError):
            append_index(
                self.out_dir,
                {
                    "episode": name,
                    "status": "failed",
                    "error": str(exc),
                    "file": ep.file.tmp_path.name if ep else "",
                },
            )

    def _fault(self, text: str) -> None:
        log.error("%s", text)
        self.faults.append(text)
        del self.faults[:-20]


def append_index(out_dir: Path, entry: dict[str, Any]) -> None:
    """Add one line to index.jsonl atomically: write a new file next to it, fsync, rename over the old one.
    A crash or full disk leaves the previous index whole."""
    path = Path(out_dir) / INDEX_NAME
    old = path.read_bytes() if path.exists() else b""
    if old and not old.endswith(b"\n"):
        old += b"\n"
    tmp = path.with_name(INDEX_NAME + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(old + json.dumps(entry, sort_keys=True).encode() + b"\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def read_index(out_dir: Path) -> list[dict[str, Any]]:
    path = Path(out_dir) / INDEX_NAME
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
