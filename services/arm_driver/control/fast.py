"""CompiledPairController: PairController with its tick in C (_pairfast.c), one call per pair per tick.

Which path runs:
    PairController(cfg)                      the C tick when the extension is built, else numpy
    PairController(cfg, backend="numpy")     the numpy reference (pair.py)
    PairController(cfg, backend="c")         the C tick, or an error saying why it is not there
    BIACT_CONTROLLER=numpy|c|auto            the same choice for every controller of a process (a
                                             `backend=` argument wins over the variable)
    ctl.backend -> "c" | "numpy";  ctl.backend_reason -> why (for logs and status)

The extension is optional (pyproject.toml builds it with optional = true): an install without a C compiler
gets the numpy path, which computes the same (tests/control/test_compiled_controller.py holds the two within
1e-12 over 10 s of ticks in every mode).

Everything but the tick stays in Python and is inherited: __init__ builds every buffer exactly as the numpy
controller does and hands them to the kernel, so `.leader`/`.follower`, `tau_ref`, `limiter.active` (and the
keep-out planes' `plane_dist`/`plane_active`/...), `ref_*` and `hold_pos` are the same arrays on both paths;
set_mode/set_reference/reset run the numpy code and push the few scalars the kernel keeps (mode,
position_only, the pending blend, started, ticks).

Model-based compensation (compensation = "model") runs on this path too: the MuJoCo model's update stays in
Python (its bindings), called back from inside the C tick; everything around it is C.
"""

from __future__ import annotations

import os

import numpy as np

from services.arm_driver.control.config import RobotConfig
from services.arm_driver.control.models import MujocoModel
from services.arm_driver.control.pair import MODES, PairController

try:
    from services.arm_driver.control import _pairfast
except ImportError as exc:  # pragma: no cover - depends on the install (no compiler: numpy path)
    _pairfast = None
    _IMPORT_ERROR = f"extension not built ({exc})"
else:
    _IMPORT_ERROR = ""
    _probe = np.zeros(3)  # the kernel checks it reads numpy's array fields right, else it uses the buffer API
    _DIRECT_READS = _pairfast.setup(np.ndarray, np.dtype(np.float64), _probe, _probe.ctypes.data)

ENV = "BIACT_CONTROLLER"
BACKENDS = ("auto", "c", "numpy")


def resolve_backend(backend: str | None) -> tuple[str, str]:
    """(backend that will run, why) for a requested backend (None: the BIACT_CONTROLLER variable, else auto).
    Raises ValueError for an unknown name and RuntimeError where "c" is asked for and not built."""
    source = "argument"
    if backend is None:
        backend, source = os.environ.get(ENV, "auto").strip().lower() or "auto", ENV
    if backend not in BACKENDS:
        where = f"{ENV}={backend!r}" if source == ENV else f"backend={backend!r}"
        raise ValueError(f"{where}: allowed {', '.join(BACKENDS)}")
    if backend == "numpy":
        return "numpy", f"numpy asked for ({source})"
    if _pairfast is None:
        if backend == "c":
            raise RuntimeError(f"controller backend 'c' asked for ({source}) but {_IMPORT_ERROR}")
        return "numpy", _IMPORT_ERROR
    return "c", "compiled tick (_pairfast)" + (f", asked for ({source})" if backend == "c" else "")


def _coerce(n: int):  # noqa: ANN202
    def coerce(x, what: str) -> np.ndarray:  # noqa: ANN001
        try:
            return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)))
        except (ValueError, TypeError) as e:
            raise ValueError(f"{what}: expected {n} floats, got {np.shape(x)} ({e})") from e

    return coerce


