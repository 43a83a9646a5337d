"""The generic codec: the field rules, and the map-level encode and decode every message gets from them.

A message type (common/messages/types.py) is a dataclass, declared with `@message(schema, version)`, whose
every field is annotated `Annotated[<python type>, <rule>]`, the rule being one of the classes below.
`register()` reads those annotations once, at import, and keeps each message's spec: its schema and version,
its fields in declaration order (which is the order of the keys on the wire) with their rules, and its
cross-field check. Nothing here knows a particular message; the state-block fast path (state_fast.py) is a
faster route to exactly the results of these rules.

A rule has three methods, each raising MessageError(path, problem) that names the field:
- `norm(value, path)`: checks a python value before encoding and returns the checked value, coercing only what
  the wire has one obvious form for (a numpy int to int, a tuple of names to a list, an array to an allowed
  dtype);
- `wire(value)`: turns a checked value into what msgpack packs (identity for scalars);
- `dec(wire_value, path)`: checks a value msgpack decoded and returns the python value.
A message may also define a static `_cross_check(values)`, run once per message on the checked values of all
its fields, for the rules that span fields (array shapes against `joints` and `n`).

Decoding is strict because a bad message must be counted and dropped by the receiver, never acted on:
`decode_generic()` raises MessageError for any bytes at all that are not a valid message, and nothing else.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np

from common.errors import MessageError
from common.names import NAME_PATTERN, is_name

MAX_MESSAGE_BYTES = 8 * 1024 * 1024

# Wire dtype names (numpy's str()) -> dtype. Only little-endian or byte-sized types exist on the wire.
DTYPES: dict[str, np.dtype] = {name: np.dtype(name) for name in ("<f8", "<f4", "<i8", "|u1")}
_WIRE_NAME: dict[np.dtype, str] = {dt: name for name, dt in DTYPES.items()}

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
UINT64_MAX = 2**64 - 1
_MAX_DIM = 1 << 31  # no axis is ever this long; bounds shape arithmetic on hostile input
# Arrays up to this size go out as tobytes(), cheaper than a memoryview cast; bigger ones (the WorldState of a
# large scene, long chunks) as a memoryview of the array's own buffer, so msgpack's copy is the only one.
_COPY_MAX = 65536


def _short(v: Any) -> str:
    """A bounded description of a hostile value for an error message (never repr a 1M-item list)."""
    if isinstance(v, str | bytes):
        return repr(v[:40]) + ("..." if len(v) > 40 else "")
    if isinstance(v, list | dict | tuple):
        return f"{type(v).__name__} of {len(v)}"
    if isinstance(v, int | float | bool) or v is None:
        text = repr(v)
        return text if len(text) <= 40 else text[:40] + "..."
    return type(v).__name__


# ----------------------------------------------------------------------------------------------------
# Field rules


class Rule:
    """One field's wire rule (see the module docstring). By default `norm` is `dec`, `wire` the identity."""

    __slots__ = ()

    def norm(self, v: Any, path: str) -> Any:
        return self.dec(v, path)

    def dec(self, v: Any, path: str) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def wire(self, v: Any) -> Any:
        return v


class Int(Rule):
    """An int in [lo, hi] (int64 by default); never a bool, which msgpack keeps apart from ints."""

    __slots__ = ("lo", "hi")

    def __init__(self, lo: int = INT64_MIN, hi: int = INT64_MAX) -> None:
        self.lo, self.hi = lo, hi

    def norm(self, v: Any, path: str) -> int:
        if isinstance(v, np.integer):
            v = int(v)
        return self.dec(v, path)

    def dec(self, v: Any, path: str) -> int:
        # type() not isinstance(): a bool is an int to Python, but not on the wire.
        if type(v) is not int:
            raise MessageError(path, f"expected int, got {type(v).__name__}")
        if not self.lo <= v <= self.hi:
            raise MessageError(path, f"{v} outside [{self.lo}, {self.hi}]")
        return v


