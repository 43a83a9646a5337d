"""The state-block fast path: fixed wire layouts, their pure-Python codec, and the binding of the C one.

The driver sends 100 state blocks/s per arm, and the recorder and the policy server decode every one. A
block's encoding is fixed bytes apart from its four envelope ints and its ten data bins, given (rig, arm,
mode, n, joints) and empty faults: that is every driver block but a faulted one. The four ints go out at fixed
width (seq and first_tick as msgpack uint64, t_ns and dt_ns as int64). That is still plain msgpack, which any
reader decodes to the same map as msgpack's minimal-width ints, so one such layout has one size and one struct
format:
- encode: one Struct.pack for the header (constants and ints), one b"".join with the ten array buffers (the
  data is copied once, into the message);
- decode: one Struct.unpack_from returns every constant stretch and the four ints at once, skipping the bins;
  the stretches, as one tuple, find the layout in a dict (so equal bytes, or no layout at all), and the bins
  become read-only numpy views of the received bytes when a consumer first reads them.

Why so few steps: a 100 Hz publisher or subscriber wakes from idle with cold caches, and then every Python
step and every C call it makes is slow (`biact bench codec`, its after-idle table). The C path
(common/_wirefast.c) does each direction in one call; the Python functions here are its reference and its
fallback when no compiler was there at install time, and tests/common/test_messages_codec.py checks the two
agree.

Both paths return None for anything they do not carry (a faulted block, a numpy int, a non-contiguous array,
minimal-width ints from another encoder or an older recording, another key order, any invalid value), and the
caller then takes the generic path (codec.py), which converts, or accepts and rejects exactly as the field
rules say.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import msgpack
import numpy as np

from common.errors import MessageError
from common.messages.codec import DTYPES, spec
from common.messages.types import SIGNALS, ArmSignals, JointStateBlock

_F8 = DTYPES["<f8"]
_U64, _I64 = b"\xcf", b"\xd3"  # msgpack uint 64 / int 64 markers
_STATE_DATA_MAX = 1 << 20  # bigger blocks (never the driver's) take the generic path
# Far more layouts than a deployment's rigs x arms x modes x block sizes; past it the indexes start afresh, so
# a stream of ever-new names cannot grow them without bound.
_STATE_MAX_LAYOUTS = 256
_KEY_RULES = dict(spec(JointStateBlock).fields)


def _pk(v: Any) -> bytes:
    return msgpack.packb(v, use_bin_type=True)


def _bin_header(nbytes: int) -> bytes:
    return _pk(bytes(nbytes))[:-nbytes] if nbytes else _pk(b"")


def _key_ok(rig: Any, arm: Any, mode: Any, n: Any, joints: list[Any]) -> bool:
    """Whether a layout key's values are what the field rules accept (checked once per new layout)."""
    try:
        for name, v in (("rig", rig), ("arm", arm), ("mode", mode), ("n", n), ("joints", joints)):
            _KEY_RULES[name].dec(v, name)
    except MessageError:
        return False
    return True


@dataclass(frozen=True, slots=True)
class _StateLayout:
    key: tuple[Any, ...]  # (rig, arm, mode, n, *joints)
    types: tuple[type, ...]  # exact types of (seq, t_ns, first_tick, dt_ns, *key)
    shape: tuple[int, int]
    pack: Callable[..., bytes]  # header Struct.pack(c0, seq, c1, t_ns, c2, first_tick, c3, dt_ns)
    consts: tuple[bytes, ...]  # c0..c3, then the stretch before each of the ten bins
    sides: tuple[tuple[dict[str, int], tuple[int, int]], ...]  # leader, follower: ({signal: offset}, shape)


# encode: key -> layout; decode: message size -> [(struct format, its unpack_from, {stretches: layout})]
# and the same layouts for the C path: key -> (template, offsets); size -> [(template, offsets, key, sides)]
_STATE_ENC: dict[tuple[Any, ...], _StateLayout] = {}
_StateGroup = tuple[str, Callable[[bytes], tuple[Any, ...]], dict[tuple[bytes, ...], _StateLayout]]
_STATE_DEC: dict[int, list[_StateGroup]] = {}
_STATE_ENC_C: dict[tuple[Any, ...], tuple[bytes, bytes]] = {}
_STATE_DEC_C: dict[int, list[tuple[Any, ...]]] = {}


