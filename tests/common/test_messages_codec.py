"""common.messages: round trips (hypothesis), zero-copy arrays, strictness, and garbage never raising
anything but MessageError."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from dataclasses import dataclass
from typing import Annotated, ClassVar

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common import messages as m
from common.errors import MessageError
from common.messages import codec, state_fast

NAMES = st.from_regex(r"[a-z][a-z0-9_]{0,31}", fullmatch=True)
TEXT = st.text(max_size=40)
U64 = st.integers(0, 2**64 - 1)
I64 = st.integers(-(2**63), 2**63 - 1)
FINITE = st.floats(allow_nan=False, allow_infinity=False, width=64)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def joints(draw, max_j: int = 8) -> list[str]:
    return draw(st.lists(NAMES, min_size=1, max_size=max_j, unique=True))


@st.composite
def state_blocks(draw) -> m.JointStateBlock:
    js = draw(joints())
    n = draw(st.integers(1, 12))

    def sig() -> m.ArmSignals:
        return m.ArmSignals(**{
            s: draw(hnp.arrays(np.float64, (n, len(js)), elements=st.floats(width=64))) for s in m.SIGNALS
        })

    return m.JointStateBlock(
        seq=draw(U64), t_ns=draw(I64), rig=draw(NAMES), arm=draw(NAMES), joints=js, first_tick=draw(U64), n=n,
        dt_ns=draw(st.integers(1, 10**9)), mode=draw(st.sampled_from(m.MODES)), faults=draw(st.lists(TEXT)),
        leader=sig(), follower=sig(),
    )


@st.composite
def chunks(draw) -> m.ActionChunk:
    js = draw(joints())
    k = draw(st.integers(1, 20))
    dt = draw(st.sampled_from([np.float32, np.float64]))
    elems = st.floats(-1e6, 1e6, width=32 if dt is np.float32 else 64)
    fields = draw(st.lists(st.sampled_from(m.CHUNK_FIELDS), min_size=1, max_size=3, unique=True))
    return m.ActionChunk(
        seq=draw(U64), t_ns=draw(I64), rig=draw(NAMES), arm=draw(NAMES), joints=js, model=draw(TEXT),
        obs_t_ns=draw(I64), t0_ns=draw(I64), dt_ns=draw(st.integers(1, 10**9)),
        ref=draw(hnp.arrays(dt, (k, 3, len(js)), elements=elems)), fields=fields,
    )


@st.composite
def frames(draw) -> m.CameraFrame:
    enc = draw(st.sampled_from(m.ENCODINGS))
    w, h = draw(st.integers(1, 16)), draw(st.integers(1, 16))
    data = draw(st.binary(min_size=w * h * 3, max_size=w * h * 3)) if enc == "raw_rgb8" else draw(st.binary())
    return m.CameraFrame(seq=draw(U64), t_ns=draw(I64), rig=draw(NAMES), camera=draw(NAMES), encoding=enc,
                         width=w, height=h, data=data)


META_VALUES = st.one_of(TEXT, I64, FINITE)
ALL = st.one_of(
    state_blocks(),
    chunks(),
    frames(),
    st.builds(m.Command, seq=U64, t_ns=I64, rig=NAMES, mode=st.sampled_from(m.MODES),
              arms=st.lists(NAMES, unique=True, max_size=4), reason=TEXT),
    st.builds(m.EpisodeEvent, seq=U64, t_ns=I64, rig=NAMES, event=st.sampled_from(m.EVENTS), episode=TEXT,
              task=TEXT, meta=st.dictionaries(TEXT, META_VALUES, max_size=5)),
    st.builds(m.Clock, seq=U64, t_ns=I64, rig=NAMES, tick=U64),
    st.builds(m.WorldState, seq=U64, t_ns=I64, rig=NAMES, model=TEXT, tick=U64,
              qpos=hnp.arrays(np.float64, st.integers(0, 40), elements=FINITE)),
    st.builds(m.Status, seq=U64, t_ns=I64, service=NAMES, rig=NAMES, state=TEXT,
              counters=st.dictionaries(TEXT, I64, max_size=5),
              stats=st.dictionaries(TEXT, st.one_of(I64, st.floats(width=64)), max_size=5),
              faults=st.lists(TEXT, max_size=3)),
)


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, m.ArmSignals):
        return all(_same(getattr(a, s), getattr(b, s)) for s in m.SIGNALS)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, bytes | memoryview | bytearray):
        return bytes(a) == bytes(b)
    return a == b


@FAST
@given(ALL)
def test_every_message_round_trips(msg):
    data = m.encode(msg)
    out = m.decode(data, type(msg))
    assert type(out) is type(msg)
    for name in msg.__dataclass_fields__:
        assert _same(getattr(msg, name), getattr(out, name)), name


@FAST
@given(state_blocks())
def test_state_block_fast_path_agrees_with_the_generic_path(block):
    # The driver's state blocks take straight-line code; it must accept and produce exactly what the
    # generic field-by-field path does. The fixed layout writes the four envelope ints at full width, so its
    # bytes differ from msgpack's minimal ints, but they must unpack (with any msgpack reader) to the very
    # same map, and every decoder path must read the same message from both encodings.
    fast_bytes = state_fast.encode_bytes(block)
    assert (fast_bytes is None) == bool(block.faults)  # blocks with faults take the generic path
    generic_bytes = msgpack.packb(codec.to_wire(block), use_bin_type=True)
    if fast_bytes is not None:
        assert msgpack.unpackb(fast_bytes) == msgpack.unpackb(generic_bytes)
        assert len(fast_bytes) == len(m.encode(block))
    generic = codec.from_wire(msgpack.unpackb(generic_bytes), m.JointStateBlock)
    from_bytes = state_fast.decode_bytes(fast_bytes) if fast_bytes is not None else None
    assert (from_bytes is None) == bool(block.faults)
    assert state_fast.decode_bytes(generic_bytes) is None  # minimal-width ints: not the fixed layout
    for name in block.__dataclass_fields__:
        assert _same(getattr(generic, name), getattr(block, name)), name
        assert _same(getattr(m.decode(generic_bytes), name), getattr(generic, name)), name
        if from_bytes is not None:
            assert _same(getattr(from_bytes, name), getattr(generic, name)), name


def _block(n: int = 10, j: int = 7) -> m.JointStateBlock:
    rng = np.random.default_rng(0)
    sig = lambda: m.ArmSignals(**{s: rng.standard_normal((n, j)) for s in m.SIGNALS})  # noqa: E731
    return m.JointStateBlock(seq=3, t_ns=10, rig="r1", arm="left", joints=[f"j{i}" for i in range(j)],
                             first_tick=100, n=n, mode="teleop", leader=sig(), follower=sig())


def _chunk(k: int = 5, j: int = 2) -> m.ActionChunk:
    return m.ActionChunk(rig="r1", arm="left", joints=["a", "b"][:j], model="ckpt", obs_t_ns=1, t0_ns=2,
                         ref=np.zeros((k, 3, j)))


def test_decoded_arrays_are_read_only_views_of_the_received_bytes():
    block = m.decode(m.encode(_block()))
    arr = block.leader.pos
    assert not arr.flags.writeable and not arr.flags.owndata  # a view: np.frombuffer, no copy
    root = arr
    while isinstance(root, np.ndarray) and root.base is not None:
        root = root.base
    assert isinstance(root, bytes)  # the bin msgpack handed back, not a numpy-owned copy
    with pytest.raises(ValueError):
        arr[0, 0] = 1.0


def _generic_outcome(data: bytes) -> object:
    """What the map-level (msgpack + field-by-field) decoder makes of data: a message or "invalid"."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
        if type(obj) is not dict or obj.get("schema") != m.JointStateBlock.SCHEMA or obj.get("v") != 1:
            return "invalid"
        return codec.from_wire(obj, m.JointStateBlock)
    except Exception:  # noqa: BLE001 - any failure is "invalid" here
        return "invalid"


