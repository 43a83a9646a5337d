"""Chunk safety against a real `biact arm-driver` process (MuJoCo world, 1 kHz loop) over Zenoh on loopback:
whatever a chunk says, the follower stays within its position limits and the commanded current within its cap
(issue 12, finding 1).

1. The fault-injection chunk (positions at the current pose, velocity and torque references 1e4) is rejected
   with its reason counted in status, and the follower does not move; so is a chunk whose positions fold the
   arm into itself (past the robot's self-collision keep-out plane by more than the gate's margin).
2. The worst chunks the gate accepts, streamed for seconds each: positions just inside the accepted margin
   past a limit with velocity and torque at their bounds toward it, the same swinging from one limit to the
   other, torque or velocity alone at their bounds, position-only chunks swinging between the limits at
   vel_limit and jumping from one limit to the other every row, and the same aimed into the arm's own base:
   positions just inside the accepted margin past the keep-out plane, the gripper open, with velocity and
   torque at their bounds into it. Positions that would lie further inside the keep-out than the gate accepts
   are moved back along its normal to just inside the margin. Every chunk must be accepted (or the test
   proves nothing); the largest excursion past a joint limit and past the keep-out plane, the smallest
   clearance between the arm's own links (MuJoCo's geometry at the reported poses) and the largest commanded
   current are measured from the driver's own state blocks. No joint may pass its limit, the follower may
   not pass the plane, and its links never touch.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from common import keys, xm430
from common.messages import ActionChunk, Command, JointStateBlock
from common.transport import TypedPublisher, TypedSubscriber, query_status
from services.arm_driver.config import ChunkConfig
from services.arm_driver.control import JointLimiter, load_robot_config
from sim.self_collision import SelfContactProbe

RIG, ARM = "omx", "main"
ROBOT = load_robot_config("omx")
LO, HI = ROBOT.array("pos_min"), ROBOT.array("pos_max")
CURRENT_LIMIT = ROBOT.array("current_limit")
# The bus rounds Goal_Current to its register's LSB: the controller's cap of 1.0 A (the gripper) goes out as
# 372 LSB = 1.00068 A. What the driver reports is what the bus sent, so allow that half LSB.
QUANTUM = xm430.AMP_PER_LSB / 2
NORMALS, OFFSETS = ROBOT.keepout_planes()
assert len(OFFSETS), "the OMX config has a self-collision keep-out"
_C = ChunkConfig()
# just inside what the gate accepts (see ArmLimits.for_robot)
MARGIN = 0.999 * _C.limit_margin
VEL = 0.999 * (1 + _C.ref_tolerance) * ROBOT.array("vel_limit")
TAU = 0.999 * (1 + _C.ref_tolerance) * ROBOT.array("k_t") * CURRENT_LIMIT
K, DT_NS = 100, 10_000_000  # 1 s chunks at 100 Hz, as the policy server sends
# the wrist folded back onto the upper arm and link 1 (MuJoCo has the links in contact there), gripper open
FOLD = np.array([0.0, 0.0, 1.0, 1.8, HI[-1]])
FOLD_BEHIND = np.array([2.8, 0.0, 0.78, 1.44, HI[-1]])  # over the long side of the base, behind the arm


def accepted(pos: np.ndarray) -> np.ndarray:
    """Position rows [K, J] moved back along each keep-out normal to just inside the margin the gate accepts
    past the plane (rows already there are left alone), within the accepted joint box."""
    pos = pos.copy()
    for _ in range(5):
        past = pos @ NORMALS.T - OFFSETS - MARGIN  # [K, planes], > 0: the gate would refuse the row
        pos -= np.maximum(past, 0.0) @ NORMALS
        np.clip(pos, LO - MARGIN, HI + MARGIN, out=pos)
    assert np.all(pos @ NORMALS.T - OFFSETS < _C.limit_margin)
    return pos




class Link:
    def __init__(self, session) -> None:  # noqa: ANN001
        self.session = session
        self.blocks = TypedSubscriber(session, keys.state(RIG, ARM), JointStateBlock, queue_size=100_000)
        self.chunks = TypedPublisher(session, keys.chunk(RIG, ARM))
        self.cmd = TypedPublisher(session, keys.cmd(RIG))
        self.seen: list[JointStateBlock] = []

    def pump(self) -> list[JointStateBlock]:
        new = [m for m, _ in self.blocks.drain()]
        self.seen += new
        return new

    def latest(self, timeout: float = 30.0) -> JointStateBlock:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump()
            if self.seen:
                return self.seen[-1]
            time.sleep(0.01)
        raise AssertionError("no state block from the driver")

    def counters(self) -> dict[str, int]:
        st = query_status(self.session, keys.status(RIG, "arm_driver"))
        assert len(st) == 1
        return st[0].counters

    def send(self, ref: np.ndarray, fields: list[str] | None = None) -> None:
        b = self.latest()
        self.chunks.put(ActionChunk(rig=RIG, arm=ARM, joints=list(b.joints), model="worst", obs_t_ns=b.t_ns,
                                    t0_ns=b.t_ns, dt_ns=DT_NS, ref=ref,
                                    fields=fields or ["pos", "vel", "tau"]))


@pytest.fixture(scope="module")
def link(session) -> Link:  # noqa: ANN001
    lk = Link(session)
    time.sleep(0.3)  # declarations reach the driver
    lk.latest()
    lk.cmd.put(Command(rig=RIG, mode="autonomous", reason="chunk safety test"))
    end = time.monotonic() + 10
    while time.monotonic() < end and lk.latest().mode != "hold":  # autonomous holds until a chunk covers now
        time.sleep(0.02)
    assert lk.latest().mode == "hold"
    # The arm sagged while the driver started idle (no current): let the hold settle it on sim time
    # (a loaded machine slows the world, so wall time would cut the settling short).
    held = lk.latest().t_ns
    end = time.monotonic() + 40
    while time.monotonic() < end and lk.latest().t_ns - held < 2_000_000_000:
        time.sleep(0.05)
    assert lk.latest().t_ns - held >= 2_000_000_000, "the world did not run 2 s in 40 s"
    return lk


def test_a_chunk_with_huge_velocity_and_torque_is_rejected_and_moves_nothing(link) -> None:  # noqa: ANN001
    start = link.latest().follower.pos[-1].copy()
    before = link.counters()
    for _ in range(10):
        ref = np.zeros((K, 3, 5))
        ref[:, 0, :] = link.latest().follower.pos[-1]
        ref[:, 1:, :] = 1e4
        link.send(ref)
        time.sleep(0.1)
    for _ in range(5):  # positions past the keep-out plane by twice the gate's margin, fields otherwise tame
        ref = np.zeros((K, 3, 5))
        ref[:, 0, :] = accepted(np.tile(FOLD, (K, 1))) + 2 * _C.limit_margin * NORMALS[0]
        link.send(ref)
        time.sleep(0.1)
    c = link.counters()
    reason = "chunk.main.rejected.vel_out_of_limits"
    assert c.get(reason, 0) - before.get(reason, 0) == 10
    reason = "chunk.main.rejected.self_collision"
    assert c.get(reason, 0) - before.get(reason, 0) == 5
    assert c.get("chunk.main.accepted", 0) == before.get("chunk.main.accepted", 0)
    now = link.latest()
    assert now.mode == "hold" and np.all(np.abs(now.follower.pos[-1] - start) < 0.02)


def _worst(pattern: str, step: int, pos_now: np.ndarray) -> tuple[np.ndarray, list[str]]:
    ref, fields = _worst_raw(pattern, step, pos_now)
    ref[:, 0, :] = accepted(ref[:, 0, :])
    return ref, fields


def _worst_raw(pattern: str, step: int, pos_now: np.ndarray) -> tuple[np.ndarray, list[str]]:
    ref = np.zeros((K, 3, 5))
    up = step % 2 == 0
    if pattern in ("all_up", "all_down", "swing"):
        toward_hi = pattern == "all_up" or (pattern == "swing" and up)
        ref[:, 0, :] = HI + MARGIN if toward_hi else LO - MARGIN
        ref[:, 1, :] = VEL if toward_hi else -VEL
        ref[:, 2, :] = -TAU if toward_hi else TAU  # a positive leader torque pushes the follower down
        return ref, ["pos", "vel", "tau"]
    if pattern in ("fold", "fold_behind", "fold_swing"):
        # into the base: velocity and torque at their bounds along the plane's normal, the gripper opening
        target = FOLD_BEHIND if pattern == "fold_behind" or (pattern == "fold_swing" and not up) else FOLD
        toward = np.sign(NORMALS[0])
        toward[-1] = 1.0
        ref[:, 0, :] = target
        ref[:, 1, :] = VEL * toward
        ref[:, 2, :] = -TAU * toward
        return ref, ["pos", "vel", "tau"]
    if pattern == "fold_pos_only_jump":  # every row from the home pose to the fold and back
        ref[:, 0, :] = np.where((np.arange(K) % 2 == 0)[:, None], np.array([0.0, -0.2, 0.3, 0.5, 0.2]), FOLD)
        return ref, ["pos"]
    if pattern in ("tau_up", "tau_down"):
        ref[:, 0, :] = pos_now
        ref[:, 2, :] = -TAU if pattern == "tau_up" else TAU
        return ref, ["pos", "vel", "tau"]
    if pattern in ("vel_up", "vel_down"):
        ref[:, 0, :] = pos_now
        ref[:, 1, :] = VEL if pattern == "vel_up" else -VEL
        return ref, ["pos", "vel", "tau"]
    assert pattern in ("pos_only_swing", "pos_only_jump")
    a, b = (LO - MARGIN, HI + MARGIN) if up else (HI + MARGIN, LO - MARGIN)
    if pattern == "pos_only_swing":  # from one limit to the other at vel_limit, and back
        step_rad = 0.999 * VEL * DT_NS * 1e-9
        ref[:, 0, :] = a + np.clip(np.arange(K)[:, None] * step_rad, 0.0, np.abs(b - a)) * np.sign(b - a)
    else:  # every row at the other limit: a derived velocity of hundreds of rad/s
        ref[:, 0, :] = np.where((np.arange(K) % 2 == 0)[:, None], a, b)
    return ref, ["pos"]


PATTERNS = {  # pattern -> seconds
    "all_down": 2.0, "all_up": 2.0, "swing": 4.0, "tau_up": 1.5, "tau_down": 1.5, "vel_up": 1.5,
    "vel_down": 1.5, "pos_only_swing": 4.0, "pos_only_jump": 2.0, "fold": 2.0, "fold_behind": 2.0,
    "fold_swing": 4.0, "fold_pos_only_jump": 2.0,
}


def test_worst_valid_chunks_keep_the_follower_within_its_limits(link) -> None:  # noqa: ANN001
    probe = SelfContactProbe("omx")
    report = {}
    for pattern, seconds in PATTERNS.items():
        before = link.counters()
        t_start = link.latest().t_ns
        link.seen.clear()
        sent = 0
        # by sim time (the driver's t_ns): a loaded machine slows the world, not the test's coverage
        wall_end = time.monotonic() + 20 * seconds
        while time.monotonic() < wall_end:
            b = link.latest()
            elapsed = (b.t_ns - t_start) / 1e9
            if elapsed >= seconds:
                break
            ref, fields = _worst(pattern, int(elapsed), b.follower.pos[-1])
            link.send(ref, fields)
            sent += 1
            time.sleep(0.1)
        end = time.monotonic() + 10.0  # the last chunks may still be on their way on a loaded machine
        while True:
            time.sleep(0.3)
            c = link.counters()
            accepted = c.get("chunk.main.accepted", 0) - before.get("chunk.main.accepted", 0)
            if accepted >= sent or time.monotonic() > end:
                break
        link.pump()
        rejected = {k: v - before.get(k, 0) for k, v in c.items()
                    if ".rejected." in k and v != before.get(k, 0)}
        assert accepted == sent and not rejected, f"{pattern}: {accepted}/{sent} accepted, {rejected}"
        blocks = [b for b in link.seen if b.t_ns > t_start and b.mode == "autonomous"]
        assert len(blocks) > 90 * seconds, f"{pattern}: only {len(blocks)} autonomous blocks"
        pos = np.concatenate([b.follower.pos for b in blocks])
        cur = np.concatenate([b.follower.i_cmd for b in blocks])
        excursion = np.maximum(pos - HI, LO - pos).max(axis=0)  # > 0: past a limit
        past_plane = float((pos @ NORMALS.T - OFFSETS).max())  # > 0: past the keep-out plane
        # samples where the plane's wall or braking envelope could act (the limiter's own test, on the
        # reported state): where none could, nothing the keep-out does explains an excursion
        lim = JointLimiter(ROBOT, 1)
        vel = np.concatenate([b.follower.vel for b in blocks])
        dist, speed = OFFSETS - pos @ NORMALS.T, vel @ NORMALS.T
        engaged = int(np.sum((speed**2 - lim.plane_two_a[0] * dist > -lim.plane_two_a[0] * ROBOT.walls.margin)
                             .any(axis=1)))
        clearance = min(probe.min_clearance(q) for q in pos[::5])  # every fifth reported pose
        report[pattern] = (excursion.max(), (np.abs(cur).max(axis=0) / CURRENT_LIMIT).max(), past_plane,
                           clearance)
        print(f"{pattern:>18}: largest excursion {excursion.max():+.4f} rad (per joint "
              f"{np.round(excursion, 4)}), past the keep-out {past_plane:+.4f} rad, link clearance "
              f"{clearance * 1e3:+.1f} mm, peak |i_cmd| / cap {report[pattern][1]:.3f}, keep-out could "
              f"act at {engaged} of {len(pos)} samples")
        assert np.all(excursion <= 0.0), f"{pattern}: past a limit by {np.round(excursion, 4)}"
        assert past_plane <= 0.0, f"{pattern}: {past_plane:.4f} rad past the keep-out plane"
        assert clearance > 0.0, f"{pattern}: the arm's links touched ({clearance * 1e3:+.1f} mm)"
        assert np.all(np.abs(cur) <= CURRENT_LIMIT + QUANTUM), f"{pattern}: current over the cap"
    # the test drove the arm hard: somewhere the current reached its cap, a joint came close to a limit, and
    # the follower reached the keep-out's soft wall
    assert max(r[1] for r in report.values()) > 0.95
    assert max(r[0] for r in report.values()) > -0.05
    assert max(r[2] for r in report.values()) > -ROBOT.walls.margin
    worst = min(report, key=lambda p: report[p][3])
    print(f"overall: largest excursion {max(r[0] for r in report.values()):+.4f} rad, past the keep-out "
          f"{max(r[2] for r in report.values()):+.4f} rad, smallest link clearance "
          f"{report[worst][3] * 1e3:+.1f} mm ({worst})")
