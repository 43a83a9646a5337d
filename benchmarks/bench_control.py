"""`biact bench control`: what one 1 kHz tick of the bilateral controller costs, and how fast a SimWorld with
its SimBuses and controllers runs against real time.

Rows:
- controller step (one pair, each mode; parametric and MuJoCo-model compensation), the numpy reference and
  the compiled tick (control/_pairfast.c) side by side, timed in alternating blocks of ticks: median and p90
  in us. Targets: numpy median <= 50 us (issue 3), compiled median <= 10 us (issue 16), per pair.
- physics only (mj_step of the world, no buses): the floor.
- the self-collision keep-out's cost: the teleop tick with the robot config's keep-out planes and without
  them, clear of the planes and inside a plane's soft wall, each backend, all interleaved.
- the rig's tick (services.arm_driver.rig: read both buses, controller step, safety, write both, record,
  world.step) for 1 and 2 pairs: median us per tick and the real-time factor two ways: 1 ms / median tick, and
  simulated s per wall s (the total time, VM freezes and other load included). Target: >= 2x for one pair,
  judged on the wall figure. Everything runs in one process, interleaved in short segments, so the machine's
  load falls on all rows alike.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common.report import print_table

TARGET_STEP_US = 50.0
TARGET_C_STEP_US = 10.0
TARGET_RTF = 2.0
BLOCK = 250  # ticks per alternating block of the side-by-side controller rows


def _controller_times(cfg, mode: str, n: int, backends: tuple[str, ...] = ("numpy", "c"),  # noqa: ANN001
                      position_only: bool = False) -> dict[str, np.ndarray]:
    """Per backend, n step times (s) in `mode`, the backends alternating every BLOCK ticks so that the
    machine's load falls on each alike. Backends not available here are left out."""
    from services.arm_driver.control import PairController
    from services.arm_driver.control.fast import resolve_backend

    rng = np.random.default_rng(0)
    lp, fp = rng.normal(0, 0.2, cfg.n), rng.normal(0, 0.2, cfg.n)
    lc, fc = rng.normal(0, 0.2, cfg.n), rng.normal(0, 0.2, cfg.n)
    ctls = {}
    for b in backends:
        if resolve_backend("auto")[0] != "c" and b == "c":
            continue
        ctl = PairController(cfg, backend=b)
        ctl.set_mode(mode, position_only=position_only)
        if mode in ("autonomous", "replay"):
            ctl.set_reference(lp + 0.01, np.zeros(cfg.n), -lc)
        for _ in range(200):
            ctl.step(lp, lc, fp, fc)
        ctls[b] = ctl
    out = {b: np.empty(n) for b in ctls}
    clock = time.perf_counter
    for start in range(0, n, BLOCK):
        for b, ctl in ctls.items():
            step, times = ctl.step, out[b]
            for i in range(start, min(n, start + BLOCK)):
                t0 = clock()
                step(lp, lc, fp, fc)
                times[i] = clock() - t0
    return out


def _keepout_times(cfg, n: int, pose: np.ndarray) -> dict[tuple[str, bool], np.ndarray]:  # noqa: ANN001
    """Teleop step times (s) at `pose` (both arms, a little noise) per (backend, keep-out on): the robot's
    keep-out planes and none, every combination in alternating blocks of BLOCK ticks so that load falls on
    each alike. Backends not built here are left out."""
    import dataclasses

    from services.arm_driver.control import PairController
    from services.arm_driver.control.fast import resolve_backend

    rng = np.random.default_rng(1)
    lp, fp = pose + rng.normal(0, 0.002, cfg.n), pose + rng.normal(0, 0.002, cfg.n)
    lc, fc = rng.normal(0, 0.2, cfg.n), rng.normal(0, 0.2, cfg.n)
    backends = ("numpy", "c") if resolve_backend("auto")[0] == "c" else ("numpy",)
    ctls = {}
    for b in backends:
        for on in (False, True):
            ctl = PairController(cfg if on else dataclasses.replace(cfg, keepout=()), backend=b)
            ctl.set_mode("teleop")
            for _ in range(200):
                ctl.step(lp, lc, fp, fc)
            ctls[(b, on)] = ctl
    out = {key: np.empty(n) for key in ctls}
    clock = time.perf_counter
    for start in range(0, n, BLOCK):
        for key, ctl in ctls.items():
            step, times = ctl.step, out[key]
            for i in range(start, min(n, start + BLOCK)):
                t0 = clock()
                step(lp, lc, fp, fc)
                times[i] = clock() - t0
    return out


