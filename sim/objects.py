"""The nine objects of the paper's unimanual pick-and-place (DESIGN.md 7), and how an object becomes a MuJoCo
body (MjSpec).

Sizes, masses and hardness classes are the paper's table. Size is the width the gripper closes on. Shapes are
approximated from primitives; the inconsistent-shape objects (canele, plastic bell pepper, honey bottle) are
compounds whose width depends on where the fingers land. The physical values (stiffness at a finger, friction
against the OMX's hard-plastic fingers, damage limits, liquids) are derived in docs/physics.md from material
data and mechanics; each entry's `notes` names the derivation. They were fixed before any experiment ran on
them and are not adjusted to outcomes.

What MuJoCo makes of those values (contact parameters, the incompressible core, sloshing) is in
sim.object_spec.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim.object_spec import HARDNESS_CLASSES, Damage, Liquid, ObjectSpec, Part


def _ring(n: int, radius: float, z: float, kind: str, size: tuple[float, ...], mass_fraction: float,
          phase: float = 0.0) -> tuple[Part, ...]:
    """n parts evenly around a circle: the flutes of a canele, the lobes of a pepper."""
    return tuple(
        Part(kind, size, (radius * math.cos(a), radius * math.sin(a), z), mass_fraction / n)
        for a in (phase + 2 * math.pi * i / n for i in range(n))
    )


def _sphere(d_mm: float) -> tuple[Part, ...]:
    r = d_mm * 5e-4
    return (Part("sphere", (r,), (0.0, 0.0, r), 1.0),)


# Shared material values (docs/physics.md has the sources):
FOAM_CRUSH = 0.5  # elastic foam squeezed past half its width is flattened (compression-set tests use 50 %)
MU_FOAM, MU_FIRM_FOAM, MU_PLASTIC, MU_GLASSY, MU_WAXY = 0.9, 0.7, 0.35, 0.3, 0.4

OBJECTS: dict[str, ObjectSpec] = {
    o.name: o
    for o in (
        ObjectSpec(
            "foam_ball", 40, 3, "high", True, _sphere(40),
            stiffness_n_per_m=10_000, friction=MU_FIRM_FOAM, damage=Damage(crush_strain=FOAM_CRUSH),
            rgba=(0.95, 0.85, 0.2, 1),
            notes="firm closed-cell foam (90 kg/m3, E ~ 1 MPa): Hertz sphere-on-flat linearized at 5 N",
        ),
        ObjectSpec(
            "softball", 66, 30, "very_low", True, _sphere(66),
            stiffness_n_per_m=500, friction=MU_FOAM, damage=Damage(crush_strain=FOAM_CRUSH),
            rgba=(0.95, 0.95, 0.9, 1),
            notes="soft PU foam toy (E ~ 20 kPa): Hertz linearized at 2 N",
        ),
        ObjectSpec(
            "table_tennis_ball", 40, 2, "very_high", False, _sphere(40),
            stiffness_n_per_m=26_000, friction=MU_PLASTIC, damage=Damage(break_force_n=16.0),
            rgba=(1.0, 0.55, 0.1, 1),
            notes="thin plastic shell, wall 0.3 mm from 2 g, E 2.4 GPa: Reissner point-load stiffness "
                  "4Et^2/(R sqrt(3(1-v^2))); dents (a dimple forms and stays) at about 2*K*t",
        ),
        ObjectSpec(
            "eye_cream", 40, 24, "very_high", False,
            (
                Part("cylinder", (0.020, 0.016), (0.0, 0.0, 0.016), 0.35, (0.9, 0.9, 0.95, 1)),
                Part("cylinder", (0.013, 0.008), (0.004, 0.0, 0.010), 0.55, (0.85, 0.8, 0.7, 1)),  # cream
                Part("cylinder", (0.019, 0.004), (0.0, 0.0, 0.036), 0.10, (0.7, 0.6, 0.9, 1)),  # lid
            ),
            stiffness_n_per_m=300_000, friction=MU_GLASSY,
            liquid=Liquid(part=1, viscosity_pa_s=20.0, density_kg_m3=1000.0),
            notes="thick-walled glossy jar: stiffness is the Hertz contact of a hard finger on it (hundreds "
                  "of kN/m); no damage within the gripper's force; cream sitting low and to one side",
        ),
        ObjectSpec(
            "canele", 50, 86, "low", False,
            (
                Part("cylinder", (0.021, 0.022), (0.0, 0.0, 0.022), 0.80, (0.55, 0.3, 0.1, 1)),
                *_ring(8, 0.021, 0.022, "capsule", (0.004, 0.016), 0.20),
            ),
            stiffness_n_per_m=2_500, friction=MU_WAXY, damage=Damage(crush_strain=0.15),
            rgba=(0.5, 0.27, 0.08, 1), irregular=True, grasp_height=0.024,
            notes="pastry: custard crumb under a caramelized, beeswax-glazed crust; crushed (the crust "
                  "caves in) past 15 % of its width; fluted: the width depends on the approach angle",
        ),
        ObjectSpec(
            "soccer_ball", 61, 21, "low", False, _sphere(61),
            stiffness_n_per_m=1_500, friction=MU_FOAM, damage=Damage(crush_strain=FOAM_CRUSH),
            rgba=(0.95, 0.95, 0.95, 1),
            notes="PU foam toy ball with a skin (E ~ 60 kPa): Hertz linearized at 3 N",
        ),
        ObjectSpec(
            "honey_bottle", 40, 79, "very_high", False,
            (
                Part("cylinder", (0.018, 0.012), (0.0, 0.0, 0.012), 0.25, (0.95, 0.7, 0.1, 1)),  # flat base
                Part("ellipsoid", (0.020, 0.017, 0.020), (0.0, 0.0, 0.030), 0.25, (0.95, 0.7, 0.1, 1)),
                Part("cylinder", (0.011, 0.010), (0.003, 0.002, 0.013), 0.40, (0.9, 0.6, 0.05, 1)),  # honey
                Part("sphere", (0.012,), (0.0, 0.0, 0.050), 0.06, (0.95, 0.7, 0.1, 1)),  # head
                Part("cylinder", (0.007, 0.004), (0.0, 0.0, 0.064), 0.04, (0.9, 0.2, 0.2, 1)),  # cap
            ),
            stiffness_n_per_m=40_000, friction=MU_PLASTIC,
            liquid=Liquid(part=2, viscosity_pa_s=7.0, density_kg_m3=1420.0),
            irregular=True, grasp_height=0.030,
            notes="bear-shaped PET squeeze bottle, full: the incompressible honey stiffens the wall; oval "
                  "body (36-40 mm by yaw), small head, heavy liquid low",
        ),
        ObjectSpec(
            "bell_pepper", 49, 15, "very_high", False,
            (
                *_ring(4, 0.009, 0.016, "sphere", (0.0155,), 0.85, phase=0.3),
                Part("capsule", (0.003, 0.006), (0.0, 0.0, 0.036), 0.15, (0.2, 0.6, 0.2, 1)),  # stem
            ),
            stiffness_n_per_m=60_000, friction=MU_PLASTIC, damage=Damage(break_force_n=84.0),
            rgba=(0.85, 0.1, 0.1, 1), irregular=True, grasp_height=0.017,
            notes="hollow rigid toy (PP, wall ~0.7 mm): Reissner shell stiffness, dents at 2*K*t (beyond "
                  "what the gripper can push); four lobes: contact points change with the approach angle",
        ),
        ObjectSpec(
            "glue_jar", 45, 63, "medium", False,
            (
                Part("cylinder", (0.0225, 0.025), (0.0, 0.0, 0.025), 0.45, (0.9, 0.9, 0.9, 1)),
                Part("cylinder", (0.016, 0.010), (0.0, 0.003, 0.012), 0.45, (0.8, 0.8, 0.6, 1)),  # glue
                Part("cylinder", (0.020, 0.005), (0.0, 0.0, 0.055), 0.10, (0.2, 0.4, 0.9, 1)),  # lid
            ),
            stiffness_n_per_m=5_000, friction=MU_PLASTIC,
            liquid=Liquid(part=1, viscosity_pa_s=4.0, density_kg_m3=1100.0),
            grasp_height=0.028,
            notes="squeezable PE jar, part full of PVA glue: the wall ovalizes (ring bending) until the "
                  "glue takes the load",
        ),
    )
}
TRAINING_OBJECTS = ("foam_ball", "softball")

_GEOM_TYPES = {
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
}
OBJECT_PRIORITY = 2  # above the finger pads' and the table's: the object's own contact values decide
SLOSH_TRAVEL = 0.5  # of the liquid's radius: how far its sloshing mass may swing from the centre


def get_object(name: str) -> ObjectSpec:
    try:
        return OBJECTS[name]
    except KeyError:
        raise ValueError(f"unknown object '{name}' (allowed: {', '.join(OBJECTS)})") from None


PALM_CLEARANCE = 0.042  # m from the grip point (0.126 m past joint 4) up to the gripper housing, hand down


def grasp_height(obj: ObjectSpec) -> float:
    """Height of the finger centre above the table for a grasp of this object: its own grip height (or its
    first part's centre), raised where a tall object would otherwise hit the gripper housing."""
    z = obj.grasp_height if obj.grasp_height > 0 else obj.parts[0].pos[2]
    return max(z, obj.height - PALM_CLEARANCE)


def add_object(spec: mujoco.MjSpec, obj: ObjectSpec, pos: tuple[float, float, float], yaw: float = 0.0,
               body_name: str = "object", timestep: float = 1e-3) -> mujoco.MjsBody:
    """Add `obj` as a free body named `body_name` whose bottom centre is at `pos` (world frame). Parts
    enclosed by another (the liquid in a jar) only carry mass (contype 0), so the contact surface is the
    shell's; a liquid part's sloshing share sits on a child body `<body_name>_slosh` with two horizontal
    spring-damper slides."""
    solref, solimp = obj.contact_parameters(timestep, contact_mobility(obj))
    return _build_body(spec, obj, pos, yaw, body_name, solref, solimp)


def _build_body(spec: mujoco.MjSpec, obj: ObjectSpec, pos: tuple[float, float, float], yaw: float,
                body_name: str, solref: list[float], solimp: list[float]) -> mujoco.MjsBody:
    quat = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
    body = spec.worldbody.add_body(name=body_name, pos=list(pos), quat=quat)
    body.add_freejoint(name=f"{body_name}_free")
    friction = obj.friction_coefficients()
    for i, part in enumerate(obj.parts):
        inner = _is_inner(obj, part)
        mass = max(obj.mass * part.mass_fraction, 1e-5)
        if obj.liquid is not None and obj.liquid.part == i:
            mass = _add_liquid(body, obj, part, mass, body_name)
        size = list(part.size) + [0.0] * (3 - len(part.size))
        g = body.add_geom(
            name=f"{body_name}_g{i}",
            type=_GEOM_TYPES[part.kind],
            size=size,
            pos=list(part.pos),
            mass=mass,
            rgba=list(part.rgba or obj.rgba),
        )
        if inner:
            g.contype, g.conaffinity, g.group = 0, 0, 3
        else:
            g.condim = 4  # sliding + torsional friction: a grasp must resist the object spinning out
            g.friction = friction
            g.solref = solref
            g.solimp = solimp
            g.priority = OBJECT_PRIORITY
    return body


def contact_mobility(obj: ObjectSpec, directions: int = 8) -> float:
    """Inverse effective mass (1/kg) of the free object at the point where a finger squeezes it (its surface
    at grasp height, pushed horizontally toward its axis), averaged over the approach direction: 1/m plus
    what the push turns the object by, J M^-1 J^T. MuJoCo scales a contact's softness by exactly this, so the
    stiffness at the fingers needs it (sim.object_spec.ObjectSpec.contact_parameters)."""
    spec = mujoco.MjSpec()
    spec.option.gravity = [0, 0, 0]
    _build_body(spec, obj, (0.0, 0.0, 0.0), 0.0, "object", [0.02, 1.0], [0.9, 0.95, 0.001, 0.5, 2.0])
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    body = m.body("object").id
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    z = grasp_height(obj)
    total = 0.0
    for k in range(directions):
        a = math.pi * k / directions
        u = np.array([math.cos(a), math.sin(a), 0.0])
        point = np.r_[0.5 * obj.width * u[:2], z]
        mujoco.mj_jac(m, d, jacp, jacr, point, body)
        jn = u @ jacp  # [nv]
        x = np.zeros(m.nv)
        mujoco.mj_solveM(m, d, x.reshape(1, -1), jn.reshape(1, -1))
        total += float(jn @ x)
    return total / directions


def _add_liquid(body: mujoco.MjsBody, obj: ObjectSpec, part: Part, mass: float, body_name: str) -> float:
    """Put the sloshing share of a liquid part on its own sprung body; return the mass that stays rigid."""
    assert obj.liquid is not None
    w, share, zeta = obj.liquid.mode(part)
    slosh_mass = mass * share
    travel = SLOSH_TRAVEL * part.radius
    sb = body.add_body(name=f"{body_name}_slosh", pos=list(part.pos))
    for axis, name in (((1, 0, 0), "x"), ((0, 1, 0), "y")):
        j = sb.add_joint(name=f"{body_name}_slosh_{name}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=list(axis))
        j.stiffness = [slosh_mass * w * w, 0, 0]
        j.damping = [2.0 * zeta * slosh_mass * w, 0, 0]
        j.range = [-travel, travel]
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    g = sb.add_geom(name=f"{body_name}_slosh_g", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                    size=[0.5 * part.radius, 0, 0], mass=slosh_mass, rgba=[0.9, 0.6, 0.1, 0.5])
    g.contype, g.conaffinity, g.group = 0, 0, 3
    return mass - slosh_mass


def _is_inner(obj: ObjectSpec, part: Part) -> bool:
    """Parts enclosed by another part (the liquid inside a jar) carry mass but take no contacts."""
    for other in obj.parts:
        if other is part:
            continue
        if _encloses(other, part):
            return True
    return False


def _encloses(outer: Part, inner: Part) -> bool:
    if outer.kind not in ("cylinder", "ellipsoid") or inner.kind != "cylinder":
        return False
    dx = math.hypot(inner.pos[0] - outer.pos[0], inner.pos[1] - outer.pos[1])
    r_out = outer.size[0] if outer.kind == "cylinder" else min(outer.size[0], outer.size[1])
    h_out = outer.size[1] if outer.kind == "cylinder" else outer.size[2]
    return dx + inner.size[0] <= r_out and abs(inner.pos[2] - outer.pos[2]) + inner.size[1] <= h_out + 1e-9


def object_pose(data: mujoco.MjData, model: mujoco.MjModel, body_name: str = "object") -> np.ndarray:
    """Position (3) of the object's body origin, its bottom centre when upright."""
    return data.xpos[model.body(body_name).id].copy()


__all__ = ["HARDNESS_CLASSES", "OBJECTS", "TRAINING_OBJECTS", "Damage", "Liquid", "ObjectSpec", "Part",
           "add_object", "get_object", "grasp_height", "object_pose"]