@pytest.fixture(params=["c", "python"])
def state_path(request, monkeypatch):
    """Runs a test once on the C state-block path (common/_wirefast.c) and once on the pure-Python one."""
    if request.param == "python":
        monkeypatch.setattr(m, "_encode_state", None)
        monkeypatch.setattr(m, "_decode_state", None)
    elif m._wirefast is None:
        pytest.skip("common._wirefast was not built (no C compiler at install time); the Python path runs")
    return request.param


def test_byte_level_state_decoder_agrees_with_msgpack_on_every_single_byte_change(state_path):
    # The fixed-layout decoder must never accept what msgpack + the field rules would reject, nor read a
    # different message: flip, drop or truncate at every position of a real block and compare.
    block = _block(n=2, j=2)
    block.seq, block.t_ns = 200, -5  # multi-byte ints in the envelope
    data = m.encode(block)
    m.decode(data)  # teaches the decoder this rig/arm/joints
    variants = []
    for i in range(len(data)):
        variants.append(data[:i] + bytes([data[i] ^ 0x01]) + data[i + 1:])
        variants.append(data[:i] + bytes([0xFF - data[i]]) + data[i + 1:])
        variants.append(data[:i] + data[i + 1:])
        variants.append(data[:i])
    variants.append(data + b"\x00")
    for v in variants:
        want = _generic_outcome(v)
        try:
            got = m.decode(v)
        except m.MessageError:
            got = "invalid"
        if want == "invalid" or got == "invalid":
            assert got == want, v
            continue
        for name in block.__dataclass_fields__:
            assert _same(getattr(got, name), getattr(want, name)), (name, v)


