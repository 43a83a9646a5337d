"""Zenoh key expressions of biact (DESIGN.md §4) and the one topic table every service reads.

The second level after the rig names the kind of thing (`arm`, `camera`, `status` ...), so an arm and a camera
with the same name can never collide. Every name segment must match `[a-z][a-z0-9_]{0,31}`: builders raise
ValueError otherwise, which also keeps `/`, `*` and `$` out of keys built from config values.

TOPICS follows openpilot's cereal/services.py: one row per key pattern with its message type, nominal rate and
whether the recorder keeps it. Rate checks, status, the recorder and replay all read this table.

`misplaced(key, msg)` is the one rule for where a message belongs: its schema must be the key's row's, and
its rig (and arm, camera or service, for keys that name one) must be the key's. Every subscriber applies it
(common.transport.TypedSubscriber for the services, the recorder on its writer thread, `biact inspect` on a
file): a message that does not fit its key is counted and dropped, never acted on or recorded.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.names import check_name, is_name

ROOT = "biact"
WILD = "*"  # one chunk of a key expression, for subscriptions across arms/cameras/services


@dataclass(frozen=True, slots=True)
class TopicSpec:
    kind: str  # short name used by parse(): state, chunk, camera, ...
    pattern: str  # key expression with <rig> and <name> placeholders
    message: str | None  # class name in common.messages; None for liveliness tokens
    rate_hz: float | None  # nominal rate; None when on demand or per inference
    recorded: bool  # whether the recorder writes it into the episode MCAP
    queryable: bool = False  # answered by a queryable rather than published

    @property
    def message_class(self) -> type | None:
        """The message class itself (imported lazily so this table stays import-light)."""
        if self.message is None:
            return None
        from common import messages

        return getattr(messages, self.message)

    def key(self, rig: str, name: str | None = None) -> str:
        """The concrete key for this topic; `name` is required exactly when the pattern has <name>."""
        check_name(rig, "rig")
        if "<name>" in self.pattern:
            if name is None:
                raise ValueError(f"topic {self.kind!r} needs a name")
            check_name(name, f"{self.kind} name")
            return self.pattern.replace("<rig>", rig).replace("<name>", name)
        if name is not None:
            raise ValueError(f"topic {self.kind!r} takes no name")
        return self.pattern.replace("<rig>", rig)


TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec("state", "biact/<rig>/arm/<name>/state", "JointStateBlock", 100.0, True),
    TopicSpec("chunk", "biact/<rig>/arm/<name>/chunk", "ActionChunk", None, True),
    TopicSpec("camera", "biact/<rig>/camera/<name>", "CameraFrame", 100.0, True),
    TopicSpec("cmd", "biact/<rig>/cmd", "Command", None, True),
    TopicSpec("episode", "biact/<rig>/episode", "EpisodeEvent", None, True),
    # Recorded too: the sim clock ties every stream to sim time, and the world's qpos lets an episode be
    # re-rendered later from any camera at any size (both are a few hundred bytes per message).
    TopicSpec("clock", "biact/<rig>/clock", "Clock", 100.0, True),
    TopicSpec("world", "biact/<rig>/sim/world", "WorldState", 100.0, True),
    TopicSpec("status", "biact/<rig>/status/<name>", "Status", None, False, queryable=True),
    TopicSpec("alive", "biact/<rig>/alive/<name>", None, None, False),
)
TOPIC_BY_KIND: dict[str, TopicSpec] = {t.kind: t for t in TOPICS}


def topic(kind: str) -> TopicSpec:
    """The TOPICS row of one kind; ValueError listing the kinds if unknown."""
    try:
        return TOPIC_BY_KIND[kind]
    except KeyError:
        raise ValueError(f"unknown topic kind {kind!r} (allowed: {', '.join(TOPIC_BY_KIND)})") from None


def state(rig: str, arm: str) -> str:
    return TOPIC_BY_KIND["state"].key(rig, arm)


def chunk(rig: str, arm: str) -> str:
    return TOPIC_BY_KIND["chunk"].key(rig, arm)


def camera(rig: str, name: str) -> str:
    return TOPIC_BY_KIND["camera"].key(rig, name)


def cmd(rig: str) -> str:
    return TOPIC_BY_KIND["cmd"].key(rig)


def episode(rig: str) -> str:
    return TOPIC_BY_KIND["episode"].key(rig)


def clock(rig: str) -> str:
    return TOPIC_BY_KIND["clock"].key(rig)


def world(rig: str) -> str:
    return TOPIC_BY_KIND["world"].key(rig)


def status(rig: str, service: str) -> str:
    return TOPIC_BY_KIND["status"].key(rig, service)


def alive(rig: str, service: str) -> str:
    return TOPIC_BY_KIND["alive"].key(rig, service)


def rig_all(rig: str) -> str:
    """Everything of one rig: `biact/<rig>/**`."""
    return f"{ROOT}/{check_name(rig, 'rig')}/**"


def any_of(kind: str, rig: str) -> str:
    """Wildcard over the name of a named topic, e.g. any_of("state", "r1") == "biact/r1/arm/*/state"."""
    spec = topic(kind)
    if "<name>" not in spec.pattern:
        raise ValueError(f"topic {kind!r} has no name to wildcard")
    return spec.pattern.replace("<rig>", check_name(rig, "rig")).replace("<name>", WILD)


@dataclass(frozen=True, slots=True)
class KeyInfo:
    rig: str
    kind: str
    name: str | None  # arm, camera or service; None for rig-level keys (cmd, episode, clock, world)


# Parse table: the key's chunks after biact/<rig>/, with None where the name goes.
_SHAPES: tuple[tuple[tuple[str | None, ...], str], ...] = tuple(
    (tuple(None if c == "<name>" else c for c in t.pattern.split("/")[2:]), t.kind) for t in TOPICS
)


def parse(key: str) -> KeyInfo:
    """A concrete biact key -> KeyInfo(rig, kind, name); ValueError for anything else (wildcards included)."""
    if type(key) is not str:
        raise ValueError(f"key must be a str, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT or not is_name(parts[1]):
        raise ValueError(f"not a biact key: {key!r}")
    rest = parts[2:]
    for shape, kind in _SHAPES:
        if len(shape) != len(rest):
            continue
        name = None
        for want, got in zip(shape, rest, strict=True):
            if want is None:
                if not is_name(got):
                    break
                name = got
            elif want != got:
                break
        else:
            return KeyInfo(parts[1], kind, name)
    raise ValueError(f"not a biact key: {key!r}")


# The message field that must equal a named key's <name>, per kind.
_NAME_FIELD: dict[str, str] = {"state": "arm", "chunk": "arm", "camera": "camera", "status": "service"}


@dataclass(frozen=True, slots=True)
class Expected:
    """What a message on one concrete key must carry (see `misplaced`)."""

    key: str
    kind: str
    schema: str | None  # None: nothing is published on this key (liveliness tokens)
    rig: str
    name_field: str | None  # "arm", "camera" or "service"; None for rig-level keys
    name: str | None


_EXPECTED: dict[str, Expected] = {}
_EXPECTED_MAX = 4096  # distinct keys a wildcard subscriber may see; beyond that the cache starts over


def expected(key: str) -> Expected:
    """The Expected of a concrete biact key (cached); ValueError for anything that is not one."""
    exp = _EXPECTED.get(key)
    if exp is None:
        info = parse(key)
        spec = TOPIC_BY_KIND[info.kind]
        field = _NAME_FIELD.get(info.kind)
        exp = Expected(key, info.kind, f"biact.{spec.message}" if spec.message else None, info.rig, field,
                       info.name if field else None)
        if len(_EXPECTED) >= _EXPECTED_MAX:
            _EXPECTED.clear()
        _EXPECTED[key] = exp
    return exp


def misplaced(key: str, msg: object, exp: Expected | None = None) -> str | None:
    """None when msg belongs on key, else why not: "not_a_biact_key", "wrong_schema", "wrong_rig",
    "wrong_arm", "wrong_camera" or "wrong_service". `exp` (expected(key), computed once) skips the lookup."""
    if exp is None:
        try:
            exp = expected(key)
        except ValueError:
            return "not_a_biact_key"
    if getattr(msg, "SCHEMA", None) != exp.schema or exp.schema is None:
        return "wrong_schema"
    if getattr(msg, "rig", None) != exp.rig:
        return "wrong_rig"
    if exp.name_field is not None and getattr(msg, exp.name_field, None) != exp.name:
        return f"wrong_{exp.name_field}"
    return None
