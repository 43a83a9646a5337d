"""A recorded episode published back over Zenoh at its recorded timing (`biact replay`), so `biact viz`, the
recorder or a policy server can be exercised without a robot.

    reader thread: scan(MCAP) -> record channels only (common/recorded.py) -> bounded queue
    player:        wait until start + (log_time - first log_time) / speed, then put on the message's own key

What goes out is what the rig sent: msgpack records as recorded (byte for byte), frames stored once as
foxglove.CompressedImage turned back into the CameraFrame they were (re-encoded), views never. Timing follows
the recorder's receive time (log_time), the order is the file's. A late message goes out at once and counts
as late; the schedule never bursts ahead.

Options that change the bytes (so every message is decoded and re-encoded):
* `rig`: publish as another rig (the rig field must match the key: DESIGN.md §11), e.g. beside a live one.
* loops after the first: t_ns, seq and ticks move on by one recording's span, so a consumer sees one
  continuous stream rather than time and sequence numbers jumping back. The span is the state's tick span,
  so blocks join tick to tick; a message that lands on the seam at the same time as the last one sent on its
  key (a frame at the episode's stop instant, and the next pass's first at its start) shows that instant
  twice and is skipped, counted as `seam`, with the key's seq numbers kept contiguous.

Safety: a rig whose arm driver or cameras are alive is refused (replayed commands would move real arms, and
two publishers on one key corrupt both streams); replay under another --rig instead.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common import keys
from common.episode_reader import scan
from common.errors import BiactError, MessageError
from common.messages import (
    ActionChunk,
    Clock,
    JointStateBlock,
    Status,
    WorldState,
    decode,
    encode,
)
from common.recorded import is_record_channel, recorded_message
from common.transport import TypedPublisher, alive_now, declare_status, declare_token

log = logging.getLogger("biact.replay")

SERVICE = "replay"
LIVE_PUBLISHERS = ("arm_driver", "camera")  # services whose keys a replay would publish on
_END = object()


@dataclass
class ReplayOptions:
    speed: float = 1.0
    """1 = recorded timing; 2 = twice as fast; 0 = as fast as the network takes it."""
    loop: bool = False
    """start over at the end (until stopped), with time, sequence numbers and ticks moving on."""
    rig: str | None = None
    """publish as this rig instead of the recorded one."""
    kinds: Sequence[str] | None = None
    """topic kinds to publish (state, chunk, camera, cmd, episode, clock, world); None: all recorded."""
    wait_s: float = 5.0
    """wait up to this long for every key to have a subscriber before the first message."""

    def __post_init__(self) -> None:
        if self.speed < 0:
            raise ValueError(f"speed: {self.speed} (allowed: > 0, or 0 for as fast as possible)")
        if self.kinds is not None:
            allowed = [t.kind for t in keys.TOPICS if t.recorded]
            bad = [k for k in self.kinds if k not in allowed]
            if bad:
                raise ValueError(f"kinds: {bad} (allowed: {', '.join(allowed)})")


@dataclass
class _Item:
    log_ns: int
    key: str
    data: bytes | None  # the record's bytes when they go out unchanged
    msg: Any  # the decoded message


# How far behind its schedule a message may go out before it counts as late (a few ticks: less is scheduling
# noise on a loaded host).
LATE_S = 0.005

@dataclass
class ReplayReport:
    published: dict[str, int] = field(default_factory=dict)
    late: int = 0  # messages that went out more than LATE_S after their time
    max_late_ms: float = 0.0
    loops: int = 0
    seam: int = 0  # messages of a later pass skipped: same key and time as the previous pass's last
    seconds: float = 0.0

    @property
    def total(self) -> int:
        return sum(self.published.values())


def read_items(path: Path, kinds: Sequence[str] | None) -> tuple[list[str], int]:
    """The keys that would be published and the number of messages, from one quick pass."""
    found: dict[str, int] = {}

    def on_message(ch, msg) -> None:
        if is_record_channel(ch) and _kind(ch.topic, kinds):
            found[ch.topic] = found.get(ch.topic, 0) + 1

    res = scan(path, on_message)
    if res.header is None:
        raise BiactError(f"{path}: not an MCAP file ({res.error})")
    if not found:
        what = f" of kinds {', '.join(kinds)}" if kinds else ""
        raise BiactError(f"{path}: no biact messages to replay{what}")
    return sorted(found), sum(found.values())


def _kind(key: str, kinds: Sequence[str] | None) -> str | None:
    try:
        info = keys.parse(key)
    except ValueError:
        return None
    if not keys.TOPIC_BY_KIND[info.kind].recorded or (kinds is not None and info.kind not in kinds):
        return None
    return info.kind


class _Restamp:
    """Moves a message on by whole recordings (loop k) and/or to another rig, returning (key, bytes)."""

    def __init__(self, rig: str | None) -> None:
        self.rig = rig
        self.first: dict[str, tuple[int, int]] = {}  # key -> (first seq, last seq) seen in loop 0
        self.t_span = 0
        self.tick_span = 0
        self._t: list[int] = []  # first, last t_ns of loop 0
        self._ticks: list[int] = []  # first tick, end tick of loop 0 (state blocks)
        self._last_t: dict[str, int] = {}  # key -> t_ns of the last message sent on it (any loop)
        self._skipped: dict[str, int] = {}  # key -> messages skipped on the seam, for contiguous seq

    def observe(self, key: str, msg: Any) -> None:
        """Loop 0: learn the spans."""
        lo, hi = self.first.get(key, (msg.seq, msg.seq))
        self.first[key] = (min(lo, msg.seq), max(hi, msg.seq))
        t = msg.t_ns
        self._last_t[key] = t
        self._t = [min(self._t[0], t), max(self._t[1], t)] if self._t else [t, t]
        if isinstance(msg, JointStateBlock):
            a, b = msg.first_tick, msg.first_tick + msg.n
            self._ticks = [min(self._ticks[0], a), max(self._ticks[1], b)] if self._ticks else [a, b]

    def close_loop(self) -> None:
        if self._ticks:
            self.tick_span = self._ticks[1] - self._ticks[0]
            self.t_span = self.tick_span * 1_000_000
        elif self._t:
            self.t_span = self._t[1] - self._t[0] + 10_000_000

    def apply(self, key: str, msg: Any, loop: int) -> tuple[str, bytes] | None:
        """The key and bytes to send, or None for a message on the seam (see the module docstring)."""
        lo, hi = self.first.get(key, (0, -1))
        src_key = key
        if self.rig is not None:
            info = keys.parse(key)
            key = keys.TOPIC_BY_KIND[info.kind].key(self.rig, info.name)
            msg.rig = self.rig
        if loop:
            dt = loop * self.t_span
            if not isinstance(msg, JointStateBlock) and msg.t_ns + dt <= self._last_t.get(src_key, -1):
                self._skipped[src_key] = self._skipped.get(src_key, 0) + 1
                return None
            msg.seq += loop * (hi - lo + 1) - self._skipped.get(src_key, 0)
            msg.t_ns += dt
            if isinstance(msg, JointStateBlock):
                msg.first_tick += loop * self.tick_span
            elif isinstance(msg, ActionChunk):
                msg.obs_t_ns += dt
                msg.t0_ns += dt
            elif isinstance(msg, Clock | WorldState):
                msg.tick += loop * self.tick_span
        self._last_t[src_key] = msg.t_ns
        return key, encode(msg)


class EpisodePlayer:
    """Publishes one episode file on a session. `run()` blocks until done (or stop is set)."""

    def __init__(self, session: Any, path: Path, opts: ReplayOptions) -> None:
        self.session, self.path, self.opts = session, Path(path), opts
        if not self.path.is_file():
            raise BiactError(f"{self.path}: no such file")
        self.keys, self.count = read_items(self.path, opts.kinds)
        self.rig = opts.rig or keys.parse(self.keys[0]).rig
        self.report = ReplayReport()
        self._restamp = _Restamp(opts.rig)
        self._pubs: dict[str, TypedPublisher] = {}
        self._status_state = "starting"

    def out_key(self, key: str) -> str:
        if self.opts.rig is None:
            return key
        info = keys.parse(key)
        return keys.TOPIC_BY_KIND[info.kind].key(self.opts.rig, info.name)

    def _refuse_live_rig(self) -> None:
        alive = alive_now(self.session, keys.any_of("alive", self.rig), timeout=1.0)
        live = [k for k in alive if k.rsplit("/", 1)[-1].startswith(LIVE_PUBLISHERS)]
        if live:
            raise BiactError(
                f"rig {self.rig} is live ({', '.join(sorted(live))}): replaying onto it would send commands "
                "to real arms and put a second publisher on its keys; replay as another rig with --rig NAME"
            )

    def _status(self) -> Status:
        r = self.report
        return Status(t_ns=time.time_ns(), service=SERVICE, rig=self.rig, state=self._status_state,
                      counters={"published": r.total, "late": r.late, "loops": r.loops, "seam": r.seam},
                      stats={"max_late_ms": r.max_late_ms}, faults=[])

    def run(self, stop: threading.Event | None = None, on_progress: Callable[[int], None] | None = None) -> (
            ReplayReport):
        stop = stop or threading.Event()
        self._refuse_live_rig()
        out_keys = sorted({self.out_key(k) for k in self.keys})
        self._pubs = {k: TypedPublisher(self.session, k, auto_seq=False) for k in out_keys}
        status = declare_status(self.session, keys.status(self.rig, SERVICE), self._status)
        token = declare_token(self.session, keys.alive(self.rig, SERVICE))
        try:
            self._wait_for_subscribers(stop)
            self._status_state = "playing"
            t_start = time.monotonic()
            loop = 0
            while not stop.is_set():
                self._play_once(loop, stop, on_progress)
                self.report.loops = loop + 1
                if not self.opts.loop:
                    break
                if loop == 0:
                    self._restamp.close_loop()
                loop += 1
            self.report.seconds = time.monotonic() - t_start
        finally:
            self._status_state = "done"
            for p in self._pubs.values():
                p.undeclare()
            status.undeclare()
            token.undeclare()
        return self.report

    def _wait_for_subscribers(self, stop: threading.Event) -> None:
        deadline = time.monotonic() + self.opts.wait_s
        while time.monotonic() < deadline and not stop.is_set():
            if all(p.matching for p in self._pubs.values()):
                return
            time.sleep(0.02)
        unmatched = [k for k, p in self._pubs.items() if not p.matching]
        if unmatched and self.opts.wait_s > 0:
            log.warning("no subscriber yet on %s: publishing anyway", ", ".join(unmatched))

    def _play_once(self, loop: int, stop: threading.Event, on_progress) -> None:
        items: queue.Queue = queue.Queue(maxsize=512)  # bounded: a long episode is never all in memory
        failure: list[BaseException] = []
        reader = threading.Thread(target=self._read, args=(items, failure, stop), daemon=True,
                                  name="replay-reader")
        reader.start()
        speed = self.opts.speed
        rewrite = self.opts.rig is not None or loop > 0
        t0_wall, t0_log = time.monotonic(), None
        while True:
            item = items.get()
            if item is _END:
                break
            if stop.is_set():
                continue  # drain so the reader thread ends
            if t0_log is None:
                t0_log = item.log_ns
            if speed > 0:
                due = t0_wall + (item.log_ns - t0_log) / 1e9 / speed
                delay = due - time.monotonic()
                if delay > 0:
                    if stop.wait(delay):
                        continue
                elif delay < -LATE_S:
                    self.report.late += 1
                    self.report.max_late_ms = max(self.report.max_late_ms, -delay * 1e3)
            if loop == 0 and self.opts.loop:
                self._restamp.observe(item.key, item.msg)
            if rewrite or item.data is None:
                out = self._restamp.apply(item.key, item.msg, loop)
                if out is None:
                    self.report.seam += 1
                    continue
                key, data = out
            else:
                key, data = item.key, item.data
            self._pubs[key].put_bytes(data)
            self.report.published[key] = self.report.published.get(key, 0) + 1
            if on_progress is not None:
                on_progress(1)
        reader.join()
        if failure:
            raise failure[0]

    def _read(self, items: queue.Queue, failure: list[BaseException], stop: threading.Event) -> None:
        kinds = self.opts.kinds
        bad: list[str] = []

        def on_message(ch, msg) -> None:
            if stop.is_set() or not is_record_channel(ch) or not _kind(ch.topic, kinds):
                return
            try:
                if ch.message_encoding == "msgpack":
                    data = bytes(msg.data)
                    m = decode(data)
                else:  # a frame stored once: the CameraFrame it was goes out as msgpack
                    data, m = None, recorded_message(ch, msg)
            except MessageError as exc:
                bad.append(f"{ch.topic}: {exc}")
                return
            items.put(_Item(int(msg.log_time), ch.topic, data, m))

        try:
            res = scan(self.path, on_message)
            if res.error and not res.complete:
                log.warning("%s: %s; replayed what was readable", self.path, res.error)
            if bad:
                log.warning("%s: %d invalid message(s) skipped, first: %s", self.path, len(bad), bad[0])
        except BaseException as exc:  # noqa: BLE001 - handed to the player thread, which raises it
            failure.append(exc)
        finally:
            items.put(_END)


__all__ = ["EpisodePlayer", "ReplayOptions", "ReplayReport", "SERVICE", "read_items"]
