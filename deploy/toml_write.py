"""Write a deployment dict back as TOML (tomllib only reads): for tools that derive a deployment file from
another one (`biact faults` changes its cert_dir, recorder dir, checkpoint and, on loopback, its endpoints).

Covers what deployment files hold: tables, strings, booleans, integers, floats and lists of those.
"""

from __future__ import annotations

import json
import math
import tomllib
from typing import Any


def _value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{where}: {v} has no TOML form here")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x, where) for x in v) + "]"
    raise ValueError(f"{where}: cannot write a {type(v).__name__} as TOML")


def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else json.dumps(k)


def _table(out: list[str], path: list[str], table: dict[str, Any]) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in table.items() if isinstance(v, dict)}
    if path and (scalars or not tables):
        out.append(f"[{'.'.join(_key(p) for p in path)}]")
    for k, v in scalars.items():
        out.append(f"{_key(k)} = {_value(v, '.'.join([*path, k]))}")
    if path and (scalars or not tables):
        out.append("")
    for k, v in tables.items():
        _table(out, [*path, k], v)


def dumps(data: dict[str, Any]) -> str:
    """TOML text that tomllib reads back as `data` (checked before it is returned)."""
    out: list[str] = []
    _table(out, [], data)
    text = "\n".join(out) + "\n"
    if tomllib.loads(text) != data:
        raise ValueError("the TOML written does not read back as the data given")
    return text