class CompiledPairController(PairController):
    """The drop-in C path (module docstring): the constructor, step, set_mode, set_reference and reset of
    PairController."""

    backend = "c"

    def __init__(self, cfg: RobotConfig, dt: float = 1e-3, *, backend: str | None = None) -> None:
        self._k = None
        super().__init__(cfg, dt, backend=backend)
        if _pairfast is None:  # only reachable by constructing this class directly
            raise RuntimeError(f"CompiledPairController: {_IMPORT_ERROR}")
        o, m, lim = self.obs, self.model, self.limiter
        bufs = {
            "in_pos": self._pos, "in_cur": self._cur, "pos": o.pos, "vel": o.vel, "tau_m": o.tau_m,
            "tau_dis": o.tau_dis, "tau_res": o.tau_res, "y_dob": o._y_dob, "y_rfob": o._y_rfob, "g_v": o.g_v,
            "g_dob": o.g_dob, "g_rfob": o.g_rfob, "j_n": o.j_n, "k_t_obs": o.k_t, "tau_ref": self.tau_ref,
            "comp": self._comp, "out": self._out, "blend_from": self._blend_from,
            "blend_off": self._blend_off, "hold_pos": self.hold_pos, "hold_kp": self.hold_kp,
            "hold_kd": self.hold_kd, "k_t": self.k_t,
            "ref_pos": self.ref_pos, "ref_vel": self.ref_vel, "ref_tau": self.ref_tau, "kp": self.kp,
            "kd": self.kd, "kf": self.kf, "auto_band": self.auto_band, "auto_give": self._auto_give,
            "position_law": self.position_law,
            "grav": m.grav, "fric": m.fric, "total": m.total, "grav_a": np.ascontiguousarray(m.a),
            "grav_b": np.ascontiguousarray(m.b), "grav_c": m.c, "grav_s": m.s, "fc": m.fc, "fv": m.fv,
            "inv_eps": m.inv_eps, "lim_mid": lim.mid, "lim_half": lim.half, "lim_reserve": lim.reserve,
            "tau_cap": lim.tau_cap,
            "two_a_brake": lim.two_a_brake, "vel_limit": lim.vel_limit, "current_limit": lim.current_limit,
            "active": lim.active, "braking": lim.braking, "coupling": lim.coupling,
            "plane_off": lim.plane_off, "plane_two_a": lim.plane_two_a, "plane_dist": lim.plane_dist,
            "plane_speed": lim.plane_speed, "plane_active": lim.plane_active,
            "plane_braking": lim.plane_braking, "normals": lim.normals, "plane_sign": lim.plane_sign,
            "plane_brake": lim.plane_brake,
        }
        full_model = isinstance(m, MujocoModel)
        if full_model:
            bufs["momentum"] = m.momentum
        self._gravity_ab = (bufs["grav_a"], bufs["grav_b"])  # kept: the kernel points into them
        params = {
            "dt": float(dt), "dt_max": float(cfg.dt_max), "blend_s": float(cfg.blend_s),
            "estop_damping": float(cfg.estop_damping), "wall_kp": float(lim.wall_kp),
            "wall_kd": float(lim.wall_kd), "wall_margin": float(lim.margin), "inv_band": float(lim.inv_band),
            "vel_damping": float(lim.vel_damping), "auto_any": self._auto_any, "n_planes": lim.n_planes,
        }
        self._k = _pairfast.Kernel(cfg.n, bufs, params, o, m.update if full_model else None, self._rv["out"],
                                   _coerce(cfg.n))
        self.step = self._k.step  # an instance attribute: ctl.step(...) is the C call, no Python frame

    # ticks live in the kernel (the C tick counts them); the numpy code reads and writes them as before
    @property
    def ticks(self) -> int:  # type: ignore[override]
        return self._k.ticks if self._k is not None else 0

    @ticks.setter
    def ticks(self, value: int) -> None:
        if self._k is not None:
            self._k.ticks = int(value)

    def set_mode(self, mode: str, *, position_only: bool = False) -> None:
        super().set_mode(mode, position_only=position_only)
        self._k.sync(MODES.index(self.mode), self.position_only, self._blend_pending)

    def reset(self) -> None:
        super().reset()
        self._k.reset()

    def step(self, leader_pos: np.ndarray, leader_cur: np.ndarray, follower_pos: np.ndarray,  # type: ignore[override]
             follower_cur: np.ndarray, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Replaced per instance by the kernel's step (see __init__); kept for the signature and docs."""
        return self._k.step(leader_pos, leader_cur, follower_pos, follower_cur, dt)
