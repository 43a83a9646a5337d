"""Objects defined in a TOML file, so anyone can evaluate on objects that are not built in
(`biact experiment unimanual --objects-file FILE`). They become ObjectSpecs (sim.object_spec) and go through
exactly the same rules as the nine built-in ones (contact stiffness, friction, the incompressible core,
damage, sloshing), so a file object with a built-in one's values behaves like it.

    [[object]]
    name = "jam_jar"                 # a name: letters, digits, _ (not a built-in object's)
    size_mm = 45                     # the width the gripper closes on (5 .. 75)
    mass_g = 60                      # (0 .. 500]
    hardness = "medium"              # very_low | low | medium | high | very_high ...
    stiffness_n_per_m = 5000         # ... and/or the stiffness at one finger (N/m); either alone is enough
    friction = 0.35                  # sliding friction against the OMX's hard-plastic fingers (0 .. 3]
    trained = false                  # optional: in the training data (default false)
    grasp_height_mm = 28             # optional: height of the best grip above the table
    irregular = false                # optional: its width depends on the approach angle
    damping_ratio = 1.0              # optional
    rgba = [0.9, 0.9, 0.9, 1.0]      # optional
    notes = "where the values come from"

    [object.damage]                  # optional; omit for an object the gripper cannot harm
    break_force_n = 20.0             # a fragile shell breaks above this normal force (N)
    crush_strain = 0.3               # a soft body is crushed past this compression / width

    [[object.part]]                  # one or more primitives, in the object's frame (origin: bottom centre)
    kind = "cylinder"                # sphere | cylinder | capsule | box | ellipsoid
    size_mm = [22.5, 25.0]           # MuJoCo geom size: radius; radius, half-height; half-extents (mm)
    pos_mm = [0.0, 0.0, 25.0]
    mass_fraction = 0.55             # the parts' fractions sum to 1
    rgba = [0.9, 0.9, 0.9, 1.0]      # optional

    [object.liquid]                  # optional: a liquid in one part, which sloshes
    part = 1                         # index of the part that holds it
    viscosity_pa_s = 4.0
    density_kg_m3 = 1100.0
    fill = 1.0                       # optional

With only a hardness class, the stiffness is the geometric mean of the built-in objects of that class; with
only a stiffness, the class is the one whose built-in objects are nearest (on a log scale). Every error names
the file, the object and the field: an unknown field, a wrong type, or a value the physics cannot hold.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from sim.objects import OBJECTS

BUILTIN_OBJECTS = dict(OBJECTS)  # before any file adds to the registry

_TOP = {"name", "size_mm", "mass_g", "hardness", "stiffness_n_per_m", "friction", "trained",
        "grasp_height_mm", "irregular", "damping_ratio", "core_strain", "rgba", "notes", "damage", "part",
        "liquid"}
_PART = {"kind", "size_mm", "pos_mm", "mass_fraction", "rgba"}
_DAMAGE = {"break_force_n", "crush_strain"}
_LIQUID = {"part", "viscosity_pa_s", "density_kg_m3", "fill"}
_NAME = re.compile(r"^[a-z][a-z0-9_]{0,39}$")


def class_stiffness() -> dict[str, float]:
    """N/m per hardness class: the geometric mean of the built-in objects of that class."""
    by: dict[str, list[float]] = {}
    for o in BUILTIN_OBJECTS.values():
        by.setdefault(o.hardness, []).append(o.stiffness_n_per_m)
    return {k: math.exp(sum(math.log(v) for v in vs) / len(vs)) for k, vs in by.items()}


class _Where:
    def __init__(self, file: str, where: str) -> None:
        self.file, self.where = file, where

    def err(self, field: str, problem: str, allowed: str | None = None) -> ConfigError:
        return ConfigError(self.file, f"{self.where}.{field}", problem, allowed)

    def table(self, raw: Any, allowed: set[str], field: str = "") -> dict[str, Any]:
        if not isinstance(raw, dict):
            raise ConfigError(self.file, f"{self.where}{'.' + field if field else ''}", "must be a table")
        unknown = sorted(set(raw) - allowed)
        if unknown:
            raise self.err(unknown[0], "unknown field", ", ".join(sorted(allowed)))
        return raw

    def number(self, t: dict[str, Any], key: str, default: Any = None, required: bool = False) -> Any:
        if key not in t:
            if required:
                raise self.err(key, "missing")
            return default
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.err(key, f"got {v!r}", "a finite number")
        return float(v)

    def numbers(self, t: dict[str, Any], key: str, n: tuple[int, ...], default: Any = None) -> Any:
        if key not in t:
            if default is None:
                raise self.err(key, "missing")
            return default
        v = t[key]
        ok = isinstance(v, list) and len(v) in n and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        if not ok:
            raise self.err(key, f"got {v!r}", f"a list of {' or '.join(map(str, n))} numbers")
        return tuple(float(x) for x in v)

    def flag(self, t: dict[str, Any], key: str, default: bool) -> bool:
        v = t.get(key, default)
        if not isinstance(v, bool):
            raise self.err(key, f"got {v!r}", "true or false")
        return v

    def text(self, t: dict[str, Any], key: str, default: str | None = None) -> str:
        if key not in t:
            if default is None:
                raise self.err(key, "missing")
            return default
        v = t[key]
        if not isinstance(v, str):
            raise self.err(key, f"got {v!r}", "a string")
        return v


def _field_of(exc: ValueError) -> str:
    """The field a sim.object_spec ValueError names ("object 'x': size_mm = 80 (...)" -> size_mm)."""
    m = re.search(r"object '[^']*': ([a-z_.]+) =", str(exc))
    return m.group(1) if m else ""


def parse_objects(text: str, file: str = "<objects>") -> list[Any]:
    """The ObjectSpecs a TOML text defines (see the module docstring). Raises ConfigError."""
    from sim.object_spec import HARDNESS_CLASSES, PART_KINDS, Damage, Liquid, ObjectSpec, Part

    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, "(syntax)", str(exc)) from None
    unknown = sorted(set(raw) - {"object"})
    if unknown:
        raise ConfigError(file, unknown[0], "unknown table", "[[object]]")
    objs = raw.get("object")
    if not isinstance(objs, list) or not objs:
        raise ConfigError(file, "object", "no [[object]] tables")
    classes = class_stiffness()
    out, names = [], set()
    for i, o in enumerate(objs):
        w = _Where(file, f"object[{i}]")
        name = w.text(w.table(o, set(o) if isinstance(o, dict) else set()), "name")
        w = _Where(file, f"object[{i}] ({name})")  # every later error names the object too
        t = w.table(o, _TOP)
        if not _NAME.match(name):
            raise w.err("name", f"got {name!r}", "lower-case letters, digits and _, starting with a letter")
        if name in names:
            raise w.err("name", f"{name!r} is defined twice in the file")
        names.add(name)
        hardness = t.get("hardness")
        if hardness is not None and hardness not in HARDNESS_CLASSES:
            raise w.err("hardness", f"got {hardness!r}", ", ".join(HARDNESS_CLASSES))
        stiffness = w.number(t, "stiffness_n_per_m")
        if hardness is None and stiffness is None:
            raise w.err("hardness", "give a hardness class or stiffness_n_per_m (or both)")
        if stiffness is None:
            stiffness = classes[hardness]
        if hardness is None:
            if not stiffness > 0:
                raise w.err("stiffness_n_per_m", f"got {stiffness!r}", "> 0")
            hardness = min(classes, key=lambda c: abs(math.log(classes[c] / stiffness)))
        parts_raw = t.get("part")
        if not isinstance(parts_raw, list) or not parts_raw:
            raise w.err("part", "no [[object.part]] tables", "at least one part")
        parts = []
        for j, pr in enumerate(parts_raw):
            pw = _Where(file, f"{w.where}.part[{j}]")
            pt = pw.table(pr, _PART)
            kind = pw.text(pt, "kind")
            if kind not in PART_KINDS:
                raise pw.err("kind", f"got {kind!r}", ", ".join(PART_KINDS))
            size = pw.numbers(pt, "size_mm", (1, 2, 3))
            pos = pw.numbers(pt, "pos_mm", (3,))
            rgba = pw.numbers(pt, "rgba", (4,), default=()) or None
            try:
                parts.append(Part(kind, tuple(s * 1e-3 for s in size), tuple(p * 1e-3 for p in pos),
                                  pw.number(pt, "mass_fraction", required=True), rgba))
            except ValueError as exc:
                field = {"size": "size_mm", "mass_fraction": "mass_fraction"}.get(
                    str(exc).split(" ")[1] if str(exc).startswith("part ") else "", "size_mm")
                raise pw.err(field, str(exc)) from None
        damage = Damage()
        if "damage" in t:
            dw = _Where(file, f"{w.where}.damage")
            dt = dw.table(t["damage"], _DAMAGE)
            try:
                damage = Damage(break_force_n=dw.number(dt, "break_force_n"),
                                crush_strain=dw.number(dt, "crush_strain"))
            except ValueError as exc:
                raise dw.err("break_force_n" if "break" in str(exc) else "crush_strain", str(exc)) from None
        liquid = None
        if "liquid" in t:
            lw = _Where(file, f"{w.where}.liquid")
            lt = lw.table(t["liquid"], _LIQUID)
            part = lt.get("part")
            if isinstance(part, bool) or not isinstance(part, int) or not 0 <= part < len(parts):
                raise lw.err("part", f"got {part!r}", f"an index into the {len(parts)} parts")
            try:
                liquid = Liquid(part=part, viscosity_pa_s=lw.number(lt, "viscosity_pa_s", required=True),
                                density_kg_m3=lw.number(lt, "density_kg_m3", required=True),
                                fill=lw.number(lt, "fill", 1.0))
            except ValueError as exc:
                raise lw.err("fill" if "fill" in str(exc) else "viscosity_pa_s", str(exc)) from None
        kw: dict[str, Any] = {}
        rgba = w.numbers(t, "rgba", (4,), default=())
        if rgba:
            kw["rgba"] = rgba
        try:
            spec = ObjectSpec(
                name, w.number(t, "size_mm", required=True), w.number(t, "mass_g", required=True), hardness,
                w.flag(t, "trained", False), tuple(parts), stiffness_n_per_m=stiffness,
                friction=w.number(t, "friction", required=True), damage=damage, liquid=liquid,
                damping_ratio=w.number(t, "damping_ratio", 1.0),
                core_strain=w.number(t, "core_strain", 0.0),
                grasp_height=w.number(t, "grasp_height_mm", 0.0) * 1e-3,
                irregular=w.flag(t, "irregular", False), notes=w.text(t, "notes", ""), **kw)
        except ValueError as exc:
            f = _field_of(exc)
            raise w.err({"grasp_height": "grasp_height_mm"}.get(f, f or "(object)"), str(exc)) from None
        out.append(spec)
    return out


def load_objects_file(path: str | Path) -> list[Any]:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(str(p), "(file)", f"cannot read: {exc.strerror or exc}") from None
    return parse_objects(text, str(p))


def register_objects_file(path: str | Path) -> list[str]:
    """Load the file and add its objects to sim.objects.OBJECTS (this process); returns their names. A name
    of a built-in object is refused; registering the same file again is a no-op."""
    specs = load_objects_file(path)
    for s in specs:
        if s.name in BUILTIN_OBJECTS:
            raise ConfigError(str(path), f"object {s.name}.name", "is a built-in object's name",
                              "a new name (the built-in ones: " + ", ".join(BUILTIN_OBJECTS) + ")")
        old = OBJECTS.get(s.name)
        if old is not None and old != s:
            raise ConfigError(str(path), f"object {s.name}.name", "already defined differently")
    for s in specs:
        OBJECTS[s.name] = s
    return [s.name for s in specs]
