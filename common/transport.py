"""Zenoh sessions and typed pub/sub for biact services.

- `TransportConfig` is the one place a session's config is assembled (as zenoh-python's examples/common
  does): mode, listen/connect endpoints, multicast scouting (OFF by default: deployments name their endpoints,
  and tests must never find each other's sessions), TLS and ACL sections passed through verbatim, and
  arbitrary extra json5 keys. A peer that names no listen endpoint listens on loopback only, never on
  Zenoh's default `tcp/[::]:0` (every interface, plaintext): a deployment's services join by
  common/deployment.py's rule, and nothing else should be reachable from another host by accident.
- `TypedPublisher` declares once and puts many, encoding and sequencing messages.
- `TypedSubscriber` decodes on Zenoh's callback thread and never lets a bad sample escape: invalid samples are
  counted and dropped, a valid message that does not belong on its key (common.keys.misplaced: another
  schema, rig, arm, camera or service than the key's) is counted and dropped, exceptions in the user's
  callback are counted, and a full queue drops the OLDEST sample (a controller wants the freshest data, and
  blocking Zenoh's thread would stall the whole session). Problems are logged at most once per key per
  second (common.ratelog).
- `declare_status` answers status queries, `declare_token` / `watch_liveliness` give presence.

Zenoh callbacks run on a Zenoh-owned Python thread: the helpers here do only cheap work in them (decode,
count, append) and the user callbacks passed in must not block either. Close sessions explicitly (or use
`with`): finalizers at interpreter exit can hang.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import zenoh

from common import keys
from common.errors import BiactError, MessageError
from common.messages import Status, decode, decoder, encode, encoder
from common.ratelog import RateLimitedLog

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
# Where a peer listens when its config names nothing: loopback, an ephemeral port. Other peers of the same
# host still link to it directly (gossip), nothing off the host can.
PEER_DEFAULT_LISTEN = ["tcp/127.0.0.1:0"]


@dataclass
class TransportConfig:
    """How a process joins the Zenoh network."""

    mode: Literal["peer", "client", "router"] = "peer"
    """peer (default), client (through a router) or router."""
    listen: list[str] = field(default_factory=list)
    """endpoints to listen on, e.g. "tcp/127.0.0.1:7447" or "tls/host:7447"; empty for a peer means
    PEER_DEFAULT_LISTEN (loopback only); a client listens on nothing."""
    connect: list[str] = field(default_factory=list)
    """endpoints to connect to."""
    multicast_scouting: bool = False
    """discover peers by UDP multicast; off so a deployment talks only to the endpoints it names."""
    tls: dict[str, Any] | None = None
    """passed verbatim to zenoh's transport/link/tls (root_ca_certificate, listen_certificate ...)."""
    acl: dict[str, Any] | None = None
    """passed verbatim to zenoh's access_control (enabled, default_permission, rules, subjects, policies)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """any other zenoh config keys, as path -> JSON value, e.g. {"scouting/gossip/enabled": false}."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: {self.mode!r} is not one of {', '.join(MODES)}")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if isinstance(eps, str) or not all(isinstance(e, str) and "/" in e for e in eps):
                raise ValueError(f"{name}: expected a list of endpoints like 'tcp/host:7447', got {eps!r}")
            setattr(self, name, list(eps))
        for name in ("tls", "acl"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name}: expected a table/dict")
        if self.mode == "client" and self.listen:
            raise ValueError(f"listen: a client listens on nothing (it links to its router): {self.listen}")

    @classmethod
    def loopback(cls, port: int, listen: bool, **kw: Any) -> TransportConfig:
        """A peer on 127.0.0.1 that listens on (listen=True) or connects to (listen=False) tcp port `port`."""
        ep = [f"tcp/127.0.0.1:{int(port)}"]
        return cls(listen=ep, **kw) if listen else cls(connect=ep, **kw)

    def to_zenoh(self) -> zenoh.Config:
        """The zenoh.Config this describes (each key via insert_json5, which takes JSON5 text)."""
        cfg = zenoh.Config()
        items: list[tuple[str, Any]] = [
            ("mode", self.mode),
            ("scouting/multicast/enabled", bool(self.multicast_scouting)),
        ]
        if self.listen or self.mode == "peer":
            items.append(("listen/endpoints", self.listen or PEER_DEFAULT_LISTEN))
        if self.connect:
            items.append(("connect/endpoints", self.connect))
        if self.tls is not None:
            items.append(("transport/link/tls", self.tls))
        if self.acl is not None:
            items.append(("access_control", self.acl))
        items.extend(self.extra.items())
        for key, value in items:
            try:
                cfg.insert_json5(key, json.dumps(value))
            except Exception as exc:  # zenoh raises ZError with the reason
                raise BiactError(f"zenoh config key {key!r} = {value!r}: {exc}") from None
        return cfg


