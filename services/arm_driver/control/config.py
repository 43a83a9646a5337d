"""Robot config for the controller: per-joint gains, limits and the identified plant terms, loaded from TOML.

A robot's own config is found by name (common.robots: `common/robots/<robot>.toml`, for example omx); a
deployment may point at its own copy by path. Layout:

    [robot]      name, joints (motor order), blend_s, dt_max, compensation ("parametric" | "model"),
                 estop_damping, vel_limit_damping
    [walls]      margin (rad inside each limit where the soft wall starts), kp (N*m/rad), kd (N*m*s/rad),
                 brake (fraction of the motor's deceleration the braking envelope counts on), brake_band
                 (rad/s over the envelope at which braking is full), reserve (rad inside the limit where the
                 envelope aims to stop), coupled (groups of joints on parallel
                 axes, e.g. [["j2", "j3", "j4"]]: a joint braking at its limit fades its group's pushes
                 that would carry it on); see control/limits.py
    [joints.<name>]  one table per joint with the JointGains fields below
    [gravity]    chain (pitch joints, base first), cos, sin, offset: the parametric gravity model
                 tau_j = sum_{k in chain, k >= j} cos[k]*cos(phi_k) + sin[k]*sin(phi_k),
                 phi_k = sum_{i in chain, i <= k} q_i
    [[keepout]]  self-collision keep-out planes, any number (none: no keep-out): name, a (an inline table
                 joint -> coefficient), b (rad): the allowed side is sum_j a[j]*q_j <= b. The limiter holds
                 each plane as it holds a joint limit (control/limits.py) and the chunk gate rejects positions
                 past one (safety.py); `biact sim self-collision` checks them against the arm's model.

Every error names the file, the field and what is allowed (common.errors.ConfigError).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from common.robots import robot_config_path

COMPENSATIONS = ("parametric", "model")


@dataclass
class JointGains:
    """Gains and plant terms of one joint. Units: rad, rad/s, N*m, A, at the output shaft (motor space)."""

    kp: float = 400.0  # position gain of the 4ch law, (rad/s)^2 (= omega^2)
    kd: float = 40.0  # velocity gain, 1/s (= 2*zeta*omega)
    kf: float = 1.0  # force gain of the 4ch law (dimensionless)
    g_v: float = 200.0  # pseudo-differentiation cutoff, rad/s
    g_dob: float = 50.0  # DOB cutoff, rad/s
    g_rfob: float = 50.0  # RFOB cutoff, rad/s
    j_n: float = 0.02  # nominal inertia, kg*m^2
    k_t: float = 1.78  # torque constant, N*m/A
    fc: float = 0.0  # Coulomb friction, N*m
    fv: float = 0.0  # viscous friction, N*m*s/rad
    friction_eps: float = 0.05  # rad/s, width of the smooth sign in the Coulomb model
    current_limit: float = 2.0  # A
    vel_limit: float = 3.0  # rad/s; past it a damping torque pushes back
    pos_min: float = -math.pi  # rad
    pos_max: float = math.pi  # rad
    hold_kp: float = 400.0  # hold / unilateral position gain, (rad/s)^2
    hold_kd: float = 40.0  # hold / unilateral velocity gain, 1/s
    # Force-first position coupling in autonomous/replay (the bilateral follower law with a predicted leader):
    # inside +-auto_band rad of the reference the position gain is auto_soft * kp, outside it kp again (the
    # force is still tracked; position only bounds it). auto_band 0 is the plain 4ch law. See pair.py.
    auto_band: float = 0.0  # rad
    auto_soft: float = 1.0  # fraction of kp inside the band, in [0, 1]


@dataclass
class WallConfig:
    margin: float = 0.08  # rad inside a limit where the soft wall begins
    kp: float = 20.0  # N*m/rad of penetration
    kd: float = 0.4  # N*m*s/rad while inside the wall
    # Braking envelope (control/limits.py): an approach faster than sqrt(2*a*d) toward a limit d away, with
    # a = brake * K_t * current_limit / J_n, brakes with the full motor torque. brake < 1 leaves room for a
    # real inertia above J_n and for gravity pulling toward the limit.
    brake: float = 0.1  # fraction of the motor's deceleration the envelope counts on, in (0, 1]
    brake_band: float = 0.2  # rad/s over the envelope at which the braking torque is full
    # rad inside the limit where the envelope aims to stop: a joint's coupled neighbours and gravity can still
    # speed it up while it brakes (their own walls brake at full torque too), so the stop keeps a reserve
    reserve: float = 0.0
    # Groups of joints on parallel axes (a pitch chain): one joint's torque reacts on the others (a distal
    # motor pushes its proximal link back, a proximal one leaves the distal link behind), so a joint braking
    # toward its limit fades its group's pushes in its braking direction (control/limits.py)
    coupled: tuple[tuple[str, ...], ...] = ()

    def coupling(self, joints: tuple[str, ...]) -> np.ndarray:
        """[J, J] with 1.0 at (j, k) for two different joints of one coupled group."""
        c = np.zeros((len(joints), len(joints)))
        for group in self.coupled:
            idx = [joints.index(j) for j in group]
            for a in idx:
                for b in idx:
                    if a != b:
                        c[a, b] = 1.0
        return c


@dataclass
class GravityConfig:
    chain: tuple[str, ...] = ()
    cos: tuple[float, ...] = ()
    sin: tuple[float, ...] = ()


@dataclass(frozen=True)
class KeepoutPlane:
    """One self-collision keep-out plane: the allowed side is sum_j a[j] * q_j <= b (motor space, rad)."""

    name: str
    a: tuple[tuple[str, float], ...]  # (joint, coefficient) pairs, in the file's order
    b: float


@dataclass
class RobotConfig:
    name: str
    joints: tuple[str, ...]
    gains: tuple[JointGains, ...]
    walls: WallConfig = field(default_factory=WallConfig)
    gravity: GravityConfig = field(default_factory=GravityConfig)
    keepout: tuple[KeepoutPlane, ...] = ()
    blend_s: float = 0.05  # mode-change blend window, s
    dt_max: float = 0.01  # the filters clamp a measured dt to this (a missed tick never destabilizes them)
    compensation: str = "parametric"
    estop_damping: float = 0.2  # N*m*s/rad of pure damping in estop
    vel_limit_damping: float = 1.0  # N*m*s/rad per rad/s past vel_limit
    source: str = "<memory>"

    @property
    def n(self) -> int:
        return len(self.joints)

    def array(self, name: str) -> np.ndarray:
        """One JointGains field as a float64 [J] array, in joint order."""
        return np.array([getattr(g, name) for g in self.gains], dtype=np.float64)

    def keepout_planes(self) -> tuple[np.ndarray, np.ndarray]:
        """(normals [K, J], offsets [K]) of the keep-out planes scaled to unit normals: the allowed side is
        normals @ q <= offsets, and offsets - normals @ q is the distance (rad) to a plane."""
        normals = np.zeros((len(self.keepout), self.n))
        offsets = np.zeros(len(self.keepout))
        for k, plane in enumerate(self.keepout):
            for joint, coef in plane.a:
                normals[k, self.joints.index(joint)] = coef
            norm = float(np.linalg.norm(normals[k]))
            normals[k] /= norm
            offsets[k] = plane.b / norm
        return normals, offsets

    def gravity_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, c, s) so that phi = q @ A, tau = (c*cos(phi) + s*sin(phi)) @ B is the parametric gravity."""
        n = self.n
        a, b = np.zeros((n, n)), np.zeros((n, n))
        c, s = np.zeros(n), np.zeros(n)
        idx = [self.joints.index(j) for j in self.gravity.chain]
        for pos_k, k in enumerate(idx):
            for i in idx[: pos_k + 1]:
                a[i, k] = 1.0  # phi_k sums the chain joints up to k
                b[k, i] = 1.0  # link k's term loads every chain joint at or before it
            c[k] = self.gravity.cos[pos_k]
            s[k] = self.gravity.sin[pos_k]
        return a, b, c, s