def _keepout_table(cfg, n: int) -> None:  # noqa: ANN001
    """What the self-collision keep-out costs per tick: clear of its planes (the common case) and inside a
    plane's soft wall (the full path), with and without the planes, side by side."""
    if not cfg.keepout:
        print(f"keep-out cost: {cfg.name} has no keep-out planes")
        return
    normals, offsets = cfg.keepout_planes()
    clear = np.random.default_rng(0).normal(0, 0.2, cfg.n)  # the pose of the rows above
    # half-way into the first plane's soft wall, from the middle of the joint box
    mid = 0.5 * (cfg.array("pos_min") + cfg.array("pos_max"))
    wall = mid + (offsets[0] - 0.5 * cfg.walls.margin - normals[0] @ mid) * normals[0]
    rows = []
    for name, pose in (("teleop, clear of the planes", clear), ("teleop, in a plane's soft wall", wall)):
        t = {k: v * 1e6 for k, v in _keepout_times(cfg, n, pose).items()}
        for b in ("numpy", "c"):
            if (b, True) not in t:
                continue
            off, on = np.median(t[(b, False)]), np.median(t[(b, True)])
            rows.append((name, "compiled" if b == "c" else b, f"{off:.2f}", f"{on:.2f}", f"{on - off:+.2f}",
                         f"{on / off:.2f}x"))
    print_table(f"keep-out cost: {len(cfg.keepout)} plane(s) of {cfg.name} against none, {n} ticks each, "
                f"alternating blocks of {BLOCK}", ("pose", "tick", "no keep-out median us",
                                                    "keep-out median us", "difference us", "ratio"), rows)


def _sim_pair(cfg, pairs: tuple[str, ...] = ("arm",), scene=None, home=None, robot: str = "omx"):  # noqa: ANN001, ANN202
    """The arm driver's own sim rig (services.arm_driver.rig) with these pairs in teleop, arms at `home`."""
    from services.arm_driver.rig import bare_sim_rig

    rig = bare_sim_rig(cfg, pairs=pairs, robot_name=robot, scene=scene)
    for p in rig.driver.pairs:
        if home is not None:
            for role in ("leader", "follower"):
                rig.sim.world.set_joint_positions(f"{p.name}_{role}", home)
        rig.driver.set_mode(p, "teleop")
    return rig


def _tick(rig) -> None:  # noqa: ANN001
    rig.tick(rig.now_ns())
    rig.discard_output()


def _sim_ticks(pairs: tuple[str, ...], cfg, ticks: int,  # noqa: ANN001
               with_control: bool = True, scene=None, robot: str = "omx") -> tuple[np.ndarray, float]:  # noqa: ANN001
    """Per-tick time of the rig's whole tick (buses, controllers, safety, record, physics) or, without
    control, of the physics step alone; and simulated seconds per wall second."""
    rig = _sim_pair(cfg, pairs, scene, robot=robot)
    world = rig.sim.world
    for _ in range(100):
        _tick(rig)
    per = np.empty(ticks)
    clock = time.perf_counter
    start = clock()
    for i in range(ticks):
        t0 = clock()
        if with_control:
            _tick(rig)
        else:
            world.step()
        per[i] = clock() - t0
    wall = clock() - start
    rig.close()
    return per, ticks * world.dt / wall