def test_state_block_bytes_are_decoded_without_msgpack_and_stay_read_only():
    data = m.encode(_block())
    first = m.decode(data)
    second = m.decode(data)
    assert state_fast.decode_bytes(data) is not None  # the fixed-layout path is the one in use
    for out in (first, second):
        arr = out.follower.i_meas
        assert not arr.flags.writeable and arr.base is data  # a view of the received bytes themselves
    second.joints.append("x")  # each decoded block owns its lists
    assert m.decode(data).joints == first.joints


def test_encode_coerces_float32_state_to_the_wire_dtype():
    b = _block()
    b.leader.pos = b.leader.pos.astype(np.float32)
    assert m.decode(m.encode(b)).leader.pos.dtype == np.dtype("<f8")


def test_unknown_extra_fields_are_ignored():
    wire = msgpack.unpackb(m.encode(_chunk()))
    wire["future_field"] = {"anything": [1, 2, 3]}
    out = m.decode(msgpack.packb(wire), m.ActionChunk)
    assert out.ref.shape == (5, 3, 2) and not hasattr(out, "future_field")


def _mutated(msg: object, mutate) -> bytes:
    wire = msgpack.unpackb(m.encode(msg))
    mutate(wire)
    return msgpack.packb(wire, use_bin_type=True)


def _set(path: str, value: object):
    def f(wire: dict) -> None:
        node = wire
        *head, last = path.split(".")
        for p in head:
            node = node[p]
        node[last] = value

    return f


def _drop(name: str):
    return lambda wire: wire.pop(name)