class Str(Rule):
    """A str; `name` requires the key-name rule (common.names), `choices` one of a fixed set."""

    __slots__ = ("name", "choices")

    def __init__(self, *, name: bool = False, choices: tuple[str, ...] | None = None) -> None:
        self.name, self.choices = name, choices

    def dec(self, v: Any, path: str) -> str:
        if type(v) is not str:
            raise MessageError(path, f"expected str, got {type(v).__name__}")
        if self.choices is not None and v not in self.choices:
            raise MessageError(path, f"{_short(v)} is not one of {', '.join(self.choices)}")
        if self.name and not is_name(v):
            raise MessageError(path, f"{_short(v)} does not match {NAME_PATTERN}")
        return v


class StrList(Rule):
    """A list of str; `unique` also forbids empty entries, `nonempty` an empty list."""

    __slots__ = ("name", "choices", "unique", "nonempty")

    def __init__(
        self,
        *,
        name: bool = False,
        choices: tuple[str, ...] | None = None,
        unique: bool = False,
        nonempty: bool = False,
    ) -> None:
        self.name, self.choices, self.unique, self.nonempty = name, choices, unique, nonempty

    def norm(self, v: Any, path: str) -> list[str]:
        if type(v) is tuple:
            v = list(v)
        return self.dec(v, path)

    def dec(self, v: Any, path: str) -> list[str]:
        if type(v) is not list:
            raise MessageError(path, f"expected list of str, got {type(v).__name__}")
        if self.nonempty and not v:
            raise MessageError(path, "must not be empty")
        for i, s in enumerate(v):
            if type(s) is not str:
                raise MessageError(f"{path}[{i}]", f"expected str, got {type(s).__name__}")
            if self.name and not is_name(s):
                raise MessageError(f"{path}[{i}]", f"{_short(s)} does not match {NAME_PATTERN}")
            if self.unique and not s:
                raise MessageError(f"{path}[{i}]", "must not be empty")
            if self.choices is not None and s not in self.choices:
                raise MessageError(f"{path}[{i}]", f"{_short(s)} is not one of {', '.join(self.choices)}")
        if self.unique and len(set(v)) != len(v):
            raise MessageError(path, "entries must be unique")
        return v


class Map(Rule):
    """A map of str keys to scalars. `values` is the tuple of accepted python types (int excludes bool)."""

    __slots__ = ("values", "finite")

    def __init__(self, values: tuple[type, ...], *, finite: bool = False) -> None:
        self.values, self.finite = values, finite

    def norm(self, v: Any, path: str) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise MessageError(path, f"expected map, got {type(v).__name__}")
        # numpy scalars are a common slip in stats dicts; store them as the python types msgpack packs.
        out = {}
        for k, x in v.items():
            if isinstance(x, np.integer):
                x = int(x)
            elif isinstance(x, np.floating):
                x = float(x)
            out[k] = x
        return self.dec(out, path)

    def dec(self, v: Any, path: str) -> dict[str, Any]:
        if type(v) is not dict:
            raise MessageError(path, f"expected map, got {type(v).__name__}")
        for k, x in v.items():
            if type(k) is not str:
                raise MessageError(path, f"key {_short(k)} is not a str")
            t = type(x)
            if t not in self.values:
                want = " or ".join(sorted(ty.__name__ for ty in self.values))
                raise MessageError(f"{path}.{k}", f"expected {want}, got {t.__name__}")
            if t is int and not INT64_MIN <= x <= INT64_MAX:
                raise MessageError(f"{path}.{k}", "int outside int64")
            if self.finite and t is float and not math.isfinite(x):
                raise MessageError(f"{path}.{k}", f"non-finite value {x}")
        return v