def _typed(file: str, where: str, cls: type, raw: dict) -> object:
    names = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in raw.items():
        if key not in names:
            raise ConfigError(file, f"{where}.{key}", "unknown field", ", ".join(sorted(names)))
        default = names[key].default
        if isinstance(default, float) or names[key].type in ("float",):
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ConfigError(file, f"{where}.{key}", f"expected a finite number, got {value!r}")
            value = float(value)
        elif names[key].type.startswith("tuple"):
            if not isinstance(value, list):
                raise ConfigError(file, f"{where}.{key}", f"expected a list, got {value!r}")
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def _keepout(file: str, raw: object, joints: tuple[str, ...]) -> tuple[KeepoutPlane, ...]:
    """The [[keepout]] planes of a config file, each checked: a name, known joints with finite coefficients
    (not all zero) and a finite b."""
    if not isinstance(raw, list) or not all(isinstance(p, dict) for p in raw):
        raise ConfigError(file, "keepout", "expected an array of tables ([[keepout]])")
    planes, names = [], set()
    for k, p in enumerate(raw):
        where = f"keepout[{k}]"
        for key in p:
            if key not in ("name", "a", "b"):
                raise ConfigError(file, f"{where}.{key}", "unknown field", "a, b, name")
        name = p.get("name")
        if not isinstance(name, str) or not name:
            raise ConfigError(file, f"{where}.name", f"expected a non-empty string, got {name!r}")
        if name in names:
            raise ConfigError(file, f"{where}.name", f"duplicate plane name {name!r}")
        names.add(name)
        a = p.get("a")
        if not isinstance(a, dict) or not a:
            raise ConfigError(file, f"{where}.a", f"expected an inline table joint = coefficient, got {a!r}",
                              ", ".join(joints))
        coefs = []
        for joint, coef in a.items():
            if joint not in joints:
                raise ConfigError(file, f"{where}.a.{joint}", "unknown joint", ", ".join(joints))
            if not isinstance(coef, (int, float)) or isinstance(coef, bool) or not math.isfinite(coef):
                raise ConfigError(file, f"{where}.a.{joint}", f"expected a finite number, got {coef!r}")
            coefs.append((joint, float(coef)))
        if not any(c != 0.0 for _, c in coefs):
            raise ConfigError(file, f"{where}.a", "every coefficient is zero: the plane bounds nothing")
        b = p.get("b")
        if not isinstance(b, (int, float)) or isinstance(b, bool) or not math.isfinite(b):
            raise ConfigError(file, f"{where}.b", f"expected a finite number (rad), got {b!r}")
        planes.append(KeepoutPlane(name=name, a=tuple(coefs), b=float(b)))
    return tuple(planes)