_NAN_F8 = np.array([np.nan], "<f8").tobytes()
MALFORMED = [
    # (case, message, mutation, field named by the error)
    ("unknown schema", _block(), _set("schema", "biact.Nope"), "schema"),
    ("schema not a str", _block(), _set("schema", 7), "schema"),
    ("future version", _block(), _set("v", 2), "v"),
    ("version as bool", _block(), _set("v", True), "v"),
    ("missing version", _block(), _drop("v"), "v"),
    ("missing seq", _block(), _drop("seq"), "seq"),
    ("missing leader", _block(), _drop("leader"), "leader"),
    ("missing leader.tau", _block(), lambda w: w["leader"].pop("tau"), "leader.tau"),
    ("negative seq", _block(), _set("seq", -1), "seq"),
    ("t_ns as float", _block(), _set("t_ns", 1.5), "t_ns"),
    ("n as bool", _block(), _set("n", True), "n"),
    ("n mismatch", _block(), _set("n", 9), "leader.pos"),
    ("rig with slash", _block(), _set("rig", "r1/x"), "rig"),
    ("rig uppercase", _block(), _set("rig", "Rig"), "rig"),
    ("arm wildcard", _block(), _set("arm", "*"), "arm"),
    ("rig too long", _block(), _set("rig", "a" * 33), "rig"),
    ("joints not a list", _block(), _set("joints", "j0"), "joints"),
    ("joint not a str", _block(), lambda w: w["joints"].__setitem__(0, 5), "joints[0]"),
    ("duplicate joints", _block(), lambda w: w["joints"].__setitem__(1, "j0"), "joints"),
    ("state f4 dtype", _block(), _set("leader.pos.dtype", "<f4"), "leader.pos.dtype"),
    ("big-endian dtype", _block(), _set("leader.pos.dtype", ">f8"), "leader.pos.dtype"),
    ("shape wrong rank", _block(), _set("leader.vel.shape", [70]), "leader.vel.shape"),
    ("shape vs joints", _block(), _set("follower.i_meas.shape", [7, 10]), "follower.i_meas"),
    ("data too short", _block(), _set("leader.pos.data", b"\0" * 8), "leader.pos.data"),
    ("data as str", _block(), _set("leader.pos.data", "abc"), "leader.pos.data"),
    ("huge shape", _block(), _set("leader.pos.shape", [2**40, 2**40]), "leader.pos.shape"),
    ("array not a map", _block(), _set("leader.pos", [1.0, 2.0]), "leader.pos"),
    ("signals not a map", _block(), _set("follower", b"x"), "follower"),
    ("faults not a list", _block(), _set("faults", {"a": 1}), "faults"),
    ("chunk ref nan", _chunk(), _set("ref.data", _NAN_F8 * 30), "ref"),
    ("chunk ref 2-d", _chunk(), _set("ref.shape", [15, 2]), "ref.shape"),
    ("chunk J != joints", _chunk(), _set("ref.shape", [5, 2, 3]), "ref"),
    ("chunk rows != 3", _chunk(), _set("ref.shape", [5, 6, 1]), "ref"),
    ("chunk i8 ref", _chunk(), _set("ref.dtype", "<i8"), "ref.dtype"),
    ("chunk field unknown", _chunk(), _set("fields", ["pos", "acc"]), "fields[1]"),
    ("chunk fields empty", _chunk(), _set("fields", []), "fields"),
    ("chunk dt zero", _chunk(), _set("dt_ns", 0), "dt_ns"),
    ("command mode", m.Command(rig="r1", mode="hold"), _set("mode", "fly"), "mode"),
    ("command arm name", m.Command(rig="r1", mode="hold"), _set("arms", ["ok", "Bad"]), "arms[1]"),
    ("command nan seq", m.Command(rig="r1", mode="hold"), _set("seq", float("nan")), "seq"),
    ("event value", m.EpisodeEvent(rig="r1", event="start", episode="e"), _set("event", "pause"), "event"),
    ("event meta inf", m.EpisodeEvent(rig="r1", event="mark", episode="e"), _set("meta", {"x": float("inf")}),
     "meta.x"),
    ("event meta list", m.EpisodeEvent(rig="r1", event="mark", episode="e"), _set("meta", {"x": [1]}),
     "meta.x"),
    ("frame encoding", m.CameraFrame(rig="r", camera="c", encoding="jpeg", width=2, height=2, data=b"x"),
     _set("encoding", "gif"), "encoding"),
    ("raw frame size",
     m.CameraFrame(rig="r", camera="c", encoding="raw_rgb8", width=2, height=2, data=b"x" * 12),
     _set("data", b"x" * 11), "data"),
    ("frame width 0", m.CameraFrame(rig="r", camera="c", encoding="png", width=2, height=2, data=b""),
     _set("width", 0), "width"),
    ("world qpos 2-d", m.WorldState(rig="r", model="h", tick=1, qpos=np.zeros(3)), _set("qpos.shape", [1, 3]),
     "qpos.shape"),
    ("status counters float", m.Status(service="s", rig="r", state="ok"), _set("counters", {"a": 1.5}),
     "counters.a"),
    ("status service name", m.Status(service="s", rig="r", state="ok"), _set("service", ""), "service"),
    ("clock tick negative", m.Clock(rig="r", tick=1), _set("tick", -5), "tick"),
]


@pytest.mark.parametrize(("case", "msg", "mutate", "field"), MALFORMED, ids=[c[0] for c in MALFORMED])
def test_malformed_messages_raise_message_error_naming_the_field(case, msg, mutate, field):
    data = _mutated(msg, mutate)
    with pytest.raises(MessageError) as info:
        m.decode(data)
    assert info.value.field == field, f"{case}: {info.value}"


RAW_GARBAGE = [
    b"",
    b"\xc1",  # never-used msgpack byte
    b"\x91\x01",  # a list at top level
    b"\xa3abc",  # a str at top level
    msgpack.packb({1: 2}, strict_types=False),  # int keys (strict_map_key)
    msgpack.packb({"schema": "biact.Clock", "v": 1}) + b"\x00",  # trailing bytes
    b"\xcf" + b"\xff" * 8,  # uint64 max alone
    b"\xd3\x80" + b"\0" * 7,  # int64 min alone
    b"\x91" * 5000 + b"\x00",  # nested far deeper than msgpack's stack allows
    b"\xdf\xff\xff\xff\xff",  # map header claiming 4 G entries
    b"\xc6\xff\xff\xff\xff",  # bin header claiming 4 GiB
    msgpack.packb({"schema": "biact.Clock", "v": 1, "seq": 2**64 - 1, "t_ns": 2**63, "rig": "r", "tick": 1}),
    msgpack.packb({"schema": "biact.Clock", "v": 1, "seq": 0, "t_ns": 0, "rig": "r",
                   "tick": msgpack.ExtType(1, b"")}),
    msgpack.packb({"schema": ["biact.Clock"], "v": 1}),
    b"\x82\xa6schema\xabbiact.Clock\xa1v\xc7\x01\xff\x00",  # ext type as version
    msgpack.packb({"schema": "biact.Clock", "v": 1, "seq": 0, "t_ns": 0, "rig": b"\xff\xfe", "tick": 1}),
    b"\x81\xa6schema\xa2\xff\xfe",  # invalid UTF-8 in a str
]


