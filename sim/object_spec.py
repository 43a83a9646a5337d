"""What an object is to the simulation: its shape, and the physical properties that make force matter
(DESIGN.md 7): contact stiffness, friction against the fingers, a damage limit, sloshing liquid.

An ObjectSpec holds physical values (N/m, N, a strain, a friction coefficient, Hz); how they become MuJoCo
contact parameters is here too, so a file-defined object and a built-in one go through the same rules.

Contact model. MuJoCo's soft contact at penetration r obeys r'' = (1-d)*a0 - d*b*r' - d*k*d*r (impedance
d, reference stiffness k and damping b, a0 the unconstrained acceleration), so under a steady squeeze f it
settles at r = (1-d) * f / (d^2 * k * m_eff): a spring of stiffness K = d^2 * k * m_eff / (1-d) between the
finger and the object, with m_eff the contact's effective mass (about the object's). The contact's own mode
rings at w_c = d*sqrt(k), which a step of dt keeps stable only up to about 1/(2 dt). So, for a target K:
- soft objects take the impedance d0 = 0.9 (friction stays stiff: a lower d lets a held object creep) and the
  k that gives K;
- hard, light objects would need w_c above the limit at d0 = 0.9: they take w_c at the limit and the higher
  impedance that gives K (up to 0.99), which is how a 2 g table-tennis ball gets 26 kN/m at a 1 ms step.
Past the crush deformation the impedance rises to 0.9999 (solimp width = the core depth): the incompressible
core, so fingers can never pass through an object, whatever the force.

Damage, checked every tick by sim.tasks.grasp_physics: a fragile object breaks when the normal force of one
body on it (a finger, the table) exceeds `break_force_n`; a soft one is crushed when the fingers compress it
by more than `crush_strain` of its width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

HARDNESS_CLASSES = ("very_low", "low", "medium", "high", "very_high")
PART_KINDS = ("sphere", "cylinder", "capsule", "box", "ellipsoid")

SOFT_IMPEDANCE = 0.9  # d0 of soft contacts
MAX_IMPEDANCE = 0.99  # the stiffest d0 a hard contact takes before the core
CORE_IMPEDANCE = 0.9999  # MuJoCo's maximum: at the core the contact is as hard as the solver allows
CORE_MIDPOINT, CORE_POWER = 0.9, 4.0  # solimp shape: within 10 % of linear up to half the core depth
FINGER_EFFECTIVE_MASS = 5.0  # kg: each OMX finger's share of the gripper motor's reflected inertia
ROLLING_FRICTION = 1e-4  # m: rolling resistance length of a small object on a hard surface
GRIP_FORCE_REF = 5.0  # N: the finger force at which stiffness is linearized and the contact patch estimated


@dataclass(frozen=True)
class Part:
    """One primitive of an object, in the object's frame (origin at the bottom centre, on the table)."""

    kind: str  # one of PART_KINDS
    size: tuple[float, ...]  # MuJoCo geom size (m): radius; radius, half-height; half-extents
    pos: tuple[float, float, float]
    mass_fraction: float
    rgba: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.kind not in PART_KINDS:
            raise ValueError(f"part kind {self.kind!r} (allowed: {', '.join(PART_KINDS)})")
        if not self.size or any(not (s > 0) for s in self.size):
            raise ValueError(f"part size {self.size}: every entry must be > 0 (m)")
        if not 0.0 <= self.mass_fraction <= 1.0:
            raise ValueError(f"part mass_fraction {self.mass_fraction}: must be in [0, 1]")

    @property
    def half_height(self) -> float:
        if self.kind == "sphere":
            return self.size[0]
        if self.kind in ("cylinder", "capsule"):
            return self.size[1] + (self.size[0] if self.kind == "capsule" else 0.0)
        return self.size[2]

    @property
    def radius(self) -> float:
        """Horizontal radius (m): the free surface of a liquid held in this part."""
        if self.kind in ("box", "ellipsoid"):
            return min(self.size[0], self.size[1])
        return self.size[0]


