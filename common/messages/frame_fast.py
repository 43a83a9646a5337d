"""CameraFrame bytes -> CameraFrame whose `data` is a read-only view of the received bytes: no copy of the
image, and no map-level decode for the fields that do not change from frame to frame.

Why: a recorder at camera rates decodes every frame to validate it, and the generic path copies the JPEG out
of the message (msgpack's bin -> bytes) and runs ten field rules, for a message whose only changing parts are
seq, t_ns and the image. A camera's frames share one layout (encode_generic packs the fields in declaration
order with msgpack's minimal ints):

    8a | a6 schema b1 biact.CameraFrame | a1 v 01 | a3 seq <uint> | a4 t_ns <int>
       | a3 rig <str> a6 camera <str> a8 encoding <str> a5 width <int> a6 height <int>   ("the tail")
       | a4 data <bin8/16/32 reaching exactly the end>

A tail is learned once, when the generic decoder has accepted a whole frame with it (and the tail is exactly
those five fields, in that order); a later frame with the same tail needs only its seq and t_ns checked (the
same rules as the generic path). So this accepts exactly what decode() accepts for such frames, and returns
None for anything else (another layout, an unknown tail, a value out of range): the caller then decodes it
the generic way, which accepts it or names the bad field. raw_rgb8 frames are never learned (their data length
is checked against the size, which the generic path does).
"""

from __future__ import annotations

import msgpack

from common.messages.codec import INT64_MAX, MAX_MESSAGE_BYTES, decode_generic
from common.messages.types import CameraFrame

_PREFIX = b"\x8a" + b"".join(
    msgpack.packb(x) for x in ("schema", CameraFrame.SCHEMA, "v", CameraFrame.VERSION, "seq")
)
_T_NS_KEY = b"\xa4t_ns"
_DATA_KEY = b"\xa4data"
_TAIL_KEYS = ["rig", "camera", "encoding", "width", "height"]
_UINT_WIDTH = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}
_BIN_WIDTH = {0xC4: 1, 0xC5: 2, 0xC6: 4}
_MAX_TAILS = 256  # a rig has a few cameras; hostile variety only costs relearning

# tail bytes -> (rig, camera, encoding, width, height), each checked by the generic decoder
_tails: dict[bytes, tuple[str, str, str, int, int]] = {}


def _uint(data: bytes, pos: int) -> tuple[int, int] | None:
    """(value, next position) of a msgpack non-negative int at pos; None for any other marker."""
    m = data[pos]
    if m < 0x80:
        return m, pos + 1
    width = _UINT_WIDTH.get(m)
    if width is None:
        return None
    end = pos + 1 + width
    return int.from_bytes(data[pos + 1 : end], "big"), end


def _split(data: bytes) -> tuple[int, int, int, int, int] | None:
    """(seq, t_ns, tail start, tail end, data start) of a frame in the layout above, else None."""
    if not data.startswith(_PREFIX):
        return None
    try:
        seq = _uint(data, len(_PREFIX))
        if seq is None:
            return None
        seq_value, pos = seq
        if data[pos : pos + 5] != _T_NS_KEY:
            return None
        t = _uint(data, pos + 5)  # a negative t_ns takes the generic path
        if t is None:
            return None
        t_ns, tail = t
        mark = data.find(_DATA_KEY, tail)
        if mark < 0:
            return None
        width = _BIN_WIDTH.get(data[mark + 5])
        if width is None:
            return None
        start = mark + 6 + width
        if int.from_bytes(data[mark + 6 : start], "big") != len(data) - start:
            return None
    except IndexError:
        return None
    return seq_value, t_ns, tail, mark, start


def learn(data: bytes, frame: CameraFrame) -> None:
    """Remember the tail of a frame the generic decoder accepted (`frame` is what it returned for `data`), if
    the frame is in the layout above and its tail is exactly the five fields in encoder order."""
    if frame.encoding == "raw_rgb8" or type(data) is not bytes:
        return
    parts = _split(data)
    if parts is None:
        return
    tail = data[parts[2] : parts[3]]
    if tail in _tails:
        return
    unpacker = msgpack.Unpacker(raw=False, strict_map_key=True)
    unpacker.feed(tail)
    try:
        items = list(unpacker)
    except Exception:  # noqa: BLE001 - any oddity: not a tail we take the fast path for
        return
    if unpacker.tell() != len(tail) or len(items) != 10 or items[0::2] != _TAIL_KEYS:
        return
    if len(_tails) >= _MAX_TAILS:
        _tails.clear()
    _tails[tail] = (frame.rig, frame.camera, frame.encoding, frame.width, frame.height)


def fast_frame(data: bytes) -> CameraFrame | None:
    """The frame, its `data` a read-only memoryview into `data`, when it has a learned layout; else None (the
    caller decodes it the generic way, and then calls learn())."""
    if type(data) is not bytes or len(data) > MAX_MESSAGE_BYTES:
        return None
    parts = _split(data)
    if parts is None:
        return None
    seq, t_ns, tail, mark, start = parts
    known = _tails.get(data[tail:mark])
    if known is None or t_ns > INT64_MAX:  # an 8-byte uint is never above UINT64_MAX: seq needs no check
        return None
    rig, camera, encoding, width, height = known
    return CameraFrame(seq=seq, t_ns=t_ns, rig=rig, camera=camera, encoding=encoding, width=width,
                       height=height, data=memoryview(data)[start:])


def decode_frame_view(data: bytes) -> CameraFrame:
    """decode(data, CameraFrame) with `data` a read-only view (no copy): raises MessageError, and only
    MessageError, for anything decode refuses; accepts exactly what it accepts."""
    frame = fast_frame(data)
    if frame is None:
        frame = decode_generic(data, CameraFrame)
        learn(data, frame)
        frame.data = memoryview(frame.data)
    return frame


__all__ = ["decode_frame_view", "fast_frame", "learn"]