def open_session(cfg: TransportConfig | zenoh.Config | None = None) -> zenoh.Session:
    """Open a Zenoh session (default: a peer, multicast scouting off). Close it with .close() or `with`."""
    zcfg = (cfg or TransportConfig()).to_zenoh() if not isinstance(cfg, zenoh.Config) else cfg
    try:
        return zenoh.open(zcfg)
    except Exception as exc:
        where = ""
        if isinstance(cfg, TransportConfig):
            where = f" (mode {cfg.mode}, listen {cfg.listen}, connect {cfg.connect})"
        raise BiactError(f"cannot open zenoh session{where}: {exc}") from None


# ------------------------------------------------------------------------------------------------------------
# Publishing


class TypedPublisher:
    """A declared publisher of biact messages on one key.

    reliable/block: RELIABLE + congestion BLOCK lost nothing through VM freezes here, DROP + express lost a
    few % (FACTS.md), so state and commands default to it; cameras may choose block=False to shed load.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        reliable: bool = True,
        block: bool = True,
        express: bool = False,
        auto_seq: bool = True,
        priority: zenoh.Priority | None = None,
    ) -> None:
        self.key = key
        self.seq = 0  # the next sequence number assigned by put() when auto_seq
        self.auto_seq = auto_seq
        self.counters = {"sent": 0}
        kw: dict[str, Any] = {
            "reliability": zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
            "congestion_control": zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            "express": express,
        }
        if priority is not None:
            kw["priority"] = priority
        self._encode = encoder()
        self._pub = session.declare_publisher(key, **kw)

    def put(self, msg: Any) -> bytes:
        """Encode msg (stamping msg.seq first when auto_seq) and publish it; returns the bytes sent.
        Raises MessageError if msg is invalid: a publisher bug should fail loudly at its source."""
        if self.auto_seq:
            msg.seq = self.seq
        data = self._encode(msg)
        self._pub.put(data)
        self.seq = msg.seq + 1
        self.counters["sent"] += 1
        return data

    def put_bytes(self, data: bytes) -> None:
        """Publish pre-encoded bytes unchanged (benchmarks, the garbage test, replay)."""
        self._pub.put(data)
        self.counters["sent"] += 1

    @property
    def matching(self) -> bool:
        """Whether any subscriber currently matches this key."""
        return bool(self._pub.matching_status.matching)

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):  # already closed with its session
            self._pub.undeclare()

    def __enter__(self) -> TypedPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()


# ------------------------------------------------------------------------------------------------------------
# Subscribing


class TypedSubscriber:
    """Subscribes to a key expression and yields decoded, validated messages.

    msg_type restricts the schema (None accepts any biact message). With on_message, each valid message is
    passed to on_message(msg, key) on Zenoh's thread; otherwise messages queue (at most queue_size, oldest
    dropped first) for recv()/drain(). counters: received (samples seen), invalid (failed decoding or wrong
    type), misplaced (a valid message that does not fit the key it came on, see common.keys.misplaced; also
    counted per reason as misplaced.<reason>), dropped (queue overflow), callback_errors (exceptions raised
    by on_message). last_error holds the latest problem's text for status reports.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        msg_type: type | None = None,
        *,
        on_message: Callable[[Any, str], None] | None = None,
        queue_size: int = 1024,
    ) -> None:
        self.key = key
        self.msg_type = msg_type
        self.counters = {"received": 0, "invalid": 0, "misplaced": 0, "dropped": 0, "callback_errors": 0}
        self.last_error: str | None = None
        self.last_valid_s: float | None = None  # time.monotonic() of the last valid message
        self._period_s: float | None = None  # moving average of the interval between valid messages
        self._on_message = on_message
        self._queue: deque[tuple[Any, str]] = deque()
        self._queue_size = max(1, int(queue_size))
        self._cond = threading.Condition()
        # A key without wildcards only ever delivers samples on itself: pass it along instead of building
        # str(sample.key_expr) per sample (~9 µs of the ~100 µs a state block cost on a cold subscriber).
        self._fixed_key: str | None = None if any(c in key for c in "*$") else key
        # ...and its expectation (schema, rig, name) once, for the per-message key check
        self._expect: keys.Expected | None = None
        if self._fixed_key is not None:
            with contextlib.suppress(ValueError):  # not a biact key: every message is misplaced
                self._expect = keys.expected(key)
        self._warn = RateLimitedLog(log)
        self._decode = decoder(msg_type)
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on Zenoh's thread: it must never raise and never block.
        try:
            self.counters["received"] += 1
            key = self._fixed_key or str(sample.key_expr)
            try:
                msg = self._decode(sample.payload.to_bytes())
            except MessageError as exc:
                self.counters["invalid"] += 1
                self.last_error = f"{key}: {exc}"
                self._warn(key, f"invalid message dropped: {exc}")
                return
            exp = self._expect
            if (exp is None or exp.schema != msg.SCHEMA or msg.rig != exp.rig
                    or (exp.name_field is not None and getattr(msg, exp.name_field) != exp.name)):
                reason = keys.misplaced(key, msg, exp)
                if reason is not None:
                    self._misplaced(key, msg, reason)
                    return
            now = time.monotonic()
            if self.last_valid_s is not None:
                dt = now - self.last_valid_s
                prev = self._period_s
                self._period_s = dt if prev is None else prev + 0.1 * (dt - prev)
            self.last_valid_s = now
            if self._on_message is not None:
                try:
                    self._on_message(msg, key)
                except Exception as exc:  # noqa: BLE001 - a consumer bug is counted, never kills delivery
                    self.counters["callback_errors"] += 1
                    self.last_error = f"{key}: on_message raised {type(exc).__name__}: {exc}"
                    if self.counters["callback_errors"] == 1:
                        log.exception("on_message for %s raised (further errors only counted)", key)
                return
            with self._cond:
                if len(self._queue) >= self._queue_size:
                    self._queue.popleft()
                    self.counters["dropped"] += 1
                self._queue.append((msg, key))
                self._cond.notify()
        except Exception:  # noqa: BLE001 - last line of defence for Zenoh's thread
            self.counters["callback_errors"] += 1

    def _misplaced(self, key: str, msg: Any, reason: str) -> None:
        self.counters["misplaced"] += 1
        name = f"misplaced.{reason}"
        self.counters[name] = self.counters.get(name, 0) + 1
        what = f"{msg.SCHEMA} of rig {getattr(msg, 'rig', '?')!r} does not belong here ({reason})"
        self.last_error = f"{key}: {what}"
        self._warn(key, f"message dropped: {what}")

    def age_s(self) -> float:
        """Seconds since the last valid message (inf if none yet), like the `alive` check of SubMaster."""
        return float("inf") if self.last_valid_s is None else time.monotonic() - self.last_valid_s

    @property
    def rate_hz(self) -> float:
        """Moving-average rate of valid messages (0 until two have arrived); compare with keys.TOPICS."""
        return 1.0 / self._period_s if self._period_s else 0.0

    def recv(self, timeout: float | None = None) -> tuple[Any, str] | None:
        """The oldest queued (msg, key), waiting up to timeout seconds (None: forever); None on timeout."""
        with self._cond:
            if not self._queue and not self._cond.wait_for(lambda: bool(self._queue), timeout):
                return None
            return self._queue.popleft()

    def drain(self) -> list[tuple[Any, str]]:
        """Every queued (msg, key), oldest first, without waiting."""
        with self._cond:
            items = list(self._queue)
            self._queue.clear()
            return items

    def latest(self) -> tuple[Any, str] | None:
        """The newest queued (msg, key), discarding older ones (counted as dropped); None if none."""
        with self._cond:
            if not self._queue:
                return None
            item = self._queue.pop()
            self.counters["dropped"] += len(self._queue)
            self._queue.clear()
            return item

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):  # already closed with its session
            self._sub.undeclare()

    def __enter__(self) -> TypedSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()