def _validate(cfg: RobotConfig) -> None:
    f = cfg.source
    if cfg.compensation not in COMPENSATIONS:
        raise ConfigError(f, "robot.compensation", f"unknown {cfg.compensation!r}", ", ".join(COMPENSATIONS))
    positive = ("g_v", "g_dob", "g_rfob", "j_n", "k_t", "current_limit", "vel_limit", "friction_eps")
    nonneg = ("kp", "kd", "kf", "fc", "fv", "hold_kp", "hold_kd", "auto_band")
    for name, g in zip(cfg.joints, cfg.gains, strict=True):
        for k in positive:
            if getattr(g, k) <= 0.0:
                raise ConfigError(f, f"joints.{name}.{k}", f"must be > 0, got {getattr(g, k)}")
        for k in nonneg:
            if getattr(g, k) < 0.0:
                raise ConfigError(f, f"joints.{name}.{k}", f"must be >= 0, got {getattr(g, k)}")
        if not 0.0 <= g.auto_soft <= 1.0:
            raise ConfigError(f, f"joints.{name}.auto_soft", f"must be in [0, 1], got {g.auto_soft}")
        if g.pos_min >= g.pos_max:
            raise ConfigError(f, f"joints.{name}.pos_min",
                              f"must be below pos_max ({g.pos_min} >= {g.pos_max})")
    w = cfg.walls
    if not 0.0 < w.brake <= 1.0:
        raise ConfigError(f, "walls.brake", f"must be in (0, 1], got {w.brake}")
    for k in ("margin", "brake_band"):
        if getattr(w, k) <= 0.0:
            raise ConfigError(f, f"walls.{k}", f"must be > 0, got {getattr(w, k)}")
    for k in ("kp", "kd"):
        if getattr(w, k) < 0.0:
            raise ConfigError(f, f"walls.{k}", f"must be >= 0, got {getattr(w, k)}")
    if not 0.0 <= w.reserve < w.margin:
        raise ConfigError(f, "walls.reserve", f"must be in [0, walls.margin = {w.margin}), got {w.reserve}")
    seen: set[str] = set()
    for g, group in enumerate(w.coupled):
        if not isinstance(group, (list, tuple)) or len(group) < 2:
            raise ConfigError(f, f"walls.coupled[{g}]",
                              f"expected a list of two or more joints, got {group!r}", ", ".join(cfg.joints))
        for j in group:
            if j not in cfg.joints:
                raise ConfigError(f, f"walls.coupled[{g}]", f"unknown joint {j!r}", ", ".join(cfg.joints))
            if j in seen:
                raise ConfigError(f, f"walls.coupled[{g}]", f"joint {j!r} is in more than one group")
            seen.add(j)
    w.coupled = tuple(tuple(group) for group in w.coupled)
    grav = cfg.gravity
    for j in grav.chain:
        if j not in cfg.joints:
            raise ConfigError(f, "gravity.chain", f"unknown joint {j!r}", ", ".join(cfg.joints))
    if not (len(grav.cos) == len(grav.sin) == len(grav.chain)):
        raise ConfigError(f, "gravity.cos",
                          "gravity.chain, gravity.cos and gravity.sin must have equal lengths")
    if cfg.blend_s < 0 or cfg.dt_max <= 0:
        raise ConfigError(f, "robot.blend_s", "blend_s must be >= 0 and dt_max > 0")