@pytest.mark.parametrize("data", RAW_GARBAGE, ids=range(len(RAW_GARBAGE)))
def test_garbage_bytes_raise_only_message_error(data):
    with pytest.raises(MessageError):
        m.decode(data)


def test_non_bytes_input_and_oversize_raise_message_error():
    for bad in (None, "text", 12, [1, 2]):
        with pytest.raises(MessageError):
            m.decode(bad)  # type: ignore[arg-type]
    big = m.CameraFrame(rig="r", camera="c", encoding="jpeg", width=1, height=1, data=b"\0" * (8 << 20))
    with pytest.raises(MessageError) as info:
        m.encode(big)
    assert "MAX_MESSAGE_BYTES" in str(info.value)
    with pytest.raises(MessageError):
        m.decode(b"\0" * (m.MAX_MESSAGE_BYTES + 1))


def test_expected_type_rejects_other_schemas():
    with pytest.raises(MessageError) as info:
        m.decode(m.encode(m.Clock(rig="r", tick=1)), m.JointStateBlock)
    assert info.value.field == "schema"


def test_encode_validates_before_sending():
    bad_chunk = _chunk()
    bad_chunk.ref = np.full((5, 3, 2), np.inf)
    cases = [
        (bad_chunk, "ref"),
        (m.Command(rig="r1", mode="fly"), "mode"),
        (m.Command(rig="r1/x", mode="hold"), "rig"),
        (m.Command(rig="r1", mode="hold", arms=["Left"]), "arms[0]"),
        (m.EpisodeEvent(rig="r1", event="start", episode="e", meta={"x": float("nan")}), "meta.x"),
        (m.ActionChunk(rig="r", arm="a", joints=["a"], model="", obs_t_ns=0, t0_ns=0,
                       ref=np.zeros((2, 3, 2))), "ref"),
    ]
    b = _block()
    b.follower.tau = np.zeros((10, 6))
    cases.append((b, "follower.tau"))
    for msg, field in cases:
        with pytest.raises(MessageError) as info:
            m.encode(msg)
        assert info.value.field == field
    with pytest.raises(MessageError):
        m.encode({"schema": "biact.Clock"})


def _outcome(data: bytes) -> object:
    """The decoded message or the MessageError; any other exception escapes and fails the test."""
    try:
        return m.decode(data)
    except MessageError as exc:
        return exc


_OUTCOMES = (MessageError, *m.MESSAGE_TYPES)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=600))
def test_fuzz_random_bytes_only_ever_raise_message_error(data):
    assert isinstance(_outcome(data), _OUTCOMES)


VALID = [m.encode(x) for x in (_block(2, 3), _chunk(), m.Command(rig="r1", mode="teleop", arms=["left"]),
                               m.EpisodeEvent(rig="r", event="mark", episode="e", meta={"a": 1, "b": "x"}),
                               m.Status(service="s", rig="r", state="ok", counters={"x": 1},
                                        stats={"y": 0.5}))]


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(VALID), st.data())
def test_fuzz_mutated_valid_messages_only_ever_raise_message_error(valid, data):
    buf = bytearray(valid)
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(buf) - 1))
        buf[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(buf)))
    for candidate in (bytes(buf), bytes(buf[:cut]), valid[:cut]):
        assert isinstance(_outcome(candidate), _OUTCOMES)


def test_fuzz_urandom_blobs():
    for size in (1, 7, 64, 1000, 100_000):
        for _ in range(20):
            assert isinstance(_outcome(os.urandom(size)), MessageError)


def test_every_schema_is_registered_once():
    names = ("JointStateBlock", "ActionChunk", "CameraFrame", "Command", "EpisodeEvent", "Clock",
             "WorldState", "Status")
    assert set(m.SCHEMAS) == {f"biact.{n}" for n in names}
    assert all(cls.VERSION == 1 for cls in m.MESSAGE_TYPES)
    assert m.peek_schema(m.encode(m.Clock(rig="r", tick=1))) == "biact.Clock"
    assert m.peek_schema(b"\xc1") is None


