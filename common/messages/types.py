"""The biact message types, v1 (DESIGN.md §4), each declared once, its fields annotated with their wire rules.

A message is a class under `@message(schema, version)` (common/messages/codec.py) that extends `Envelope`:
the decorator makes it a slotted, keyword-only dataclass and registers it with the codec. Every field is
`Annotated[<python type>, <rule>]`; the aliases below name the rules that recur (`Name` is a str that must
match the key-name rule, `Seq` a uint64 ...). To a type checker and to every caller a field is simply its
python type, and the codec reads the rule from the annotation. The field order, the envelope's `seq` and
`t_ns` first, is the order of the keys on the wire. Rules that span fields live in the message's static
`_cross_check(values)`.
"""

import dataclasses
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Self

import numpy as np

from common.errors import MessageError
from common.messages.codec import (
    INT64_MAX,
    SCHEMAS,
    UINT64_MAX,
    Array,
    Bin,
    Int,
    Map,
    Record,
    Str,
    StrList,
    message,
)

MODES = ("idle", "teleop", "autonomous", "unilateral", "hold", "replay", "estop")
EVENTS = ("start", "stop", "discard", "mark")
ENCODINGS = ("jpeg", "png", "raw_rgb8")
CHUNK_FIELDS = ("pos", "vel", "tau")

Seq = Annotated[int, Int(0, UINT64_MAX)]
Nanos = Annotated[int, Int()]  # int64 ns on the deployment clock
Tick = Annotated[int, Int(0, UINT64_MAX)]  # 1 kHz ticks
Period = Annotated[int, Int(1, INT64_MAX)]  # ns, positive
Name = Annotated[str, Str(name=True)]  # a rig, arm, camera, service or mode name: common.names
Text = Annotated[str, Str()]
JointNames = Annotated[list[str], StrList(unique=True, nonempty=True)]
Texts = Annotated[list[str], StrList()]
Signal = Annotated[np.ndarray, Array(("<f8",), 2)]  # float64 [n, J]


@dataclass(slots=True, kw_only=True)
class Envelope:
    """The fields every message starts with (DESIGN.md §4): on the wire `schema` and `v` are the class's
    SCHEMA and VERSION, and `seq` and `t_ns` are set per message."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]
    seq: Seq = 0  # per-publisher sequence number, +1 each message
    t_ns: Nanos = 0  # source time on the deployment clock


@dataclass(slots=True, kw_only=True)
class ArmSignals:
    """One arm's signals over a state block, each float64 [n, J]: pos rad, vel rad/s, tau N·m (the RFOB
    estimate), i_cmd and i_meas A."""

    pos: Signal
    vel: Signal
    tau: Signal
    i_cmd: Signal
    i_meas: Signal

    @classmethod
    def zeros(cls, n: int, joints: int) -> Self:
        """Zero-filled signals, handy as a writable preallocated buffer for a publisher."""
        return cls(**{s: np.zeros((n, joints)) for s in SIGNALS})


SIGNALS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(ArmSignals))


@message("biact.JointStateBlock", version=1)
class JointStateBlock(Envelope):
    """n samples (normally 10) of the 1 kHz loop for one leader/follower pair; t_ns is the time of sample 0.
    Every signal array is float64 [n, len(joints)]. `mode` is the driver's mode name."""

    rig: Name
    arm: Name
    joints: JointNames
    first_tick: Tick
    n: Annotated[int, Int(1, 1_000_000)]
    dt_ns: Period = 1_000_000
    mode: Name
    faults: Texts = field(default_factory=list)
    leader: Annotated[ArmSignals, Record(ArmSignals)]
    follower: Annotated[ArmSignals, Record(ArmSignals)]

    @staticmethod
    def _cross_check(v: dict[str, Any]) -> None:
        n, j = v["n"], len(v["joints"])
        for side in ("leader", "follower"):
            sig = v[side]
            for s in SIGNALS:
                shape = getattr(sig, s).shape
                if shape != (n, j):
                    raise MessageError(f"{side}.{s}",
                                       f"shape {list(shape)}, expected [n={n}, len(joints)={j}]")