class Bin(Rule):
    """Raw bytes (msgpack bin). Encode takes any contiguous buffer without copying it."""

    __slots__ = ()

    def norm(self, v: Any, path: str) -> bytes | memoryview:
        if type(v) is bytes:
            return v
        if isinstance(v, bytearray | memoryview):
            return memoryview(v).cast("B")  # packed without a copy
        if isinstance(v, np.ndarray):
            return memoryview(np.ascontiguousarray(v)).cast("B")
        raise MessageError(path, f"expected bytes, got {type(v).__name__}")

    def dec(self, v: Any, path: str) -> bytes:
        if type(v) is not bytes:
            raise MessageError(path, f"expected bin, got {type(v).__name__}")
        return v


class Array(Rule):
    """An n-d array, `{"dtype", "shape", "data"}` on the wire (raw little-endian C-order bytes). Encode
    coerces it to the first allowed dtype unless it already has an allowed one; decode returns a read-only
    numpy view of the received bin, no copy. `finite` refuses NaN and infinities."""

    __slots__ = ("dtypes", "ndim", "finite", "_names", "_by_name")

    def __init__(self, dtypes: tuple[str, ...], ndim: int, *, finite: bool = False) -> None:
        self.dtypes = tuple(DTYPES[d] for d in dtypes)
        self._names = dtypes
        self._by_name = {d: DTYPES[d] for d in dtypes}
        self.ndim, self.finite = ndim, finite

    def norm(self, v: Any, path: str) -> np.ndarray:
        # The common case first: already a C-contiguous array of an allowed dtype and rank.
        if type(v) is np.ndarray and v.dtype in self.dtypes and v.ndim == self.ndim and v.flags.c_contiguous:
            if self.finite and not np.isfinite(v).all():
                raise MessageError(path, "contains non-finite values")
            return v
        try:
            arr = np.asarray(v)
            dt = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
            target = dt if dt in self.dtypes else self.dtypes[0]
            if not (arr.dtype == target and arr.flags.c_contiguous):
                arr = np.ascontiguousarray(arr, dtype=target)
        except (TypeError, ValueError) as exc:
            raise MessageError(path, f"not convertible to {self._names[0]}: {exc}") from None
        if arr.ndim != self.ndim:
            raise MessageError(path, f"expected {self.ndim}-d array, got shape {list(arr.shape)}")
        if self.finite and not np.isfinite(arr).all():
            raise MessageError(path, "contains non-finite values")
        return arr

    def wire(self, v: np.ndarray) -> dict[str, Any]:
        data = v.tobytes() if v.nbytes <= _COPY_MAX else v.data.cast("B")
        return {"dtype": _WIRE_NAME[v.dtype], "shape": list(v.shape), "data": data}

    def dec(self, v: Any, path: str) -> np.ndarray:
        if type(v) is not dict:
            raise MessageError(path, f"expected array map {{dtype, shape, data}}, got {type(v).__name__}")
        dname, shape, data = v.get("dtype"), v.get("shape"), v.get("data")
        dt = self._by_name.get(dname) if type(dname) is str else None
        if dt is None:
            if dname is None:
                raise MessageError(f"{path}.dtype", "missing")
            raise MessageError(f"{path}.dtype", f"{_short(dname)} is not one of {', '.join(self._names)}")
        if type(shape) is not list or len(shape) != self.ndim:
            if shape is None:
                raise MessageError(f"{path}.shape", "missing")
            raise MessageError(f"{path}.shape", f"expected {self.ndim} ints, got {_short(shape)}")
        size = dt.itemsize
        for s in shape:
            if type(s) is not int or not 0 <= s < _MAX_DIM:
                raise MessageError(f"{path}.shape", f"bad dimension {_short(s)}")
            size *= s
        if type(data) is not bytes:
            if data is None:
                raise MessageError(f"{path}.data", "missing")
            raise MessageError(f"{path}.data", f"expected bin, got {type(data).__name__}")
        if len(data) != size:
            raise MessageError(f"{path}.data", f"{len(data)} bytes do not fill shape {shape} of {dname}")
        arr = np.ndarray(shape, dt, data)  # a read-only view of the received bin: no copy
        if self.finite and not np.isfinite(arr).all():
            raise MessageError(path, "contains non-finite values")
        return arr


