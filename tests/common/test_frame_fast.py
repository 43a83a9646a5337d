"""The camera-frame fast path (common/messages/frame_fast.py) accepts exactly what decode() accepts and reads
the same frame, with the image a read-only view of the received bytes."""

from __future__ import annotations

import msgpack
import pytest

from common.messages import CameraFrame, MessageError, decode, encode
from common.messages import frame_fast as ff


def _frame(**kw) -> CameraFrame:
    base = dict(seq=300, t_ns=1_700_000_000_123_456_789, rig="lab", camera="wrist", encoding="jpeg",
                width=640, height=360, data=bytes(range(256)) * 4)
    return CameraFrame(**{**base, **kw})


def _outcome(data: bytes):
    try:
        f = decode(data)
    except MessageError:
        return "invalid"
    return f if type(f) is CameraFrame else "other"


def _fields(f: CameraFrame) -> tuple:
    return (f.seq, f.t_ns, f.rig, f.camera, f.encoding, f.width, f.height, bytes(f.data))


def test_first_frame_is_learned_and_the_next_takes_the_fast_path() -> None:
    data = encode(_frame())
    assert ff.fast_frame(encode(_frame(camera="never_seen"))) is None
    got = ff.decode_frame_view(data)  # generic, then learned
    assert _fields(got) == _fields(_frame())
    nxt = encode(_frame(seq=2**64 - 1, t_ns=5, data=b"\xff\xd8" + b"x" * 70_000))  # bin32, 8-byte seq
    fast = ff.fast_frame(nxt)
    assert fast is not None and _fields(fast) == _fields(decode(nxt))
    assert isinstance(fast.data, memoryview) and fast.data.readonly and fast.data.obj is nxt


@pytest.mark.parametrize("size", [0, 10, 300, 70_000])
def test_agrees_with_decode_on_every_single_byte_change(size: int) -> None:
    frame = _frame(seq=200, t_ns=70_000, data=bytes(size) if size < 1000 else b"j" * size)
    data = encode(frame)
    ff.decode_frame_view(data)  # learn this tail
    assert ff.fast_frame(data) is not None
    head = len(data) - size  # every header byte, and the first bytes of the image
    variants = [data + b"\x00", data[:-1] if size else data + b"\x00\x00"]
    for i in range(min(len(data), head + 8)):
        variants.append(data[:i] + bytes([data[i] ^ 0x01]) + data[i + 1 :])
        variants.append(data[:i] + bytes([0xFF - data[i]]) + data[i + 1 :])
        variants.append(data[:i] + data[i + 1 :])
        variants.append(data[:i])
    for v in variants:
        want = _outcome(v)
        fast = ff.fast_frame(v)
        if fast is not None:  # the fast path may only ever accept a valid frame, and read it the same
            assert want not in ("invalid", "other"), v[:80]
            assert _fields(fast) == _fields(want), v[:80]
        try:
            got = ff.decode_frame_view(v)
        except MessageError:
            got = "invalid"
        if want == "other":  # another valid message: decode_frame_view expects a CameraFrame
            assert got == "invalid"
        elif want == "invalid" or got == "invalid":
            assert got == want, v[:80]
        else:
            assert _fields(got) == _fields(want)


def test_other_layouts_and_values_take_the_generic_path() -> None:
    ff.decode_frame_view(encode(_frame()))
    negative = encode(_frame(t_ns=-5))
    assert ff.fast_frame(negative) is None and ff.decode_frame_view(negative).t_ns == -5
    extra = msgpack.packb({"schema": CameraFrame.SCHEMA, "v": 1, "seq": 1, "t_ns": 2, "rig": "lab",
                           "camera": "wrist", "encoding": "jpeg", "width": 640, "height": 360, "data": b"x",
                           "later": 1}, use_bin_type=True)  # an extra field (how v1 grows)
    assert ff.fast_frame(extra) is None and bytes(ff.decode_frame_view(extra).data) == b"x"
    raw = encode(_frame(encoding="raw_rgb8", width=2, height=1, data=b"\x00" * 6))
    ff.decode_frame_view(raw)
    assert ff.fast_frame(raw) is None  # raw frames need their length checked against the size: never fast
    wrong_len = encode(_frame(encoding="raw_rgb8", width=2, height=1, data=b"\x00" * 6))[:-1]
    with pytest.raises(MessageError):
        ff.decode_frame_view(wrong_len)