def _rfob_free_error(cfg, speed: float, ticks: int) -> tuple[float, float]:  # noqa: ANN001
    """Contact-free teleop with an impedance hand on multi-sines: the follower RFOB against MuJoCo's true
    contact torque (zero here). Returns (RMS of the raw error, RMS of its 25 ms average) for the worst arm
    joint, N*m."""
    home = np.array([0.0, -0.3, 0.2, 0.1, 0.2])
    amp = np.array([0.6, 0.25, 0.25, 0.3, 0.3])
    freq = speed * np.array([0.23, 0.31, 0.37, 0.41, 0.29])
    k_h, d_h = np.array([3.0, 4.0, 3.0, 1.5, 0.05]), np.array([0.1, 0.12, 0.1, 0.04, 0.002])
    rig = _sim_pair(cfg, home=home)
    world, p = rig.sim.world, rig.driver.pairs[0]
    err = np.zeros((ticks, cfg.n))
    for k in range(ticks):
        t = k * world.dt
        target = home + min(1.0, t) * amp * np.sin(2 * np.pi * freq * t)
        hand = k_h * (target - world.joint_positions("leader")) - d_h * p.controller.leader.vel
        world.set_hand_torque("leader", hand)
        _tick(rig)
        err[k] = p.controller.follower.tau - world.true_contact_torque("follower")
    rig.close()
    box = np.ones(25) / 25
    smooth = np.array([np.convolve(err[:, j], box, "same") for j in range(cfg.n)]).T
    skip = min(1000, ticks // 5)
    raw = np.sqrt((err[skip:, :4] ** 2).mean(axis=0)).max()
    sys = np.sqrt((smooth[skip:, :4] ** 2).mean(axis=0)).max()
    return float(raw), float(sys)


def _hand(world, ctl, target: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """The scripted operator's hand of tests/control: a spring-damper on the leader toward `target`."""
    k_h, d_h = np.array([3.0, 4.0, 3.0, 1.5, 0.05]), np.array([0.1, 0.12, 0.1, 0.04, 0.002])
    return k_h * (target - world.joint_positions("leader")) - d_h * ctl.leader.vel


def done_means_checks(cfg) -> list[tuple[str, str, str]]:  # noqa: ANN001
    """The issue-3 physics checks of tests/control, as figures: free-space tracking over 10 s, and pressing a
    rigid wall (force balance, leader stop, RFOB against MuJoCo's contact torque)."""
    import mujoco

    from sim.robots import omx

    class _Pair:
        def __init__(self, scene, home) -> None:  # noqa: ANN001
            self.rig = _sim_pair(cfg, scene=scene, home=home)
            self.p = self.rig.driver.pairs[0]

        def tick(self) -> None:
            _tick(self.rig)

    class _Ctl:
        def __init__(self, pair: _Pair) -> None:
            self._pair = pair

        def __getattr__(self, name: str):  # noqa: ANN204 - the pair's live controller
            return getattr(self._pair.p.controller, name)

    def pair_in(scene, home):  # noqa: ANN001, ANN202
        pair = _Pair(scene, home)
        return pair.rig.sim.world, _Ctl(pair), pair

    home = np.array([0.0, -0.2, 0.3, 0.5, 0.2])
    world, ctl, pair = pair_in(omx.build_scene(), home)
    amp, freq = np.array([0.8, 0.4, 0.4, 0.6, 0.4]), np.array([0.23, 0.31, 0.37, 0.41, 0.29])
    err = np.zeros((10_000, 5))
    for k in range(10_000):
        t = k * 1e-3
        target = home + min(1.0, t) * amp * np.sin(2 * np.pi * freq * t)
        world.set_hand_torque("leader", _hand(world, ctl, target))
        pair.tick()
        err[k] = world.joint_positions("leader") - world.joint_positions("follower")
    rms = np.sqrt((err**2).mean(axis=0))
    rows = [("free-space tracking RMS per joint, 10 s (rad)", " ".join(f"{x:.4f}" for x in rms), "<= 0.02")]

    for slow in (True, False):
        scene = omx.build_scene()
        g = scene.spec.worldbody.add_geom(name="wall", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0.2, 0.08, 0.2],
                                          size=[0.1, 0.02, 0.1])
        g.solref = [0.002, 1.0]
        world, ctl, pair = pair_in(scene, np.zeros(5))
        log = np.zeros((4000, 5))
        for k in range(4000):
            t = k * 1e-3
            if slow:  # the hand's spring target walks past the wall: contact at ~0.2 rad/s
                target = np.zeros(5)
                target[0] = 0.3 * np.clip((t - 0.2) / 2.0, 0.0, 1.0) if t < 3.3 else 0.0
                h = _hand(world, ctl, target)
            else:  # a torque ramp: the follower hits the wall at ~1 rad/s
                h = _hand(world, ctl, np.zeros(5))
                h[0] = 0.6 * np.clip((t - 0.3) / 0.5, 0.0, 1.0) if t < 3.3 else 0.0
            world.set_hand_torque("leader", h)
            pair.tick()
            dq = world.joint_positions("leader")[0] - world.joint_positions("follower")[0]
            log[k] = (dq, ctl.leader.tau[0], ctl.follower.tau[0], world.true_contact_torque("follower")[0], t)
        steady = (log[:, 4] > 2.6) & (log[:, 4] < 3.2)
        ratio = np.abs(log[steady, 1] + log[steady, 2]).mean() / np.abs(log[steady, 2]).mean()
        press = log[:, 4] > 0.2
        e = log[press, 2] - log[press, 3]
        peak = np.abs(log[press, 3]).max()
        held = log[steady, 3].mean()
        srms = np.sqrt(((log[steady, 2] - log[steady, 3]) ** 2).mean())
        how = "slow press" if slow else "hard hit"
        rows += [(f"wall, {how}: mean |tau_l + tau_f| / |tau_f|, steady", f"{ratio:.4f}", "<= 0.10"),
                 (f"wall, {how}: max |th_l - th_f|, steady (rad)", f"{np.abs(log[steady, 0]).max():.4f}",
                  "leader stops at the wall"),
                 (f"wall, {how}: RFOB RMS error / peak, whole press", f"{np.sqrt((e**2).mean()) / peak:.4f}",
                  f"<= 0.10 (peak {peak:.3f} N*m)"),
                 (f"wall, {how}: RFOB RMS error / torque held, steady", f"{srms / held:.4f}",
                  f"<= 0.05 (held {held:.3f} N*m)")]
    return rows


def _rt(per: np.ndarray, wall_rtf: float) -> str:
    return f"{1e-3 / np.median(per):.1f}x / {wall_rtf:.1f}x"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ticks", type=int, default=5000, help="ticks per measured row (default 5000)")
    parser.add_argument("--robot", default="omx", help="robot config name or TOML path (default omx)")
    parser.add_argument("--no-model", action="store_true", help="skip the MuJoCo-model compensation rows")
    parser.add_argument("--no-checks", action="store_true", help="skip the teleop/wall physics figures")
    parser.add_argument("--rfob-ticks", type=int, default=5000,
                        help="ticks of contact-free teleop per RFOB accuracy row (default 5000; 0 skips)")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from services.arm_driver.control import PairController, load_robot_config

    cfg = load_robot_config(args.robot)
    n = max(100, args.ticks)
    crows = []
    cases = [(m, False) for m in ("idle", "teleop", "autonomous")] + [("autonomous", True)] + [
        (m, False) for m in ("replay", "unilateral", "hold", "estop")]
    if not args.no_model:
        cases.append(("teleop", "model"))
    for mode, extra in cases:
        ccfg = dataclasses.replace(cfg, compensation="model") if extra == "model" else cfg
        t = {b: v * 1e6 for b, v in _controller_times(ccfg, mode, n, position_only=extra is True).items()}
        name = mode + (", position only" if extra is True else ", model comp." if extra == "model" else "")
        num, fast = t["numpy"], t.get("c")
        row = [name, f"{np.median(num):.1f}", f"{np.percentile(num, 90):.1f}"]
        if fast is None:
            row += ["(not built)", "", "", ""]
        else:
            ok = "(no target)" if extra == "model" else "yes" if np.median(fast) <= TARGET_C_STEP_US else "NO"
            row += [f"{np.median(fast):.2f}", f"{np.percentile(fast, 90):.2f}",
                    f"{np.median(num) / np.median(fast):.0f}x", ok]
        crows.append(row)
    print_table(f"controller step, one {cfg.name} pair ({cfg.n} joints), {n} ticks per backend and row, "
                f"alternating blocks of {BLOCK} (targets: median <= {TARGET_STEP_US:.0f} us numpy, "
                f"<= {TARGET_C_STEP_US:.0f} us compiled)",
                ("mode", "numpy median us", "numpy p90 us", "compiled median us", "compiled p90 us",
                 "speed-up", "compiled meets target"), crows)
    _keepout_table(cfg, n)
    rows = []
    per, rtf = _sim_ticks(("arm",), cfg, n, with_control=False)
    rows.append(("physics + motor models only, 1 pair", f"{np.median(per) * 1e6:.1f}",
                 f"{np.percentile(per, 90) * 1e6:.1f}", _rt(per, rtf), "(floor)"))
    for pairs in (("arm",), ("left", "right")):
        per, rtf = _sim_ticks(pairs, cfg, n)
        target = ("yes" if rtf >= TARGET_RTF else "NO") if len(pairs) == 1 else "(no target)"
        rows.append((f"SimBus tick + controller, {len(pairs)} pair(s)", f"{np.median(per) * 1e6:.1f}",
                     f"{np.percentile(per, 90) * 1e6:.1f}", _rt(per, rtf), target))
    if not args.no_model:
        acfg = load_robot_config("alpha")
        per, rtf = _sim_ticks(("left", "right"), acfg, n, robot="alpha")
        rows.append(("ALPHA-alpha bimanual, 2 pairs, model comp.", f"{np.median(per) * 1e6:.1f}",
                     f"{np.percentile(per, 90) * 1e6:.1f}", _rt(per, rtf), "(no target)"))
    print_table(f"bench control: {cfg.name}, {n} ticks per row, controller {PairController(cfg).backend} "
                f"(target: 1-pair real-time factor >= {TARGET_RTF:.0f}x)",
                ("what", "median us", "p90 us", "real-time x (median / wall)", "meets target"), rows)
    if not args.no_checks:
        print_table("issue-3 physics checks (OMX pair, XM430-quantized SimBuses; the same as tests/control)",
                    ("check", "measured", "bound"), done_means_checks(cfg))
    if args.rfob_ticks > 0:
        rrows = []
        comps = ("parametric",) if args.no_model else ("parametric", "model")
        for speed in (1.0, 2.0):
            for comp in comps:
                ccfg = dataclasses.replace(cfg, compensation=comp)
                raw, sys_ = _rfob_free_error(ccfg, speed, args.rfob_ticks)
                rrows.append((comp, f"{speed:.0f}x", f"{raw:.3f}", f"{sys_:.3f}"))
        print_table("RFOB error in contact-free teleop (true torque 0), worst arm joint, N*m RMS; "
                    "'systematic' = 25 ms average", ("compensation", "motion speed", "raw", "systematic"),
                    rrows)
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