def _reference_messages() -> list[object]:
    def sig(k: int) -> m.ArmSignals:
        return m.ArmSignals(**{s: np.arange(6, dtype="<f8").reshape(2, 3) * (i + 1) + k
                               for i, s in enumerate(m.SIGNALS)})

    return [
        m.JointStateBlock(seq=7, t_ns=-5, rig="rig1", arm="left", joints=["j1", "j2", "j3"], first_tick=1000,
                          n=2, mode="teleop", leader=sig(0), follower=sig(100)),
        m.JointStateBlock(seq=2**64 - 1, t_ns=2**63 - 1, rig="rig1", arm="left", joints=["j1", "j2", "j3"],
                          first_tick=0, n=2, dt_ns=1, mode="hold", faults=["overload"], leader=sig(1),
                          follower=sig(2)),
        m.ActionChunk(seq=1, t_ns=2, rig="rig1", arm="left", joints=["j1", "j2"], model="ckpt", obs_t_ns=3,
                      t0_ns=4, ref=np.arange(12, dtype="<f4").reshape(2, 3, 2), fields=["pos"]),
        m.CameraFrame(seq=1, t_ns=2, rig="rig1", camera="top", encoding="raw_rgb8", width=2, height=1,
                      data=bytes(range(6))),
        m.Command(seq=3, t_ns=4, rig="rig1", mode="autonomous", arms=["left"], reason="operator"),
        m.EpisodeEvent(seq=5, t_ns=6, rig="rig1", event="start", episode="ep_0001", task="pick",
                       meta={"operator": "a", "n": 3, "x": 0.5}),
        m.Clock(seq=7, t_ns=8, rig="rig1", tick=123456),
        m.WorldState(seq=9, t_ns=10, rig="rig1", model="3f2a9c", tick=11, qpos=np.arange(4, dtype="<f8")),
        m.Status(seq=11, t_ns=12, service="arm_driver", rig="rig1", state="running", counters={"invalid": 0},
                 stats={"period_ms": 1.0}, faults=[]),
    ]


# sha256 of each reference message's bytes as the codec wrote them when the fixed state-block layout landed
# (commit 5b270b4); the first block is the fixed layout, the faulted one msgpack's minimal-width ints.
REFERENCE_SHA256 = [
    (971, "7b293ac1f5cdc9628e6688150222fd548ab03b32b852ecd74d6a67afe0458fe6"),
    (962, "25dc9c3e06a715943b83325a7f1a77b88d539488ad19bb1892f221d4432112f5"),
    (203, "a6dcd72becd9a008e45df58b8ac6db8a0dd3044e7d1fd2f90eb5f112ef0e0384"),
    (106, "ba5731e1c713fa40946e0ab4e5ed79c1126e6573822d94fd69bf177b6e325176"),
    (88, "6fcb5e90bad844c24b59cd49c9fef87f9769c0aa6baa34ad60bd7ba6c7be9dda"),
    (119, "3746b483681a5ede311c4d4c380b0024b33b5589bdbfec41f2e4f2af77264830"),
    (53, "e924663c00fa3bba071318c9dfc6b86f615928fb9e63d83b5b90359ca06c068c"),
    (130, "36d9ca54dcbdccf31099b5fba3efe8b4d5e0760d71ce1c176761359cac08caf0"),
    (130, "3ca60cda631864ff48eec5c3743283dc70f2a123149f4a865cca648f58764b8c"),
]


def test_wire_bytes_are_those_of_v1_on_both_state_paths(state_path):
    # Recordings and other implementations depend on these exact bytes: a change to the codec that moves one
    # fails here, whichever state-block path runs.
    for msg, (size, digest) in zip(_reference_messages(), REFERENCE_SHA256, strict=True):
        data = m.encode(msg)
        assert (len(data), hashlib.sha256(data).hexdigest()) == (size, digest), type(msg).__name__
        out = m.decode(data)
        for name in msg.__dataclass_fields__:
            assert _same(getattr(out, name), getattr(msg, name)), (type(msg).__name__, name)


def test_each_message_is_declared_once_and_its_wire_keys_follow_the_declaration():
    # The codec's spec is derived from the dataclass: the wire map carries exactly the declared fields, in
    # declaration order, after schema and v; nothing else lists them.
    samples = [_block(2, 3), _chunk(), m.Command(rig="r", mode="hold"), m.Clock(rig="r", tick=1),
               m.EpisodeEvent(rig="r", event="mark", episode="e"), m.Status(service="s", rig="r", state="ok"),
               m.WorldState(rig="r", model="h", tick=1, qpos=np.zeros(3)),
               m.CameraFrame(rig="r", camera="c", encoding="png", width=1, height=1, data=b"")]
    assert {type(s) for s in samples} == set(m.MESSAGE_TYPES)
    for msg in samples:
        declared = [f.name for f in dataclasses.fields(msg)]
        assert list(msgpack.unpackb(m.encode(msg))) == ["schema", "v", *declared]
        assert [name for name, _ in codec.spec(type(msg)).fields] == declared
    assert list(msgpack.unpackb(m.encode(_block()))["leader"]) == list(m.SIGNALS)