@dataclass(frozen=True)
class Damage:
    """When force destroys the object; None: nothing the gripper can do harms it."""

    break_force_n: float | None = None  # peak normal force of one body on the object (fragile shells)
    crush_strain: float | None = None  # compression between the fingers / width (soft bodies)

    def __post_init__(self) -> None:
        if self.break_force_n is not None and not self.break_force_n > 0:
            raise ValueError(f"damage break_force_n {self.break_force_n}: must be > 0 (N)")
        if self.crush_strain is not None and not 0.0 < self.crush_strain < 1.0:
            raise ValueError(f"damage crush_strain {self.crush_strain}: must be in (0, 1)")


@dataclass(frozen=True)
class Liquid:
    """A liquid held in one part of a container: its first lateral sloshing mode as a damped mass on two
    horizontal springs (the rest of the liquid moves with the container). Frequency and mass share come from
    the free surface (potential flow in an upright cylinder, Abramson 1966, NASA SP-106):
        w^2 = (g*xi/R) * tanh(xi*h/R),  m1/m = 2R/(xi*(xi^2 - 1)*h) * tanh(xi*h/R),  xi = 1.841;
    damping from the viscous boundary layer (Stokes), zeta = 0.83*sqrt(nu / sqrt(g*R^3)), capped at 1: a
    liquid as thick as honey does not ring, it lags."""

    part: int  # index of the part that holds it (its mass_fraction is the liquid's share of the object)
    viscosity_pa_s: float
    density_kg_m3: float
    fill: float = 1.0  # filled height / the part's height

    def __post_init__(self) -> None:
        if not self.viscosity_pa_s > 0 or not self.density_kg_m3 > 0:
            raise ValueError("liquid viscosity_pa_s and density_kg_m3 must be > 0")
        if not 0.0 < self.fill <= 1.0:
            raise ValueError(f"liquid fill {self.fill}: must be in (0, 1]")

    def mode(self, part: Part, g: float = 9.81) -> tuple[float, float, float]:
        """(angular frequency rad/s, sloshing share of the liquid mass, damping ratio)."""
        xi = 1.841
        r = part.radius
        h = 2.0 * part.half_height * self.fill
        t = math.tanh(xi * h / r)
        w = math.sqrt(g * xi / r * t)
        share = 2.0 * r / (xi * (xi * xi - 1.0) * h) * t
        nu = self.viscosity_pa_s / self.density_kg_m3
        zeta = min(1.0, 0.83 * math.sqrt(nu / math.sqrt(g * r**3)))
        return w, min(share, 1.0), zeta


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    size_mm: float  # the width the gripper closes on
    mass_g: float
    hardness: str  # the paper's class, one of HARDNESS_CLASSES
    trained: bool  # in the paper's training data
    parts: tuple[Part, ...]
    stiffness_n_per_m: float  # contact stiffness at one finger, linearized at a few N (docs/physics.md)
    friction: float  # sliding friction coefficient against the OMX's hard-plastic fingers
    damage: Damage = field(default_factory=Damage)
    liquid: Liquid | None = None
    damping_ratio: float = 1.0  # of the contact mode: 1 = no ringing (a bouncy hard contact is not stable)
    core_strain: float = 0.0  # compression at which the core is reached; 0 = from the damage limit
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)
    grasp_height: float = 0.0  # height above the table of the best grip (m); 0 = the part centre
    irregular: bool = False
    notes: str = ""

    def __post_init__(self) -> None:
        def bad(name: str, value: object, allowed: str) -> None:
            raise ValueError(f"object {self.name!r}: {name} = {value!r} ({allowed})")

        if self.hardness not in HARDNESS_CLASSES:
            bad("hardness", self.hardness, "allowed: " + ", ".join(HARDNESS_CLASSES))
        if not 5.0 <= self.size_mm <= 75.0:
            bad("size_mm", self.size_mm, "the OMX gripper opens 17-75 mm: 5..75")
        if not 0.0 < self.mass_g <= 500.0:
            bad("mass_g", self.mass_g, "the OMX payload is 500 g: (0, 500]")
        if not self.parts:
            bad("parts", self.parts, "at least one part")
        if not self.stiffness_n_per_m > 0:
            bad("stiffness_n_per_m", self.stiffness_n_per_m, "must be > 0")
        if not 0.0 < self.friction <= 3.0:
            bad("friction", self.friction, "a sliding friction coefficient in (0, 3]")
        if not 0.05 <= self.damping_ratio <= 5.0:
            bad("damping_ratio", self.damping_ratio, "in [0.05, 5]")
        if not 0.0 <= self.core_strain < 1.0:
            bad("core_strain", self.core_strain, "in [0, 1)")
        total = sum(p.mass_fraction for p in self.parts)
        if abs(total - 1.0) > 1e-6:
            bad("parts", f"mass fractions summing to {total:.4f}", "they must sum to 1")
        if self.liquid is not None and not 0 <= self.liquid.part < len(self.parts):
            bad("liquid.part", self.liquid.part, f"an index into the {len(self.parts)} parts")

    # ---------------------------------------------------------------------------------------- geometry
    @property
    def mass(self) -> float:
        return self.mass_g * 1e-3

    @property
    def width(self) -> float:
        return self.size_mm * 1e-3

    @property
    def height(self) -> float:
        """Top of the object above the table (m)."""
        return max(p.pos[2] + p.half_height for p in self.parts)

    # ---------------------------------------------------------------------------------------- contact
    @property
    def core_depth(self) -> float:
        """Penetration of one contact (m) at which the impedance saturates: half the core compression."""
        strain = self.core_strain
        if strain <= 0.0:
            c = self.damage.crush_strain
            if c is not None:
                strain = min(0.95, 1.2 * c)
            elif self.damage.break_force_n is not None:
                strain = min(0.5, 3.0 * self.damage.break_force_n / self.stiffness_n_per_m / self.width)
            else:
                strain = 0.1
        return 0.5 * strain * self.width

    def contact_parameters(self, timestep: float = 1e-3,
                           object_mobility: float | None = None) -> tuple[list[float], list[float]]:
        """MuJoCo (solref, solimp) giving this object's stiffness at one finger (see the module doc). solref
        is in MuJoCo's direct form (-stiffness, -damping), which MuJoCo divides by dmax^2 and dmax.

        `object_mobility` (1/kg) is the object's inverse effective mass at the fingers' contact point along
        the squeeze (sim.objects.contact_mobility: it grows where the grip is off the centre of mass, as the
        contact can then turn the object); default: a point at the centre of mass, 1/m."""
        mobility = (1.0 / self.mass) if object_mobility is None else object_mobility
        m_eff = 1.0 / (mobility + 1.0 / FINGER_EFFECTIVE_MASS)
        stiff = self.stiffness_n_per_m
        w_max = 1.0 / (2.0 * timestep)
        d0 = SOFT_IMPEDANCE
        w_c = math.sqrt(stiff * (1.0 - d0) / (d0 * m_eff))
        if w_c > w_max:  # too stiff for the step at d0: keep the mode at the limit, raise the impedance
            w_c = w_max
            d0 = min(MAX_IMPEDANCE, stiff / (stiff + w_c * w_c * m_eff))
        # r' = -b*r' - k*d*r with d ~ d0: the mode w_c = sqrt(k_eff*d0), critically damped at ratio 1
        k_eff = w_c * w_c / d0
        b_eff = 2.0 * self.damping_ratio * w_c
        dmax = CORE_IMPEDANCE
        solref = [-k_eff * dmax * dmax, -b_eff * dmax]
        solimp = [d0, dmax, self.core_depth, CORE_MIDPOINT, CORE_POWER]
        return solref, solimp

    def friction_coefficients(self) -> list[float]:
        """MuJoCo condim-4 friction (sliding, torsional, rolling). Torsional: (2/3)*mu*a, the spin resistance
        of a contact patch of radius a = sqrt(R*delta) at GRIP_FORCE_REF (Hertz)."""
        radius = 0.5 * self.width
        delta = GRIP_FORCE_REF / self.stiffness_n_per_m
        patch = math.sqrt(radius * min(delta, radius))
        return [self.friction, 2.0 / 3.0 * self.friction * patch, ROLLING_FRICTION]


__all__ = ["HARDNESS_CLASSES", "PART_KINDS", "Damage", "Liquid", "ObjectSpec", "Part"]
