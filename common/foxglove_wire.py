"""Foxglove-readable protobuf encodings, shared by the recorder, `biact viz` and the episode readers.

* `foxglove.CompressedImage`: how an episode stores each camera frame (once: common/recorded.py) and how viz
  serves it. A JPEG is already compressed; JSON would base64 it (+33 %) and spend CPU on it. The protobuf
  form is the JPEG plus about 40 bytes of framing, so the image bytes are copied once and never transformed.
* `biact.JointSample`: one 1 kHz sample of a leader/follower pair with every joint a named field, so a Plot
  panel path reads `.follower.tau.j1`. All values are doubles at fixed offsets, so a block's samples are
  written by one numpy assignment into a template (JSON text cost many times that per sample).

Built by hand (a few varints), so no protobuf package is needed: the schemas are FileDescriptorSets, which
are themselves protobuf messages (descriptor.proto). `parse_fields` is the matching minimal wire reader.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Sequence

import numpy as np

# ---------------------------------------------------------------------------------------------- wire bits


_SMALL = tuple(bytes((i,)) for i in range(128))


def varint(n: int) -> bytes:
    """Base-128 varint of a non-negative int (per-sample hot path: kept to a short loop)."""
    if n < 128:
        return _SMALL[n]
    out = []
    while n >= 128:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def field_bytes(number: int, payload: bytes) -> bytes:
    """A length-delimited field (wire type 2)."""
    return varint(number << 3 | 2) + varint(len(payload)) + payload


def field_varint(number: int, value: int) -> bytes:
    return varint(number << 3) + varint(value)


def parse_fields(buf: bytes | memoryview) -> list[tuple[int, int, int | bytes]]:
    """(field number, wire type, value) of every field of one protobuf message, in order: varints as int,
    fixed64/fixed32 and length-delimited fields as bytes. ValueError on a malformed buffer."""
    view = memoryview(buf)
    out: list[tuple[int, int, int | bytes]] = []
    pos, end = 0, len(view)

    def read_varint() -> int:
        nonlocal pos
        shift = result = 0
        while True:
            if pos >= end or shift > 63:
                raise ValueError("truncated or overlong varint")
            b = view[pos]
            pos += 1
            result |= (b & 0x7F) << shift
            if not b & 0x80:
                return result
            shift += 7

    while pos < end:
        key = read_varint()
        number, wire = key >> 3, key & 7
        if wire == 0:
            out.append((number, wire, read_varint()))
            continue
        size = {1: 8, 5: 4}.get(wire)
        if size is None:
            if wire != 2:
                raise ValueError(f"unsupported wire type {wire} for field {number}")
            size = read_varint()
        if pos + size > end:
            raise ValueError(f"field {number} runs past the end of the message")
        out.append((number, wire, bytes(view[pos : pos + size])))
        pos += size
    return out


# ---------------------------------------------------------------------------------------------- descriptors

_LABEL_OPTIONAL = 1
TYPE_DOUBLE, TYPE_INT64, TYPE_UINT64, TYPE_INT32 = 1, 3, 4, 5
TYPE_STRING, TYPE_MESSAGE, TYPE_BYTES = 9, 11, 12


def _field_desc(name: str, number: int, ftype: int, type_name: str = "") -> bytes:
    """FieldDescriptorProto: name=1, number=3, label=4, type=5, type_name=6."""
    body = (
        field_bytes(1, name.encode())
        + field_varint(3, number)
        + field_varint(4, _LABEL_OPTIONAL)
        + field_varint(5, ftype)
    )
    if type_name:
        body += field_bytes(6, type_name.encode())
    return body


def _message_desc(name: str, fields: list[bytes]) -> bytes:
    """DescriptorProto: name=1, field=2."""
    return field_bytes(1, name.encode()) + b"".join(field_bytes(2, f) for f in fields)


def _file_desc(name: str, package: str, messages: list[bytes], deps: tuple[str, ...] = ()) -> bytes:
    """FileDescriptorProto: name=1, package=2, dependency=3, message_type=4, syntax=12."""
    body = field_bytes(1, name.encode()) + field_bytes(2, package.encode())
    for d in deps:
        body += field_bytes(3, d.encode())
    for m in messages:
        body += field_bytes(4, m)
    return body + field_bytes(12, b"proto3")


_TIMESTAMP_FILE = _file_desc(
    "google/protobuf/timestamp.proto",
    "google.protobuf",
    [
        _message_desc(
            "Timestamp", [_field_desc("seconds", 1, TYPE_INT64), _field_desc("nanos", 2, TYPE_INT32)]
        )
    ],
)


def _descriptor_set(*files: bytes) -> bytes:
    """FileDescriptorSet: repeated FileDescriptorProto file = 1, dependencies first."""
    return b"".join(field_bytes(1, f) for f in files)


_last_sec: list = [None, b""]  # the seconds field changes once a second: encode it once


def _stamp(t_ns: int) -> bytes:
    """google.protobuf.Timestamp (zero fields omitted, as proto3 does; int64 seconds as two's complement)."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    cached = _last_sec
    if cached[0] != sec:
        cached[1] = (b"\x08" + varint(sec & (2**64 - 1))) if sec else b""
        cached[0] = sec
    return cached[1] + (b"\x10" + varint(nsec) if nsec else b"")


def _stamp_field(t_ns: int) -> bytes:
    """Field 1 = the Timestamp (a Timestamp is at most 22 bytes: its length is one byte)."""
    stamp = _stamp(t_ns)
    return b"\x0a" + _SMALL[len(stamp)] + stamp


def _stamp_ns(buf: bytes) -> int:
    vals = {n: v for n, _, v in parse_fields(buf)}
    sec, nsec = vals.get(1, 0), vals.get(2, 0)
    if sec >= 1 << 63:  # negative int64 seconds travel as 2**64 - |s|
        sec -= 1 << 64
    return int(sec) * 1_000_000_000 + int(nsec)


# ---------------------------------------------------------------------------------------------- images

COMPRESSED_IMAGE_SCHEMA = (
    "foxglove.CompressedImage",
    "protobuf",
    _descriptor_set(
        _TIMESTAMP_FILE,
        _file_desc(
            "foxglove/CompressedImage.proto",
            "foxglove",
            [
                _message_desc(
                    "CompressedImage",
                    [
                        _field_desc("timestamp", 1, TYPE_MESSAGE, ".google.protobuf.Timestamp"),
                        _field_desc("frame_id", 4, TYPE_STRING),
                        _field_desc("data", 2, TYPE_BYTES),
                        _field_desc("format", 3, TYPE_STRING),
                    ],
                )
            ],
            deps=("google/protobuf/timestamp.proto",),
        ),
    ),
)


@functools.lru_cache(maxsize=512)
def _image_fields(frame_id: str, fmt: str) -> tuple[bytes, bytes]:
    return field_bytes(4, frame_id.encode()), field_bytes(3, fmt.encode())


def compressed_image_parts(
    t_ns: int, frame_id: str, data: bytes | memoryview, fmt: str
) -> tuple[bytes, bytes | memoryview, bytes]:
    """foxglove.CompressedImage as (framing before the image, the image itself, framing after it): a writer
    that takes parts (the recorder's) copies the image once, straight into its chunk."""
    frame_field, format_field = _image_fields(frame_id, fmt)
    return b"".join((_stamp_field(t_ns), frame_field, b"\x12", varint(len(data)))), data, format_field


def compressed_image(t_ns: int, frame_id: str, data: bytes | memoryview, fmt: str) -> bytes:
    """Protobuf bytes of foxglove.CompressedImage. `data` is copied once, into the result."""
    return b"".join(compressed_image_parts(t_ns, frame_id, data, fmt))


def parse_compressed_image(buf: bytes | memoryview) -> dict[str, object]:
    """timestamp_ns, data, format and frame_id of a foxglove.CompressedImage. ValueError if malformed."""
    out: dict[str, object] = {"timestamp_ns": 0, "data": b"", "format": "", "frame_id": ""}
    for number, wire, value in parse_fields(buf):
        if wire != 2:
            continue  # no scalar fields in this schema; a future one is skipped, as protobuf readers do
        assert isinstance(value, bytes)
        if number == 1:
            out["timestamp_ns"] = _stamp_ns(value)
        elif number == 2:
            out["data"] = value
        elif number == 3:
            out["format"] = value.decode()
        elif number == 4:
            out["frame_id"] = value.decode()
    return out


# ---------------------------------------------------------------------------------------------- joints

JOINT_SAMPLE_SCHEMA_NAME = "biact.JointSample"
# Field number of each signal in a JointSide: fixed by name, so a view that carries fewer signals (the
# recorder's default: pos, vel, tau) reads with the same paths and numbers as one that carries all five.
SIGNAL_FIELDS = {"pos": 1, "vel": 2, "tau": 3, "i_cmd": 4, "i_meas": 5}
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def field_names(names: Sequence[str]) -> list[str]:
    """Protobuf field names for joint names: anything that is not [A-Za-z0-9_] becomes '_', a leading
    digit gets a '_', and duplicates get a numeric suffix (the plot path then reads that name)."""
    out: list[str] = []
    for name in names:
        f = re.sub(r"[^A-Za-z0-9_]", "_", name) or "_"
        if not _IDENT.fullmatch(f):
            f = "_" + f
        base, k = f, 2
        while f in out:
            f, k = f"{base}_{k}", k + 1
        out.append(f)
    return out


class JointSampleEncoder:
    """biact.JointSample messages for one arm's joint list.

        JointSample { Timestamp timestamp = 1; uint64 tick = 2; string mode = 3;
                      JointSide leader = 4; JointSide follower = 5; }
        JointSide   { JointValues pos = 1; vel = 2; tau = 3; i_cmd = 4; i_meas = 5; }   (those asked for)
        JointValues { double <joint> = 1..J; }                 (16.. when J > 15, so every tag is 2 bytes)

    Every double sits at a fixed offset of a per-arm template: `encode()` copies the template once per sample
    and writes all 2*S*J values with one strided numpy assignment."""

    def __init__(self, joints: Sequence[str], signals: Sequence[str]) -> None:
        self.joints, self.signals = list(joints), tuple(signals)
        self.fields = field_names(self.joints)
        j, s = len(self.joints), len(self.signals)
        unknown = [x for x in self.signals if x not in SIGNAL_FIELDS]
        if unknown or not self.signals or len(set(self.signals)) != s:
            allowed = ", ".join(SIGNAL_FIELDS)
            raise ValueError(f"signals {list(self.signals)}: a non-empty subset of {allowed}")
        self._sig_numbers = [SIGNAL_FIELDS[x] for x in self.signals]
        first = 1 if j <= 15 else 16  # tags of one width, so doubles sit at one stride
        if first + j - 1 > 2047:
            raise ValueError(f"{j} joints: at most 2032 fit in two-byte tags")
        self._numbers = list(range(first, first + j))
        tags = [varint(n << 3 | 1) for n in self._numbers]  # wire type 1: fixed64
        values_len = sum(len(t) + 8 for t in tags)
        values = b"".join(t + b"\0" * 8 for t in tags)
        sig_block = [varint(n << 3 | 2) + varint(values_len) for n in self._sig_numbers]
        side_payload = b"".join(h + values for h in sig_block)
        side_head = [varint(n << 3 | 2) + varint(len(side_payload)) for n in (4, 5)]
        self._template = side_head[0] + side_payload + side_head[1] + side_payload
        self._len = len(self._template)
        self._offset = len(side_head[0]) + len(sig_block[0]) + len(tags[0])
        self._strides = (
            self._len,
            len(side_head[0]) + len(side_payload),  # both heads have the same width: same payload length
            len(sig_block[0]) + values_len,
            len(tags[0]) + 8,
        )
        self.schema = (JOINT_SAMPLE_SCHEMA_NAME, "protobuf", self._descriptor())
        # One sample's scratch message and a strided float64 view of its values, made once: a sample is then
        # a few row assignments and one copy out (the tags in between never change).
        self._scratch = bytearray(self._template)
        self._scratch_view = np.ndarray(
            (2, s, j), dtype="<f8", buffer=self._scratch, offset=self._offset, strides=self._strides[1:]
        )
        self._modes: dict[str, bytes] = {}

    def _descriptor(self) -> bytes:
        numbered = zip(self.fields, self._numbers, strict=True)
        values = _message_desc("JointValues", [_field_desc(f, n, TYPE_DOUBLE) for f, n in numbered])
        side = _message_desc(
            "JointSide",
            [_field_desc(x, SIGNAL_FIELDS[x], TYPE_MESSAGE, ".biact.JointValues") for x in self.signals],
        )
        sample = _message_desc(
            "JointSample",
            [
                _field_desc("timestamp", 1, TYPE_MESSAGE, ".google.protobuf.Timestamp"),
                _field_desc("tick", 2, TYPE_UINT64),
                _field_desc("mode", 3, TYPE_STRING),
                _field_desc("leader", 4, TYPE_MESSAGE, ".biact.JointSide"),
                _field_desc("follower", 5, TYPE_MESSAGE, ".biact.JointSide"),
            ],
        )
        file = _file_desc("biact/JointSample.proto", "biact", [values, side, sample],
                          deps=("google/protobuf/timestamp.proto",))
        return _descriptor_set(_TIMESTAMP_FILE, file)

    def encode(
        self, t_ns: Sequence[int], ticks: Sequence[int], mode: str, values: np.ndarray
    ) -> list[bytes]:
        """One message per sample. values: float64 [k, 2, S, J] (sides leader, follower; signals in order)."""
        k = len(t_ns)
        if values.shape != (k, 2, len(self.signals), len(self.joints)):
            raise ValueError(
                f"values shape {values.shape}, expected {(k, 2, len(self.signals), len(self.joints))}"
            )
        buf = bytearray(self._template * k)
        view = np.ndarray(
            values.shape, dtype="<f8", buffer=buf, offset=self._offset, strides=self._strides
        )
        view[...] = values
        mode_field = self._mode_field(mode)
        raw = bytes(buf)
        n = self._len
        return [
            b"".join((_stamp_field(t), b"\x10", varint(tick), mode_field, raw[i * n : (i + 1) * n]))
            for i, (t, tick) in enumerate(zip(t_ns, ticks, strict=True))
        ]

    def encode_row(self, t_ns: int, tick: int, mode: str, arrays: Sequence[np.ndarray], row: int) -> bytes:
        """One sample: row `row` of each [n, J] array, the leader's signals then the follower's, in order."""
        view, s = self._scratch_view, len(self.signals)
        for i, a in enumerate(arrays):
            view[i // s, i % s] = a[row]
        return b"".join((_stamp_field(t_ns), b"\x10", varint(tick), self._mode_field(mode), self._scratch))

    def encode_values(self, t_ns: int, tick: int, mode: str, values: np.ndarray) -> bytes:
        """One sample from one float64 [2, S, J] array (leader, follower; signals in order)."""
        self._scratch_view[...] = values
        return b"".join((_stamp_field(t_ns), b"\x10", varint(tick), self._mode_field(mode), self._scratch))

    def _mode_field(self, mode: str) -> bytes:
        f = self._modes.get(mode)
        if f is None:
            f = self._modes[mode] = field_bytes(3, mode.encode())
        return f

    def parse(self, buf: bytes) -> dict[str, object]:
        """The sample back as {timestamp_ns, tick, mode, leader: {signal: {joint field: value}}, follower}."""
        by_number = dict(zip(self._numbers, self.fields, strict=True))
        by_signal = {n: name for name, n in SIGNAL_FIELDS.items()}
        out: dict[str, object] = {"timestamp_ns": 0, "tick": 0, "mode": ""}
        for number, _, value in parse_fields(buf):
            if number == 1:
                out["timestamp_ns"] = _stamp_ns(value)  # type: ignore[arg-type]
            elif number == 2:
                out["tick"] = value
            elif number == 3:
                out["mode"] = value.decode()  # type: ignore[union-attr]
            elif number in (4, 5):
                side: dict[str, dict[str, float]] = {}
                for sn, _, sv in parse_fields(value):  # type: ignore[arg-type]
                    side[by_signal[sn]] = {
                        by_number[jn]: float(np.frombuffer(jv, "<f8")[0])  # type: ignore[arg-type]
                        for jn, _, jv in parse_fields(sv)  # type: ignore[arg-type]
                    }
                out["leader" if number == 4 else "follower"] = side
        return out


__all__ = [
    "COMPRESSED_IMAGE_SCHEMA",
    "JOINT_SAMPLE_SCHEMA_NAME",
    "SIGNAL_FIELDS",
    "JointSampleEncoder",
    "compressed_image",
    "compressed_image_parts",
    "field_bytes",
    "field_names",
    "field_varint",
    "parse_compressed_image",
    "parse_fields",
    "varint",
]