# ------------------------------------------------------------------------------------------------------------
# Status and presence


class StatusServer:
    """A queryable that answers every query on its key with the encoded Status returned by fn()."""

    def __init__(self, session: zenoh.Session, key: str, fn: Callable[[], Status]) -> None:
        self.key = key
        self.counters = {"queries": 0, "errors": 0}
        self._fn = fn
        self._seq = 0
        self._q = session.declare_queryable(key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        self.counters["queries"] += 1
        try:
            status = self._fn()
            status.seq = self._seq
            self._seq += 1
            query.reply(self.key, encode(status))
        except Exception as exc:  # noqa: BLE001 - a failing status function must not kill the service
            self.counters["errors"] += 1
            log.warning("status %s failed: %s", self.key, exc)
            with contextlib.suppress(Exception):
                query.reply_err(f"status failed: {exc}".encode())

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):
            self._q.undeclare()

    def __enter__(self) -> StatusServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()


def declare_status(session: zenoh.Session, key: str, fn: Callable[[], Status]) -> StatusServer:
    """Answer status queries on key (keys.status(rig, service)) with fn(); fn runs on Zenoh's thread."""
    return StatusServer(session, key, fn)


def query_status(session: zenoh.Session, key_expr: str, timeout: float = 2.0) -> list[Status]:
    """Query every status queryable matching key_expr; invalid or error replies are skipped."""
    out: list[Status] = []
    for reply in session.get(key_expr, timeout=timeout):
        ok = reply.ok
        if ok is None:
            continue
        try:
            out.append(decode(ok.payload.to_bytes(), Status))
        except MessageError as exc:
            log.warning("invalid status reply on %s: %s", ok.key_expr, exc)
    return out


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """A liveliness token on key (keys.alive(rig, service)); use it in a `with` block, or undeclare().
    Keep a reference for as long as the service is alive: a token that is garbage-collected is undeclared."""
    return session.liveliness().declare_token(key)


def watch_liveliness(
    session: zenoh.Session, key_expr: str, on_change: Callable[[str, bool], None]
) -> zenoh.Subscriber:
    """Call on_change(key, alive) when a token matching key_expr appears (True) or disappears (False).
    Tokens already alive are reported at once (history). on_change runs on Zenoh's thread: keep it short."""

    def _cb(sample: zenoh.Sample) -> None:
        try:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        except Exception:  # noqa: BLE001 - a consumer bug must not kill Zenoh's thread
            log.exception("liveliness callback for %s raised", key_expr)

    return session.liveliness().declare_subscriber(key_expr, _cb, history=True)


def alive_now(session: zenoh.Session, key_expr: str, timeout: float = 1.0) -> list[str]:
    """Keys of the liveliness tokens matching key_expr right now."""
    replies = session.liveliness().get(key_expr, timeout=timeout)
    return [str(r.ok.key_expr) for r in replies if r.ok is not None]