@message("biact.ActionChunk", version=1)
class ActionChunk(Envelope):
    """k future LEADER references for one arm: ref [k, 3, J] rows pos, vel, tau; row i is for t0_ns + i*dt_ns.
    `fields` names the rows that carry meaning (["pos"] for position-only variants; the others are zeros)."""

    rig: Name
    arm: Name
    joints: JointNames
    model: Text  # the checkpoint id
    obs_t_ns: Nanos  # the time of the observation this chunk answers
    t0_ns: Nanos  # the time of row 0
    dt_ns: Period = 10_000_000
    ref: Annotated[np.ndarray, Array(("<f4", "<f8"), 3, finite=True)]
    fields: Annotated[list[str], StrList(choices=CHUNK_FIELDS, unique=True, nonempty=True)] = field(
        default_factory=lambda: list(CHUNK_FIELDS))

    @staticmethod
    def _cross_check(v: dict[str, Any]) -> None:
        shape, j = v["ref"].shape, len(v["joints"])
        if shape[0] < 1 or shape[1] != 3 or shape[2] != j:
            raise MessageError("ref", f"shape {list(shape)}, expected [k>=1, 3, len(joints)={j}]")


@message("biact.CameraFrame", version=1)
class CameraFrame(Envelope):
    """One encoded image; t_ns is the capture time. raw_rgb8 data is height*width*3 bytes, row-major."""

    rig: Name
    camera: Name
    encoding: Annotated[str, Str(choices=ENCODINGS)]
    width: Annotated[int, Int(1, 1 << 16)]
    height: Annotated[int, Int(1, 1 << 16)]
    data: Annotated[bytes, Bin()]

    @staticmethod
    def _cross_check(v: dict[str, Any]) -> None:
        if v["encoding"] == "raw_rgb8" and len(v["data"]) != v["width"] * v["height"] * 3:
            raise MessageError("data", f"{len(v['data'])} bytes, raw_rgb8 {v['width']}x{v['height']} needs "
                                       f"{v['width'] * v['height'] * 3}")


@message("biact.Command", version=1)
class Command(Envelope):
    """A mode change for some arms of a rig (`arms` empty means all of them)."""

    rig: Name
    mode: Annotated[str, Str(choices=MODES)]
    arms: Annotated[list[str], StrList(name=True, unique=True)] = field(default_factory=list)
    reason: Text = ""


@message("biact.EpisodeEvent", version=1)
class EpisodeEvent(Envelope):
    """Episode control from the operator: start, stop, discard or mark, with free metadata."""

    rig: Name
    event: Annotated[str, Str(choices=EVENTS)]
    episode: Text
    task: Text = ""
    meta: Annotated[dict[str, str | int | float], Map((str, int, float), finite=True)] = field(
        default_factory=dict)


@message("biact.Clock", version=1)
class Clock(Envelope):
    """The sim time (t_ns) and 1 kHz tick, published by the process that owns the world."""

    rig: Name
    tick: Tick


@message("biact.WorldState", version=1)
class WorldState(Envelope):
    """The whole sim world's qpos at one tick; `model` is the compiled world's hash, so a renderer can refuse
    a mismatched model."""

    rig: Name
    model: Text
    tick: Tick
    qpos: Annotated[np.ndarray, Array(("<f8",), 1)]


@message("biact.Status", version=1)
class Status(Envelope):
    """A service's answer to a status query: state, counters (dropped/invalid ...), stats, faults."""

    service: Name
    rig: Name
    state: Text
    counters: Annotated[dict[str, int], Map((int,))] = field(default_factory=dict)
    stats: Annotated[dict[str, float], Map((int, float))] = field(default_factory=dict)
    faults: Texts = field(default_factory=list)


MESSAGE_TYPES: tuple[type, ...] = tuple(SCHEMAS.values())  # in declaration order
