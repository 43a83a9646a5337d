"""The biact wire format, v1 (DESIGN.md §4): typed message objects and their strict msgpack codec.

Every message is one msgpack map with string keys: the envelope (`schema`, `v`, `seq`, `t_ns`) plus the fields
of its type. Arrays travel as `{"dtype", "shape", "data"}` with raw little-endian C-order bytes, and decode
into read-only numpy views of the received bin (no copy).

Decoding is strict because a bad message must be counted and dropped by the receiver, never acted on:
`decode()` raises `common.errors.MessageError(field, problem)` for anything wrong (unknown schema or version,
a missing field, a wrong type, dtype or shape, a name that breaks the key-name rule, a value outside an
allowed set, non-finite numbers in chunks and commands, more than MAX_MESSAGE_BYTES) and for any bytes at all
that are not a valid message: it raises nothing else. Unknown extra fields are ignored; that is how v1 grows.
`encode()` runs the same field rules on the way out (coercing arrays to the wire dtype), so a publisher bug
shows up at the publisher instead of as a counter on every receiver.

The package, one job per file:
- types.py: the message dataclasses, each declared once (`@message("biact.Clock", version=1)`), every field
  annotated with its wire rule (`rig: Name`, `ref: Annotated[np.ndarray, Array(("<f4", "<f8"), 3)]`);
- codec.py: the rules, and the generic map-level codec every message gets from its declaration;
- state_fast.py: the state block's fixed wire layouts, their pure-Python codec and the binding of the C one
  (common/_wirefast.c), which the 100 Hz driver streams take.
This module holds the entry points: encode() and decode() route state blocks to the fast path first and every
other message, or a block the fast path does not carry, to the generic codec. Both paths produce and accept
exactly the same messages.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from common.errors import MessageError
from common.messages import state_fast
from common.messages.codec import (
    DTYPES,
    MAX_MESSAGE_BYTES,
    SCHEMAS,
    check,
    decode_generic,
    encode_generic,
    peek_schema,
)
from common.messages.types import (
    CHUNK_FIELDS,
    ENCODINGS,
    EVENTS,
    MESSAGE_TYPES,
    MODES,
    SIGNALS,
    ActionChunk,
    ArmSignals,
    CameraFrame,
    Clock,
    Command,
    Envelope,
    EpisodeEvent,
    JointStateBlock,
    Status,
    WorldState,
)

__all__ = [
    "CHUNK_FIELDS", "DTYPES", "ENCODINGS", "EVENTS", "MAX_MESSAGE_BYTES", "MESSAGE_TYPES", "MODES", "SCHEMAS",
    "SIGNALS", "ActionChunk", "ArmSignals", "CameraFrame", "Clock", "Command", "Envelope", "EpisodeEvent",
    "JointStateBlock", "MessageError", "Status", "WorldState", "check", "decode", "decoder", "encode",
    "encoder", "peek_schema",
]


def encode(msg: Any) -> bytes:
    """msg -> msgpack bytes, after checking every field (raises MessageError naming the field)."""
    data = None
    if type(msg) is JointStateBlock:  # the C path first; the Python one learns a new layout for both
        data = (_encode_state is not None and _encode_state(msg)) or state_fast.encode_bytes(msg)
    if data is None:
        data = encode_generic(msg)
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError("message", f"{len(data)} bytes exceeds MAX_MESSAGE_BYTES={MAX_MESSAGE_BYTES}")
    return data


def decode(data: bytes | bytearray | memoryview, expected: type | None = None) -> Any:
    """Bytes -> message object, strictly validated. `expected` (a message class) also rejects other schemas.

    Raises MessageError, and only MessageError, for any input that is not a valid v1 message."""
    # State blocks first, before any other dispatch: one call frame less on the 100 Hz path. The byte path
    # raises nothing: it returns None for anything it does not carry, and the generic path then decides.
    if type(data) is bytes and (expected is JointStateBlock or expected is None):
        fast = _decode_state(data) if _decode_state is not None else state_fast.decode_bytes(data)
        if fast is not None:
            return fast
    msg = decode_generic(data, expected)
    if type(msg) is JointStateBlock:
        state_fast.learn(msg)
    return msg


def decoder(expected: type | None = None) -> Callable[[Any], Any]:
    """decode(data, expected) as one callable for a subscriber to bind once. For state blocks with the C path
    that is a single C call per message (no Python frame in between); it accepts and raises exactly what
    decode() does."""
    if expected is JointStateBlock and _decode_state is not None:
        return _wirefast.decode_block
    return functools.partial(decode, expected=expected)


def encoder() -> Callable[[Any], bytes]:
    """encode() as the callable a publisher binds once: with the C path, one C call per state block (no Python
    frame in between) and encode() itself for every other message; same bytes and errors either way."""
    return _wirefast.encode_message if _encode_state is not None else encode


# The C state-block path, or None where common._wirefast was not built. encode(), decode(), decoder() and
# encoder() read these two names at each call, so setting both to None runs the pure-Python twin (the tests
# and `biact bench codec` compare the two that way).
_wirefast = state_fast.bind_c(decode, encode)
_encode_state = _wirefast.encode_state if _wirefast is not None else None
_decode_state = _wirefast.decode_state if _wirefast is not None else None