def layout(key: tuple[Any, ...]) -> _StateLayout | None:
    """The layout of (rig, arm, mode, n, *joints), made and registered for both directions and both paths on
    first use; None if the names, n or the size are not what a valid plain block has."""
    lay = _STATE_ENC.get(key)
    if lay is not None:
        return lay
    rig, arm, mode, n, *joints = key
    if not _key_ok(rig, arm, mode, n, joints):
        return None
    j = len(joints)
    nbytes = n * j * 8
    if 10 * nbytes > _STATE_DATA_MAX:
        return None
    c = (_pk("schema") + _pk(JointStateBlock.SCHEMA) + _pk("v") + _pk(JointStateBlock.VERSION) + _pk("seq"),
         _pk("t_ns"), _pk("rig") + _pk(rig) + _pk("arm") + _pk(arm) + _pk("joints") + _pk(joints)
         + _pk("first_tick"), _pk("n") + _pk(n) + _pk("dt_ns"))
    consts = [b"\x8e" + c[0] + _U64, c[1] + _I64, c[2] + _U64, c[3] + _I64]
    arr = b"\x83" + _pk("dtype") + _pk("<f8") + _pk("shape") + _pk([n, j]) + _pk("data") + _bin_header(nbytes)
    stretches = []
    for side in ("leader", "follower"):
        for k, s in enumerate(SIGNALS):
            stretches.append((_pk(side) + b"\x85" if k == 0 else b"") + _pk(s) + arr)
    stretches[0] = _pk("mode") + _pk(mode) + _pk("faults") + _pk([]) + stretches[0]
    consts += stretches
    head = ">{}sQ{}sq{}sQ{}sq".format(*(len(x) for x in consts[:4]))
    # "0s" after each bin keeps constants at the even positions of the unpacked tuple: v[::2] is all of them
    body = "".join(f"{len(s)}s{nbytes}x0s" for s in stretches)[:-2]
    fmt = head + body
    header = struct.Struct(head)
    offsets: tuple[dict[str, int], dict[str, int]] = ({}, {})
    pos = header.size
    for k, s in enumerate(stretches):
        pos += len(s)
        offsets[k // len(SIGNALS)][SIGNALS[k % len(SIGNALS)]] = pos
        pos += nbytes
    key = (rig, arm, mode, n, *joints)  # the validated values themselves (exact str and int)
    lay = _StateLayout(key, (int, int, int, int, *map(type, key)), (n, j), header.pack, tuple(consts),
                       ((offsets[0], (n, j)), (offsets[1], (n, j))))
    if len(_STATE_ENC) >= _STATE_MAX_LAYOUTS:
        for index in (_STATE_ENC, _STATE_DEC, _STATE_ENC_C, _STATE_DEC_C):
            index.clear()
    _STATE_ENC[key] = lay
    _register_c_layout(lay, pos, header.size, nbytes)
    groups = _STATE_DEC.setdefault(pos, [])
    for group_fmt, _unpack, by_consts in groups:
        if group_fmt == fmt:  # same lengths everywhere (say mode teleop and replay): one unpack serves both
            by_consts[lay.consts] = lay
            break
    else:
        groups.append((fmt, struct.Struct(fmt).unpack_from, {lay.consts: lay}))
    return lay


def learn(block: JointStateBlock) -> None:
    """Register the layout of a valid block that came in another encoding: its sender's next blocks, or the
    answers to them, may then take the fixed layout."""
    if not block.faults:
        layout((block.rig, block.arm, block.mode, block.n, *block.joints))


def _register_c_layout(lay: _StateLayout, size: int, header_size: int, nbytes: int) -> None:
    """The same layout as plain bytes and int32 offsets for common._wirefast (see its header comment)."""
    spans: list[tuple[int, int]] = []
    ints: list[int] = []
    pos = 0
    for k, c in enumerate(lay.consts):
        spans.append((pos, len(c)))
        pos += len(c)
        if k < 4:
            ints.append(pos)  # the int's 8 value bytes follow its marker, the last byte of c
            pos += 8
        else:
            pos += nbytes
    assert pos == size and ints[-1] + 8 == header_size
    template = bytearray(size)
    for (start, length), c in zip(spans, lay.consts, strict=True):
        template[start:start + length] = c
    data_offsets = [start + length for start, length in spans[4:]]
    n, j = lay.shape
    enc_blob = struct.pack(f"<{7 + len(data_offsets)}i", size, n, j, *ints, *data_offsets)
    dec_blob = struct.pack(f"<{5 + 2 * len(spans)}i", *ints, len(spans), *(x for span in spans for x in span))
    _STATE_ENC_C[lay.key] = (bytes(template), enc_blob)
    _STATE_DEC_C.setdefault(size, []).append((b"".join(lay.consts), dec_blob, lay.key, *lay.sides))


def encode_bytes(msg: JointStateBlock) -> bytes | None:
    """The fixed-layout encoding of a valid plain state block, or None (the caller takes the generic path)."""
    joints, faults = msg.joints, msg.faults
    if type(joints) is not list or type(faults) is not list or faults:
        return None
    vals = (msg.seq, msg.t_ns, msg.first_tick, msg.dt_ns, msg.rig, msg.arm, msg.mode, msg.n, *joints)
    try:
        lay = _STATE_ENC.get(vals[4:]) or layout(vals[4:])
    except TypeError:  # an unhashable value: the generic path names the field
        return None
    # exact types: a bool or np.str_ equals its int or str in the dict, yet the field rules refuse it
    if lay is None or tuple(map(type, vals)) != lay.types or vals[3] < 1:
        return None
    leader, follower = msg.leader, msg.follower
    if not (type(leader) in _PLAIN_SIGNALS and type(follower) in _PLAIN_SIGNALS):
        return None
    arrays = (leader.pos, leader.vel, leader.tau, leader.i_cmd, leader.i_meas,
              follower.pos, follower.vel, follower.tau, follower.i_cmd, follower.i_meas)
    shape = lay.shape
    for a in arrays:
        if type(a) is not np.ndarray or a.dtype is not _F8 or a.shape != shape:
            return None
    c = lay.consts
    # bytes.join takes the arrays' buffers directly and refuses (TypeError) one that is not C-contiguous,
    # which then takes the generic path (it copies); pack refuses (struct.error) an int out of its range.
    try:
        return b"".join((
            lay.pack(c[0], vals[0], c[1], vals[1], c[2], vals[2], c[3], vals[3]),
            c[4], arrays[0], c[5], arrays[1], c[6], arrays[2], c[7], arrays[3], c[8], arrays[4],
            c[9], arrays[5], c[10], arrays[6], c[11], arrays[7], c[12], arrays[8], c[13], arrays[9],
        ))
    except (TypeError, struct.error):
        return None


class _WireArmSignals(ArmSignals):
    """ArmSignals decoded from bytes: each signal becomes a read-only view of the message on first access."""

    __slots__ = ("_buf", "_side")  # the message, ({signal: offset}, shape)

    def __getattr__(self, name: str) -> Any:
        # Only reached for an unset slot, i.e. a signal not looked at yet (or a genuinely missing name).
        if name[0] == "_":
            raise AttributeError(name)
        offsets, shape = self._side
        off = offsets.get(name)
        if off is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        arr = np.ndarray(shape, _F8, self._buf, off)
        setattr(self, name, arr)
        return arr


def wire_side(side: ArmSignals) -> tuple[bytes, dict[str, int], tuple[int, int]] | None:
    """(message bytes, {signal: byte offset}, shape) of a side decoded by the fixed-layout path, whose
    signals are still where they arrived; None for any other ArmSignals."""
    if type(side) is not _WireArmSignals:
        return None
    offsets, shape = side._side
    return side._buf, offsets, shape


_PLAIN_SIGNALS = (ArmSignals, _WireArmSignals)
_new = object.__new__


def decode_bytes(b: bytes) -> JointStateBlock | None:
    """A state block in a known fixed layout, decoded with one struct call; None otherwise."""
    groups = _STATE_DEC.get(len(b))
    if groups is None:
        return None
    for _fmt, unpack, by_consts in groups:
        v = unpack(b)
        lay = by_consts.get(v[::2])
        if lay is not None:
            break
    else:
        return None
    if v[7] < 1:  # dt_ns: the int64 format bounds it above, the rules need it positive
        return None
    leader = _new(_WireArmSignals)
    leader._buf, leader._side = b, lay.sides[0]
    follower = _new(_WireArmSignals)
    follower._buf, follower._side = b, lay.sides[1]
    # Filled slot by slot rather than through the dataclass's keyword __init__ (every field is set here and
    # none has a __post_init__): fewer steps, and after a wake-up every step is a cache miss.
    out = _new(JointStateBlock)
    rig, arm, mode, n, *joints = lay.key
    out.seq, out.t_ns, out.rig, out.arm, out.joints = v[1], v[3], rig, arm, joints
    out.first_tick, out.n, out.dt_ns, out.mode, out.faults = v[5], n, v[7], mode, []
    out.leader, out.follower = leader, follower
    return out


# The C path: the same layouts in one C call each way. It is built at install time where a C compiler is
# there; without it the Python functions above do the same work.
try:
    from common import _wirefast
except ImportError:  # pragma: no cover - depends on the install
    _wirefast = None


def bind_c(decode: Callable[..., Any], encode: Callable[[Any], bytes]) -> ModuleType | None:
    """Hand the layout indexes and classes to common._wirefast, with the public decode and encode it falls
    back to for anything it does not carry; returns the module, or None where it was not built."""
    if _wirefast is None:  # pragma: no cover - depends on the install
        return None
    probe = np.zeros((2, 3))  # the encoder checks it reads numpy's array fields right, or stays off
    _wirefast.setup(_STATE_ENC_C, _STATE_DEC_C, JointStateBlock, ArmSignals, _WireArmSignals, np.ndarray, _F8,
                    probe, probe.ctypes.data, decode, encode)
    return _wirefast