class Record(Rule):
    """A nested dataclass whose fields carry rules too (ArmSignals), a map of those fields on the wire in
    declaration order. Encode takes the class or a subclass and returns a checked instance of the class."""

    __slots__ = ("cls", "fields")

    def __init__(self, cls: type) -> None:
        self.cls = cls
        self.fields = declared_rules(cls)

    def norm(self, v: Any, path: str) -> Any:
        if not isinstance(v, self.cls):
            raise MessageError(path, f"expected {self.cls.__name__}, got {type(v).__name__}")
        return self.cls(**{name: rule.norm(getattr(v, name), f"{path}.{name}") for name, rule in self.fields})

    def wire(self, v: Any) -> dict[str, Any]:
        return {name: rule.wire(getattr(v, name)) for name, rule in self.fields}

    def dec(self, v: Any, path: str) -> Any:
        if type(v) is not dict:
            raise MessageError(path, f"expected map of {self.cls.__name__} fields, got {type(v).__name__}")
        vals = {}
        for name, rule in self.fields:
            try:
                raw = v[name]
            except KeyError:
                raise MessageError(f"{path}.{name}", "missing") from None
            vals[name] = rule.dec(raw, f"{path}.{name}")
        return self.cls(**vals)


# ----------------------------------------------------------------------------------------------------
# Message specs, derived from the declarations


