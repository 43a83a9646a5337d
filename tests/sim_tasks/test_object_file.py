"""Objects defined in TOML (sim.object_file, `biact experiment unimanual --objects-file`): a file-defined twin
of a built-in object is the same object to the simulation (the same contact parameters, the same episode, tick
for tick), and every malformed or impossible field is an error naming the file, the object and the field."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError
from sim.object_file import BUILTIN_OBJECTS, class_stiffness, parse_objects, register_objects_file
from sim.objects import OBJECTS

GLUE_TWIN = """
[[object]]
name = "glue_jar_twin"
size_mm = 45
mass_g = 63
hardness = "medium"
stiffness_n_per_m = 5000
friction = 0.35
grasp_height_mm = 28
notes = "the built-in glue jar, written out"

[[object.part]]
kind = "cylinder"
size_mm = [22.5, 25.0]
pos_mm = [0.0, 0.0, 25.0]
mass_fraction = 0.45
rgba = [0.9, 0.9, 0.9, 1.0]

[[object.part]]
kind = "cylinder"
size_mm = [16.0, 10.0]
pos_mm = [0.0, 3.0, 12.0]
mass_fraction = 0.45
rgba = [0.8, 0.8, 0.6, 1.0]

[[object.part]]
kind = "cylinder"
size_mm = [20.0, 5.0]
pos_mm = [0.0, 0.0, 55.0]
mass_fraction = 0.10
rgba = [0.2, 0.4, 0.9, 1.0]

[object.liquid]
part = 1
viscosity_pa_s = 4.0
density_kg_m3 = 1100.0
"""


def test_the_twin_has_the_built_in_objects_values():
    twin = parse_objects(GLUE_TWIN, "twin.toml")[0]
    glue = BUILTIN_OBJECTS["glue_jar"]
    for field in ("size_mm", "mass_g", "hardness", "stiffness_n_per_m", "friction", "damage", "liquid",
                  "grasp_height", "damping_ratio", "core_strain"):
        a, b = getattr(twin, field), getattr(glue, field)
        assert (a == pytest.approx(b)) if isinstance(b, float) else a == b, field
    for a, b in zip(twin.parts, glue.parts, strict=True):
        assert a.kind == b.kind and np.allclose(a.size, b.size) and np.allclose(a.pos, b.pos)
        assert a.mass_fraction == pytest.approx(b.mass_fraction)
    for a, b in zip(twin.contact_parameters(), glue.contact_parameters(), strict=True):
        assert a == pytest.approx(b)
    assert twin.friction_coefficients() == pytest.approx(glue.friction_coefficients())


def test_a_file_defined_object_behaves_like_its_built_in_twin(tmp_path):
    """The same scripted teleop episode (seed 3) with the built-in glue jar and with its TOML twin: the same
    follower trajectory and the same outcome."""
    from biact.experiments.sim_session import SimSession, sim_rig_config

    path = tmp_path / "twin.toml"
    path.write_text(GLUE_TWIN)
    assert register_objects_file(path) == ["glue_jar_twin"]
    assert register_objects_file(path) == ["glue_jar_twin"]  # registering the same file again: a no-op
    runs = {}
    for name in ("glue_jar", "glue_jar_twin"):
        s = SimSession(sim_rig_config("omx", "pick_place", "main", pace="realtime"), object_name=name)
        try:
            runs[name] = s.teleop_episode("twin", 3, max_s=4.0, record=True)
        finally:
            s.close()
    a, b = runs["glue_jar"], runs["glue_jar_twin"]
    assert a.stages == b.stages
    np.testing.assert_allclose(a.data.follower["pos"], b.data.follower["pos"], atol=1e-9)
    np.testing.assert_allclose(a.data.follower["tau"], b.data.follower["tau"], atol=1e-9)
    OBJECTS.pop("glue_jar_twin", None)


def _one(body: str) -> str:
    """One sphere object; `body` adds top-level lines (and tables), replacing a default of the same key."""
    defaults = {"size_mm": "40", "mass_g": "20", "friction": "0.5"}
    top = body.split("[", 1)[0]
    given = {line.split("=", 1)[0].strip() for line in top.splitlines() if "=" in line}
    kept = "\n".join(f"{k} = {v}" for k, v in defaults.items() if k not in given)
    return f"""
[[object]]
name = "thing"
{kept}
{body}
[[object.part]]
kind = "sphere"
size_mm = [20.0]
pos_mm = [0.0, 0.0, 20.0]
mass_fraction = 1.0
"""


@pytest.mark.parametrize(("body", "field"), [
    ('hardness = "squishy"', r"object\[0\] \(thing\)\.hardness"),
    ('hardness = "low"\ncolour = "red"', r"object\[0\] \(thing\)\.colour.*unknown field"),
    ('hardness = "low"\nmass_g = -3', r"mass_g"),
    ('hardness = "low"\nsize_mm = 90', r"size_mm"),
    ('hardness = "low"\nfriction = "high"', r"friction.*a finite number"),
    ("stiffness_n_per_m = -5", r"stiffness_n_per_m"),
    ('hardness = "low"\n[object.damage]\ncrush_strain = 1.5', r"damage\.crush_strain"),
    ('hardness = "low"\n[object.damage]\nbreak = 3', r"damage\.break.*unknown field"),
    ('hardness = "low"\n[object.liquid]\npart = 4\nviscosity_pa_s = 1\ndensity_kg_m3 = 1000',
     r"liquid\.part"),
    ("", r"hardness.*give a hardness class or stiffness"),
])
def test_bad_fields_are_named(body: str, field: str):
    with pytest.raises(ConfigError, match=field) as e:
        parse_objects(_one(body), "objs.toml")
    assert str(e.value).startswith("objs.toml:")


def test_bad_parts_and_names_are_named():
    text = _one('hardness = "low"').replace('kind = "sphere"', 'kind = "cone"')
    with pytest.raises(ConfigError, match=r"part\[0\]\.kind"):
        parse_objects(text, "f.toml")
    text = _one('hardness = "low"').replace("size_mm = [20.0]", "size_mm = [0.0]")
    with pytest.raises(ConfigError, match=r"part\[0\]\.size_mm"):
        parse_objects(text, "f.toml")
    text = _one('hardness = "low"').replace("mass_fraction = 1.0", "mass_fraction = 0.5")
    with pytest.raises(ConfigError, match=r"parts.*sum to 1"):
        parse_objects(text, "f.toml")
    with pytest.raises(ConfigError, match=r"name"):
        parse_objects(_one('hardness = "low"').replace('"thing"', '"Thing!"'), "f.toml")
    with pytest.raises(ConfigError, match=r"\(syntax\)"):
        parse_objects("[[object]\nname=", "f.toml")


def test_a_built_in_name_is_refused(tmp_path):
    p = tmp_path / "o.toml"
    p.write_text(_one('hardness = "low"').replace('"thing"', '"glue_jar"'))
    with pytest.raises(ConfigError, match="built-in"):
        register_objects_file(p)


def test_hardness_and_stiffness_fill_each_other_in():
    classes = class_stiffness()
    assert list(classes) and classes["very_low"] < classes["medium"] < classes["very_high"]
    only_class = parse_objects(_one('hardness = "medium"'), "f.toml")[0]
    assert only_class.stiffness_n_per_m == pytest.approx(classes["medium"])
    only_stiff = parse_objects(_one("stiffness_n_per_m = 600"), "f.toml")[0]
    assert only_stiff.hardness == "very_low"