def test_a_declaration_without_a_rule_per_field_or_envelope_first_is_refused():
    @dataclass(kw_only=True)
    class NoRule:
        SCHEMA: ClassVar[str] = "biact.NoRule"
        VERSION: ClassVar[int] = 1
        seq: Annotated[int, codec.Int()] = 0
        t_ns: Annotated[int, codec.Int()] = 0
        rig: str

    @dataclass(kw_only=True)
    class EnvelopeLast:
        SCHEMA: ClassVar[str] = "biact.EnvelopeLast"
        VERSION: ClassVar[int] = 1
        rig: Annotated[str, codec.Str(name=True)]
        seq: Annotated[int, codec.Int()] = 0
        t_ns: Annotated[int, codec.Int()] = 0

    @dataclass(kw_only=True)
    class SameSchema:
        SCHEMA: ClassVar[str] = "biact.Clock"
        VERSION: ClassVar[int] = 1
        seq: Annotated[int, codec.Int()] = 0
        t_ns: Annotated[int, codec.Int()] = 0

    for cls, words in ((NoRule, "NoRule.rig"), (EnvelopeLast, "envelope"), (SameSchema, "already Clock's")):
        with pytest.raises(TypeError, match=words):
            codec.register(cls)
        assert cls not in m.MESSAGE_TYPES and m.SCHEMAS.get(cls.SCHEMA) is not cls


def test_state_block_with_non_contiguous_arrays_encodes_like_the_generic_path():
    # The byte-level encoder hands array buffers to bytes.join, which refuses non-contiguous ones: those must
    # still encode (via the generic path, which copies) to the same bytes.
    block = _block(n=4, j=3)
    block.leader.vel = np.asfortranarray(block.leader.vel)
    block.follower.tau = np.ascontiguousarray(np.repeat(block.follower.tau, 2, axis=1))[:, ::2]
    assert not block.follower.tau.flags.c_contiguous
    assert state_fast.encode_bytes(block) is None
    data = m.encode(block)
    assert data == msgpack.packb(codec.to_wire(block), use_bin_type=True)  # the generic path's bytes
    out = m.decode(data)
    assert np.array_equal(out.leader.vel, block.leader.vel)
    assert np.array_equal(out.follower.tau, block.follower.tau)


def test_decoded_state_signals_are_lazy_views_that_copy_pickle_and_assign_like_plain_ones():
    import copy
    import pickle

    block = _block()
    data = m.encode(block)
    out = m.decode(data)
    assert isinstance(out.follower, m.ArmSignals)
    restored = pickle.loads(pickle.dumps(out))
    for got in (out, restored, copy.deepcopy(out)):
        for s in m.SIGNALS:
            assert np.array_equal(getattr(got.leader, s), getattr(block.leader, s))
            assert np.array_equal(getattr(got.follower, s), getattr(block.follower, s))
    out.follower.pos = np.zeros((10, 7))  # a consumer may replace a signal like any dataclass field
    assert not out.follower.pos.any() and np.array_equal(out.follower.vel, block.follower.vel)
    with pytest.raises(AttributeError):
        out.follower.nonexistent  # noqa: B018 - a missing name still raises
    assert m.encode(m.decode(data)) == data  # a decoded block re-encodes on the fixed layout, identically


C_ONLY = pytest.mark.skipif(m._wirefast is None, reason="common._wirefast was not built (no C compiler)")


@C_ONLY
@FAST
@given(state_blocks())
def test_c_state_codec_agrees_with_the_python_fixed_layout(block):
    py_bytes = state_fast.encode_bytes(block)  # also registers the layout, as encode() does on first use
    c_bytes = m._wirefast.encode_state(block)
    assert c_bytes == py_bytes  # None for both when the block has faults
    if py_bytes is None:
        return
    c_block, py_block = m._wirefast.decode_state(py_bytes), state_fast.decode_bytes(py_bytes)
    assert type(c_block) is m.JointStateBlock
    for name in block.__dataclass_fields__:
        assert _same(getattr(c_block, name), getattr(py_block, name)), name
        assert _same(getattr(c_block, name), getattr(block, name)), name
    assert m._wirefast.encode_state(c_block) == py_bytes  # lazily viewed signals encode the same