def declared_rules(cls: type) -> tuple[tuple[str, Rule], ...]:
    """(field name, rule) for every field of dataclass `cls`, in declaration order; TypeError names a field
    that does not declare exactly one rule."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        rules = [r for r in getattr(hints[f.name], "__metadata__", ()) if isinstance(r, Rule)]
        if len(rules) != 1:
            raise TypeError(f"{cls.__name__}.{f.name}: declare exactly one wire rule, Annotated[type, Rule]")
        out.append((f.name, rules[0]))
    return tuple(out)


@dataclass(frozen=True, slots=True)
class Spec:
    """What the generic path needs of one message class, derived from its declaration."""

    schema: str
    version: int
    fields: tuple[tuple[str, Rule], ...]  # the envelope's seq and t_ns first, then the message's own fields
    check: Callable[[dict[str, Any]], None] | None


_T = TypeVar("_T")
_SPECS: dict[type, Spec] = {}
SCHEMAS: dict[str, type] = {}  # schema string -> message class, for every registered message


def register(*classes: type) -> tuple[type, ...]:
    """Derive and keep the spec of each message class (a dataclass with SCHEMA, VERSION and a rule per field,
    the envelope's seq and t_ns first); returns the classes."""
    for cls in classes:
        fields = declared_rules(cls)
        if tuple(name for name, _ in fields[:2]) != ("seq", "t_ns"):
            raise TypeError(f"{cls.__name__}: the envelope fields seq and t_ns must come first")
        schema, version = cls.SCHEMA, cls.VERSION  # type: ignore[attr-defined]
        if schema in SCHEMAS:
            raise TypeError(f"{cls.__name__}: schema {schema} is already {SCHEMAS[schema].__name__}'s")
        _SPECS[cls] = Spec(schema, version, fields, getattr(cls, "_cross_check", None))
        SCHEMAS[schema] = cls
    return classes


@typing.dataclass_transform(kw_only_default=True, field_specifiers=(dataclasses.field,))
def message(schema: str, version: int) -> Callable[[type[_T]], type[_T]]:
    """Class decorator that declares a message type: `cls` becomes a slotted, keyword-only dataclass with
    SCHEMA and VERSION, and is registered, its spec derived from its fields' rules."""

    def declare(cls: type[_T]) -> type[_T]:
        cls.SCHEMA, cls.VERSION = schema, version  # type: ignore[attr-defined]
        out = dataclass(slots=True, kw_only=True)(cls)
        register(out)
        return out

    return declare


def spec(cls: type) -> Spec:
    """The spec of a registered message class (KeyError otherwise)."""
    return _SPECS[cls]


# ----------------------------------------------------------------------------------------------------
# The generic path


def _checked(msg: Any) -> tuple[Spec, dict[str, Any]]:
    s = _SPECS.get(type(msg))
    if s is None:
        raise MessageError("schema", f"{type(msg).__name__} is not a biact message type")
    vals = {name: rule.norm(getattr(msg, name), name) for name, rule in s.fields}
    if s.check is not None:
        s.check(vals)
    return s, vals


def check(msg: Any) -> Any:
    """Validate msg as encode() would, without producing bytes; returns msg. Raises MessageError."""
    _checked(msg)
    return msg


def to_wire(msg: Any) -> dict[str, Any]:
    """The map msgpack packs for msg, after checking every field (MessageError names the field)."""
    s, vals = _checked(msg)
    wire = {"schema": s.schema, "v": s.version}
    for name, rule in s.fields:
        wire[name] = rule.wire(vals[name])
    return wire


def from_wire(obj: dict[str, Any], cls: type) -> Any:
    """The message of class `cls` in the unpacked map obj, every field checked; unknown extra keys are ignored
    (that is how v1 grows)."""
    s = _SPECS[cls]
    vals: dict[str, Any] = {}
    for name, rule in s.fields:
        try:
            raw = obj[name]
        except KeyError:
            raise MessageError(name, "missing") from None
        vals[name] = rule.dec(raw, name)
    if s.check is not None:
        s.check(vals)
    return cls(**vals)


def encode_generic(msg: Any) -> bytes:
    """msg -> msgpack bytes with msgpack's own (minimal-width) ints, after checking every field."""
    return msgpack.packb(to_wire(msg), use_bin_type=True)


def decode_generic(data: Any, expected: type | None = None) -> Any:
    """Bytes -> message through msgpack and the field rules. Raises MessageError, and only MessageError, for
    any input that is not a valid v1 message (of class `expected`, when given)."""
    try:
        return _decode(data, expected)
    except MessageError:
        raise
    except Exception as exc:  # noqa: BLE001 - the contract is: garbage in, MessageError out, never a crash
        raise MessageError("message", f"undecodable: {type(exc).__name__}: {str(exc)[:120]}") from None


def _decode(data: Any, expected: type | None) -> Any:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageError("message", f"expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError("message", f"{len(data)} bytes exceeds MAX_MESSAGE_BYTES={MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types (ValueError, FormatError, TypeError ...)
        raise MessageError("message", f"not msgpack: {type(exc).__name__}: {str(exc)[:120]}") from None
    if type(obj) is not dict:
        raise MessageError("message", f"expected a map, got {type(obj).__name__}")
    schema = obj.get("schema")
    cls = SCHEMAS.get(schema) if type(schema) is str else None
    if cls is None:
        raise MessageError("schema", f"unknown schema {_short(schema)}")
    if expected is not None and cls is not expected:
        want = getattr(expected, "SCHEMA", getattr(expected, "__name__", repr(expected)))
        raise MessageError("schema", f"expected {want}, got {schema}")
    version = obj.get("v")
    if type(version) is not int or version != cls.VERSION:
        raise MessageError("v", f"unsupported version {_short(version)} of {schema} (reads {cls.VERSION})")
    return from_wire(obj, cls)


def peek_schema(data: bytes | memoryview) -> str | None:
    """The schema string of an encoded message, or None if it has none. Never raises (for logs, recorders)."""
    try:
        obj = msgpack.unpackb(data)
        s = obj.get("schema") if type(obj) is dict else None
        return s if type(s) is str else None
    except Exception:  # noqa: BLE001 - any garbage is simply "no schema"
        return None
