"""The self-collision keep-out of the limiter (control/limits.py, the robot config's [[keepout]] planes): its
config and its errors, the documented equations, and on real MuJoCo physics a law asking for the maximum
current into the keep-out (numpy and compiled ticks) stopping at its plane with the arm clear of itself,
where the limiter without the keep-out drives the wrist into the base; and a teleop leader pushed into the
keep-out by the operator's hand while its follower stops at the plane."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from common.errors import ConfigError
from services.arm_driver.control import JointLimiter, PairController, load_robot_config
from services.arm_driver.control import fast as fast_mod
from services.arm_driver.control.limits import PLANE_BRAKE_MARGIN
from sim.self_collision import SelfContactProbe

OMX = load_robot_config("omx")
BACKENDS = ["numpy"] + (["c"] if fast_mod._pairfast is not None else [])


@pytest.fixture(scope="module")
def probe() -> SelfContactProbe:
    return SelfContactProbe("omx")


# -- config ------------------------------------------------------------------------------------------------


def _with_keepout(tmp_path: Path, body: str) -> Path:
    text = Path(OMX.source).read_text()
    text = re.sub(r"(?ms)^\[\[keepout\]\].*?(?=^\[(?!\[keepout)|\Z)", "", text)
    p = tmp_path / "robot.toml"
    p.write_text(text + "\n" + body)
    return p


def test_the_omx_config_has_a_keepout_that_is_a_unit_normal_plane_set() -> None:
    assert OMX.keepout, "common/robots/omx.toml must keep the arm out of its own base"
    normals, offsets = OMX.keepout_planes()
    assert normals.shape == (len(OMX.keepout), OMX.n) and offsets.shape == (len(OMX.keepout),)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    for plane, n, o in zip(OMX.keepout, normals, offsets, strict=True):
        a = np.zeros(OMX.n)
        for j, c in plane.a:
            a[OMX.joints.index(j)] = c
        np.testing.assert_allclose(n * np.linalg.norm(a), a)
        assert o == pytest.approx(plane.b / np.linalg.norm(a))


K = '[[keepout]]\nname = "x"\n'  # the head of a plane table


@pytest.mark.parametrize(("body", "field", "problem"), [
    (K + "a = { j9 = 1.0 }\nb = 1.0\n", "keepout[0].a.j9", "unknown joint"),
    (K + "a = { j2 = 0.0, j3 = 0.0 }\nb = 1.0\n", "keepout[0].a", "every coefficient is zero"),
    (K + 'a = { j2 = "1" }\nb = 1.0\n', "keepout[0].a.j2", "finite number"),
    (K + "a = { j2 = 1.0 }\nb = nan\n", "keepout[0].b", "finite number"),
    (K + "a = { j2 = 1.0 }\n", "keepout[0].b", "finite number"),
    (K + "a = [1.0]\nb = 1.0\n", "keepout[0].a", "inline table"),
    ("[[keepout]]\na = { j2 = 1.0 }\nb = 1.0\n", "keepout[0].name", "non-empty string"),
    (K + "a = { j2 = 1.0 }\nb = 1.0\nmargin = 0.1\n", "keepout[0].margin", "unknown field"),
    (K + "a = { j2 = 1.0 }\nb = 1.0\n" + K + "a = { j3 = 1.0 }\nb = 1.0\n", "keepout[1].name", "duplicate"),
    ("keepout = 3\n", "keepout", "array of tables"),
])
def test_a_bad_keepout_names_the_file_the_field_and_what_is_allowed(tmp_path, body, field, problem) -> None:  # noqa: ANN001
    path = _with_keepout(tmp_path, body)
    if body.startswith("keepout ="):  # a top-level key must come before the first table
        path.write_text(body + path.read_text())
    with pytest.raises(ConfigError) as err:
        load_robot_config(path)
    assert err.value.file == str(path) and err.value.field == field and problem in str(err.value)
    if field.endswith(".j9"):
        assert "j1, j2, j3, j4, gripper" in str(err.value)


def test_a_config_without_keepout_planes_has_none(tmp_path) -> None:  # noqa: ANN001
    cfg = load_robot_config(_with_keepout(tmp_path, ""))
    assert cfg.keepout == () and JointLimiter(cfg, 2).n_planes == 0


# -- the equations -----------------------------------------------------------------------------------------


def reference(cfg, pos: np.ndarray, vel: np.ndarray, desired: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """control/limits.py's docstring for one arm row, scalar by scalar: over-speed fade, keep-out fade,
    keep-out spring, damper and braking, the coupled fade, then the joint walls (which fade that push too)
    and the over-speed damper."""
    w = cfg.walls
    tau = desired.copy()
    normals, offsets = cfg.keepout_planes()
    cap = cfg.array("k_t") * cfg.array("current_limit")
    j_n = cfg.array("j_n")
    for j, g in enumerate(cfg.gains):
        sv = math.copysign(1.0, vel[j]) if vel[j] != 0 else 0.0
        fast = min(max((abs(vel[j]) - g.vel_limit) / w.brake_band, 0.0), 1.0)
        tau[j] -= sv * max(sv * tau[j], 0.0) * fast
    planes = []
    for n, o in zip(normals, offsets, strict=True):
        d, v = o - float(n @ pos), float(n @ vel)
        a_b = w.brake * float(np.min((np.abs(n) * cap / j_n)[n != 0]))
        pen = max(w.margin - d, 0.0)
        r = min(pen / w.margin, 1.0)
        over = min(max((v - math.sqrt(2 * a_b * max(d, 0.0))) / w.brake_band, 0.0), 1.0)
        kept = (1 - r) * (1 - over)
        for j in range(cfg.n):
            s = float(np.sign(n[j]))
            t_in = max(s * tau[j], 0.0)
            tau[j] += s * t_in * (kept - 1)
        planes.append((n, pen, v, over))
    for n, pen, v, over in planes:
        moving = np.clip(np.sign(n) * vel / w.brake_band, 0.0, 1.0)
        brake = min(1.0, PLANE_BRAKE_MARGIN * w.brake) * cap
        tau -= (w.kp * pen + w.kd * v * (1.0 if pen > 0 else 0.0)) * n + over * moving * np.sign(n) * brake
    # the coupled fade: each joint's envelope fades its group's pushes in its braking direction
    coupling = w.coupling(cfg.joints)
    up, down = np.zeros(cfg.n), np.zeros(cfg.n)
    for j, g in enumerate(cfg.gains):
        mid, half = 0.5 * (g.pos_min + g.pos_max), 0.5 * (g.pos_max - g.pos_min)
        s = math.copysign(1.0, pos[j] - mid) if pos[j] != mid else 0.0
        d = half - abs(pos[j] - mid)
        v_ok = math.sqrt(2 * w.brake * cap[j] / g.j_n * max(d - w.reserve, 0.0))
        over = min(max((s * vel[j] - v_ok) / w.brake_band, 0.0), 1.0)
        up[j], down[j] = over * (s < 0), over * (s > 0)
    for k in range(cfg.n):
        f_up = min(float(up @ coupling[:, k]), 1.0)
        f_down = min(float(down @ coupling[:, k]), 1.0)
        tau[k] -= max(tau[k], 0.0) * f_up
        tau[k] -= min(tau[k], 0.0) * f_down
    for j, g in enumerate(cfg.gains):
        a_b = w.brake * cap[j] / g.j_n
        mid, half = 0.5 * (g.pos_min + g.pos_max), 0.5 * (g.pos_max - g.pos_min)
        s = math.copysign(1.0, pos[j] - mid) if pos[j] != mid else 0.0
        d = half - abs(pos[j] - mid)
        pen = max(w.margin - d, 0.0)
        r = min(pen / w.margin, 1.0)
        over = min(max((s * vel[j] - math.sqrt(2 * a_b * max(d - w.reserve, 0.0))) / w.brake_band, 0.0), 1.0)
        t_in = max(s * tau[j], 0.0)
        sat = min(t_in, cap[j]) if pen > 0 or over > 0 else t_in
        kept = sat * (1 - r) * (1 - over)
        tau[j] += s * (kept - t_in - w.kp * pen - cap[j] * over) - w.kd * vel[j] * (1.0 if pen > 0 else 0.0)
        sv = math.copysign(1.0, vel[j]) if vel[j] != 0 else 0.0
        tau[j] -= cfg.vel_limit_damping * max(abs(vel[j]) - g.vel_limit, 0.0) * sv
    return tau


def test_enforce_is_the_documented_equations_with_the_keepout() -> None:
    lim = JointLimiter(OMX, 2)
    normals, offsets = OMX.keepout_planes()
    lo, hi = OMX.array("pos_min"), OMX.array("pos_max")
    rng = np.random.default_rng(11)
    engaged = braked = 0
    for _ in range(400):
        # around the keep-out: a random pose moved to a random distance from a random plane, some past it
        pos = rng.uniform(lo, hi, (2, OMX.n))
        k = rng.integers(len(offsets), size=2)
        depth = rng.uniform(-0.05, 0.25, 2)
        pos += (offsets[k] - depth - np.einsum("rj,rj->r", pos, normals[k]))[:, None] * normals[k]
        vel = rng.normal(0.0, 2.0, (2, OMX.n))
        desired = rng.normal(0.0, 3.0, (2, OMX.n)) * rng.choice([1.0, 100.0], (2, OMX.n))
        want = np.array([reference(OMX, pos[r], vel[r], desired[r]) for r in range(2)])
        got = lim.enforce(pos, vel, desired.copy(), 1e-3)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
        engaged += int(np.count_nonzero(lim.plane_active))
        braked += int(np.count_nonzero(lim.plane_braking))
        np.testing.assert_allclose(lim.plane_dist, offsets - pos @ normals.T, atol=1e-12)
    assert engaged > 200 and braked > 50, f"the keep-out went untested ({engaged} walls, {braked} brakes)"


def test_far_from_the_keepout_the_law_passes_and_at_its_plane_no_law_pushes_further() -> None:
    lim = JointLimiter(OMX, 1)
    normals, offsets = OMX.keepout_planes()
    home = np.array([[0.0, -0.2, 0.3, 0.5, 0.2]])  # the control tests' home pose, clear of everything
    assert np.all(offsets - home @ normals.T > OMX.walls.margin)
    desired = np.full((1, OMX.n), 1e4)
    assert np.array_equal(lim.enforce(home, np.zeros((1, OMX.n)), desired.copy(), 1e-3), desired)
    for k, n in enumerate(normals):
        on = home + (offsets[k] - float((home @ n)[0])) * n  # on plane k, at rest
        for law in (1.0, 1e2, 1e6):
            out = lim.enforce(on, np.zeros((1, OMX.n)), law * np.sign(n)[None] + 0.0, 1e-3)
            # every joint the plane bounds is pushed back out (the spring), whatever the law asked
            bounded = n != 0
            assert np.all(out[0, bounded] * np.sign(n[bounded]) < 0), (k, law, out)
            assert lim.plane_active[0, k] == 1.0


# -- on real physics -----------------------------------------------------------------------------------------

START = np.array([0.0, -0.2, 0.3, 0.5, 0.6])  # the control tests' home pose, gripper half open
TICKS = 2000  # the fold takes well under half of them


def _self_contacts(m: mujoco.MjModel, d: mujoco.MjData, arm: str) -> list[str]:
    """The contacts MuJoCo made between two bodies of `arm` (the arm touching itself)."""
    out = []
    for i in range(d.ncon):
        c = d.contact[i]
        b1, b2 = (m.body(int(m.geom_bodyid[g])).name for g in (c.geom1, c.geom2))
        if b1.startswith(arm + "_") and b2.startswith(arm + "_"):
            out.append(f"{b1[len(arm) + 1:]}/{b2[len(arm) + 1:]}")
    return out


def fold_into_keepout(cfg, backend: str, probe: SelfContactProbe, target: np.ndarray):  # noqa: ANN001, ANN201
    """The follower of a MuJoCo pair under PairController(cfg, backend) in autonomous mode, asked every tick
    for `target` with velocity and torque references at their bounds toward it (the law then asks for far
    more than the motors' current). Returns (the smallest plane distance of the true pose, the smallest
    clearance between the arm's links, every self-contact seen, the peak |current| / cap)."""
    from sim.world import SimWorld

    world = SimWorld.omx(sensing="ideal")
    lb, fb = world.bus("leader"), world.bus("follower")
    world.set_joint_positions("follower", START)
    world.set_joint_positions("leader", START)
    lb.enable()
    fb.enable()
    ctl = PairController(cfg, backend=backend)
    assert ctl.backend == backend
    ctl.set_mode("autonomous")
    n = cfg.n
    lp, lv, lc, fp, fv, fc = (np.zeros(n) for _ in range(6))
    cap = cfg.array("current_limit")
    toward = np.sign(target - START)
    vel_ref = toward * cfg.array("vel_limit")
    tau_ref = -toward * cfg.array("k_t") * cap  # a negative leader torque pulls the follower up
    normals, offsets = OMX.keepout_planes()  # the real keep-out, measured whatever cfg the limiter has
    nearest, clearance, contacts, peak = np.inf, np.inf, set(), 0.0
    for k in range(TICKS):
        lb.read(lp, lv, lc)
        fb.read(fp, fv, fc)
        ctl.set_reference(target, vel_ref, tau_ref)
        il, if_ = ctl.step(lp, lc, fp, fc)
        lb.write_current(il)
        fb.write_current(if_)
        world.step()
        q = world.joint_positions("follower")
        nearest = min(nearest, float((offsets - normals @ q).min()))
        peak = max(peak, float(np.max(np.abs(if_) / cap)))
        contacts.update(_self_contacts(world.model, world.data, "arm_follower"))
        if k % 5 == 0:
            clearance = min(clearance, probe.min_clearance(q))
    return nearest, clearance, contacts, peak


# the wrist folded back onto the upper arm and link 1, deep past the plane: MuJoCo has the links in contact
TARGET = np.array([0.0, 0.0, 1.0, 1.8, 0.6])


def test_the_target_pose_is_a_self_collision(probe) -> None:  # noqa: ANN001
    pair, clearance = probe.closest(TARGET)
    normals, offsets = OMX.keepout_planes()
    assert clearance < 0.0 and probe.floor_clearance(TARGET) > 0.0, (pair, clearance)
    assert np.all(offsets - normals @ START > 0.3) and np.any(offsets - normals @ TARGET < -0.3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_law_at_full_current_into_the_keepout_stops_at_its_plane(backend, probe) -> None:  # noqa: ANN001
    nearest, clearance, contacts, peak = fold_into_keepout(OMX, backend, probe, TARGET)
    print(f"{backend}: smallest plane distance {nearest:+.4f} rad, smallest link clearance "
          f"{clearance * 1e3:+.1f} mm, peak |i| / cap {peak:.3f}")
    assert peak > 0.95, "the law did not ask for the full current: the test proves nothing"
    assert peak <= 1.0 + 1e-9
    assert nearest > 0.0, f"{backend}: the follower went {-nearest:.4f} rad past the keep-out plane"
    assert not contacts and clearance > 0.005, (contacts, clearance)


def test_without_the_keepout_the_same_law_folds_the_arm_into_itself(probe) -> None:  # noqa: ANN001
    """What the keep-out prevents: the limiter of joint walls alone lets the same law fold the wrist onto the
    arm's own links at full current (the test above fails on the old limiter)."""
    old = dataclasses.replace(OMX, keepout=())
    nearest, clearance, contacts, _ = fold_into_keepout(old, BACKENDS[-1], probe, TARGET)
    assert nearest < -0.2 and contacts and clearance < 0.0, (nearest, contacts, clearance)


def test_a_teleop_leader_pushed_into_the_keepout_leaves_its_follower_at_the_plane(probe, rig) -> None:  # noqa: ANN001
    """The operator's hand pulls the leader (through the arm driver's own sim rig and tick) hard toward the
    folded pose: the leader is pushed past the plane (a person can overpower its motors), the follower stops
    at the plane, clear of itself, and the leader feels it (the bilateral law pulls it back out)."""
    world, ctl, pair = rig.make_pair(OMX, home=START)
    normals, offsets = OMX.keepout_planes()
    lead, follow, clearance, contacts = np.inf, np.inf, np.inf, set()
    for k in range(3000):
        # three times the usual hand stiffness: several N*m toward the fold at the start
        world.set_hand_torque("leader", 3.0 * rig.hand_torque(world, ctl, TARGET))
        pair.tick()
        ql, qf = world.joint_positions("leader"), world.joint_positions("follower")
        lead = min(lead, float((offsets - normals @ ql).min()))
        follow = min(follow, float((offsets - normals @ qf).min()))
        contacts.update(_self_contacts(world.model, world.data, "arm_follower"))
        if k % 5 == 0:
            clearance = min(clearance, probe.min_clearance(qf))
    print(f"leader {lead:+.3f} rad, follower {follow:+.4f} rad from the plane; follower clearance "
          f"{clearance * 1e3:+.1f} mm")
    assert ctl.mode == "teleop"
    assert lead < -0.05, f"the hand did not push the leader into the keep-out ({lead:+.3f} rad)"
    assert follow > 0.0, f"the follower went {-follow:.4f} rad past the plane"
    assert not contacts and clearance > 0.005, (contacts, clearance)