def _odd_blocks() -> list[tuple[str, object]]:
    """Blocks the fixed layout must not take as they are: each goes to the generic path, which converts or
    names the field."""
    cases = []

    def case(name, mutate):
        b = _block(n=3, j=2)
        mutate(b)
        cases.append((name, b))

    case("bool seq", lambda b: setattr(b, "seq", True))
    case("numpy int seq", lambda b: setattr(b, "seq", np.int64(5)))
    case("negative seq", lambda b: setattr(b, "seq", -1))
    case("seq over uint64", lambda b: setattr(b, "seq", 2**64))
    case("t_ns over int64", lambda b: setattr(b, "t_ns", 2**63))
    case("zero dt_ns", lambda b: setattr(b, "dt_ns", 0))
    case("float n", lambda b: setattr(b, "n", 3.0))
    case("numpy str rig", lambda b: setattr(b, "rig", np.str_("r1")))
    case("joints tuple", lambda b: setattr(b, "joints", tuple(b.joints)))
    case("numpy str joint", lambda b: b.joints.__setitem__(0, np.str_(b.joints[0])))
    case("faults", lambda b: setattr(b, "faults", ["overload"]))
    case("float32 signal", lambda b: setattr(b.leader, "pos", b.leader.pos.astype(np.float32)))
    case("big-endian signal", lambda b: setattr(b.follower, "vel", b.follower.vel.astype(">f8")))
    case("fortran signal", lambda b: setattr(b.follower, "tau", np.asfortranarray(np.ones((3, 2)))))
    case("transposed signal", lambda b: setattr(b.leader, "i_cmd", np.ones((2, 3))))
    case("ndarray subclass", lambda b: setattr(b.leader, "i_meas", b.leader.i_meas.view(np.recarray)))
    case("list signal", lambda b: setattr(b.leader, "vel", b.leader.vel.tolist()))
    case("signals not ArmSignals", lambda b: setattr(b, "leader", {"pos": b.leader.pos}))
    return cases


ODD = _odd_blocks()


@C_ONLY
@pytest.mark.parametrize(("case", "block"), ODD, ids=[c[0] for c in ODD])
def test_c_state_encoder_declines_what_the_fixed_layout_cannot_carry(case, block, monkeypatch):
    m.encode(_block(n=3, j=2))  # the layout is known, so a decline is the rules, not a cache miss
    assert m._wirefast.encode_state(block) is None
    try:
        want: object = m.encode(block)  # the C path first, then Python: same bytes or same error
    except MessageError as exc:
        want = str(exc)
    monkeypatch.setattr(m, "_encode_state", None)
    try:
        got: object = m.encode(block)
    except MessageError as exc:
        got = str(exc)
    assert got == want


@C_ONLY
def test_c_state_path_is_the_one_in_use():
    block = _block()
    data = m.encode(block)
    assert m._wirefast.encode_state(block) == data
    assert m._wirefast.decode_state(data) is not None
    assert m._wirefast.decode_state(data[:-1]) is None and m._wirefast.decode_state(bytearray(data)) is None


@pytest.mark.parametrize("expected", [m.JointStateBlock, m.Clock, None])
def test_a_bound_decoder_accepts_and_raises_exactly_what_decode_does(expected, state_path):
    block = _block()
    data = m.encode(block)
    inputs = [data, bytearray(data), memoryview(data), data[:-1], data[:200] + b"\xff" + data[201:],
              m.encode(m.Clock(rig="r", tick=1)), b"", b"\xc1", 12]
    bound = m.decoder(expected)
    for x in inputs:
        outcomes = []
        for fn in (bound, lambda v: m.decode(v, expected)):
            try:
                outcomes.append(fn(x))
            except MessageError as exc:
                outcomes.append(str(exc))
        got, want = outcomes
        if isinstance(want, str) or isinstance(got, str):
            assert got == want, x
        else:
            assert type(got) is type(want)
            for name in want.__dataclass_fields__:
                assert _same(getattr(got, name), getattr(want, name)), name


def test_a_bound_encoder_produces_and_raises_exactly_what_encode_does(state_path):
    bad_clock = m.Clock(rig="r", tick=1)
    bad_clock.tick = -1
    msgs = [_block(), _chunk(), m.Clock(rig="r", tick=1), bad_clock, object(), *(b for _, b in _odd_blocks())]
    bound = m.encoder()
    for msg in msgs:
        outcomes = []
        for fn in (bound, m.encode):
            try:
                outcomes.append(fn(msg))
            except MessageError as exc:
                outcomes.append(str(exc))
        assert outcomes[0] == outcomes[1], msg