def load_robot_config(path: str | Path) -> RobotConfig:
    """Load and validate a robot config TOML: a path, or a bare robot name ("omx", common.robots)."""
    p = Path(path)
    if not p.suffix and not p.exists():
        p = robot_config_path(str(path))
    file = str(p)
    try:
        raw = tomllib.loads(p.read_text())
    except FileNotFoundError as e:
        raise ConfigError(file, "<file>", "not found") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(file, "<file>", f"not valid TOML: {e}") from e
    robot = raw.get("robot", {})
    joints = robot.get("joints")
    if not isinstance(joints, list) or not joints or not all(isinstance(j, str) for j in joints):
        raise ConfigError(file, "robot.joints", "expected a non-empty list of joint names")
    jt = raw.get("joints", {})
    for name in jt:
        if name not in joints:
            raise ConfigError(file, f"joints.{name}", "not in robot.joints", ", ".join(joints))
    missing = [j for j in joints if j not in jt]
    if missing:
        raise ConfigError(file, f"joints.{missing[0]}", "missing gains table for this joint")
    gains = tuple(_typed(file, f"joints.{j}", JointGains, jt[j]) for j in joints)
    known = {"name", "joints", "blend_s", "dt_max", "compensation", "estop_damping", "vel_limit_damping"}
    for key in robot:
        if key not in known:
            raise ConfigError(file, f"robot.{key}", "unknown field", ", ".join(sorted(known)))
    for key in raw:
        if key not in ("robot", "joints", "walls", "gravity", "keepout", "identification"):
            raise ConfigError(file, key, "unknown table",
                              "robot, joints, walls, gravity, keepout, identification")
    cfg = RobotConfig(
        name=str(robot.get("name", p.stem)), joints=tuple(joints), gains=gains,
        walls=_typed(file, "walls", WallConfig, raw.get("walls", {})),
        gravity=_typed(file, "gravity", GravityConfig, raw.get("gravity", {})),
        keepout=_keepout(file, raw.get("keepout", []), tuple(joints)),
        blend_s=float(robot.get("blend_s", 0.05)), dt_max=float(robot.get("dt_max", 0.01)),
        compensation=str(robot.get("compensation", "parametric")),
        estop_damping=float(robot.get("estop_damping", 0.2)),
        vel_limit_damping=float(robot.get("vel_limit_damping", 1.0)), source=file)
    _validate(cfg)
    return cfg
