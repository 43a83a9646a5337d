"""The arm-driver service end to end: a real `biact arm-driver` process (MuJoCo world, 1 kHz loop) talking
real Zenoh on loopback to this test process and to a chunk publisher in a third process.

Tests run in file order against one driver process (module fixture): stream completeness, chunk following,
the watchdog after the publisher is killed, estop, then garbage on every subscribed key.
"""

from __future__ import annotations

import select
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from common import keys
from common.messages import ActionChunk, Command, EpisodeEvent, JointStateBlock, encode
from common.transport import TypedPublisher, TypedSubscriber, query_status

RIG, ARM = "omx", "main"
J1_DELTA = 0.3  # rad the chunk path moves joint 1
PATH_S = 1.5  # s it takes


class Blocks:
    """Collects state blocks in the test process."""

    def __init__(self, session) -> None:  # noqa: ANN001
        self.sub = TypedSubscriber(session, keys.state(RIG, ARM), JointStateBlock, queue_size=100_000)
        self.items: list[JointStateBlock] = []

    def pump(self) -> list[JointStateBlock]:
        new = [m for m, _ in self.sub.drain()]
        self.items += new
        return new

    def wait(self, pred, timeout: float = 10.0) -> JointStateBlock | None:  # noqa: ANN001
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for b in self.pump():
                if pred(b):
                    return b
            time.sleep(0.01)
        return None

    def latest(self, timeout: float = 5.0) -> JointStateBlock:
        b = self.wait(lambda b: True, timeout)
        assert b is not None, "no state block arrived"
        return b


@pytest.fixture(scope="module")
def blocks(session) -> Blocks:  # noqa: ANN001
    return Blocks(session)


def send_command(session, mode: str) -> None:  # noqa: ANN001
    pub = TypedPublisher(session, keys.cmd(RIG))
    time.sleep(0.1)  # let the declaration reach the driver
    pub.put(Command(rig=RIG, mode=mode, arms=[], reason="test"))
    pub.undeclare()


def test_every_sample_arrives_for_10_s(driver_proc, blocks) -> None:  # noqa: ANN001
    blocks.latest(timeout=30.0)  # the driver is up
    blocks.items.clear()
    # 10 s of loop time = 10 000 samples; wall time may be longer on a loaded machine (the loop re-bases
    # after a freeze, it never bursts), so collect by samples, not by the wall clock
    t_end = time.monotonic() + 60.0
    while time.monotonic() < t_end and (len(blocks.items) < 1000):
        blocks.pump()
        time.sleep(0.05)
    got = blocks.items[:1000]
    ticks = np.array([b.first_tick for b in got])
    assert len(got) == 1000, f"only {len(got)} blocks in 60 s"
    assert all(b.n == 10 and b.follower.pos.shape == (10, 5) for b in got)
    assert np.all(np.diff(ticks) == 10), f"gaps or duplicates at {np.nonzero(np.diff(ticks) != 10)[0][:5]}"
    assert ticks[-1] + 10 - ticks[0] == 10_000
    assert all(np.diff([b.t_ns for b in got]) == 10_000_000)  # sim time: 1 ms per tick, 10 per block


PUBLISHER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from common import keys
    from common.messages import ActionChunk, JointStateBlock
    from common.transport import TransportConfig, TypedPublisher, TypedSubscriber, open_session
    endpoint, delta, path_s = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    s = open_session(TransportConfig(connect=[endpoint]))
    sub = TypedSubscriber(s, keys.state("omx", "main"), JointStateBlock, queue_size=10)
    pub = TypedPublisher(s, keys.chunk("omx", "main"))
    first = None
    idle_since = time.monotonic()
    while True:
        item = sub.recv(timeout=1.0)
        if item is None:
            if time.monotonic() - idle_since > 30:
                sys.exit("no state blocks for 30 s")  # never outlive a dead driver
            continue
        idle_since = time.monotonic()
        b = item[0]
        for m, _ in sub.drain():
            b = m
        if first is None:
            first = b
            start, t_start = first.follower.pos[-1].copy(), first.t_ns + 20_000_000
            print("start", t_start, flush=True)
        k = 30
        t0 = b.t_ns + 10_000_000
        t = t0 + np.arange(k) * 10_000_000
        s_ = np.clip((t - t_start) / (path_s * 1e9), 0.0, 1.0)
        ref = np.zeros((k, 3, 5))
        ref[:, 0, :] = start
        ref[:, 0, 0] += delta * s_
        ref[:, 1, 0] = np.where((s_ > 0) & (s_ < 1), delta / path_s, 0.0)
        pub.put(ActionChunk(rig="omx", arm="main", joints=list(b.joints), model="test", obs_t_ns=b.t_ns,
                            t0_ns=t0, dt_ns=10_000_000, ref=ref))
        time.sleep(0.05)
""")


@pytest.fixture(scope="module")
def publisher(driver_proc):  # noqa: ANN001, ANN201
    proc = subprocess.Popen(
        [sys.executable, "-c", PUBLISHER, driver_proc.endpoint, str(J1_DELTA), str(PATH_S)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    yield proc
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_chunks_from_another_process_move_the_follower(session, blocks, publisher) -> None:  # noqa: ANN001
    send_command(session, "autonomous")
    ready, _, _ = select.select([publisher.stdout], [], [], 30.0)
    assert ready, "the chunk publisher never saw a state block"
    line = publisher.stdout.readline().decode()
    assert line.startswith("start"), line
    t_start = int(line.split()[1])
    assert blocks.wait(lambda b: b.mode == "autonomous", timeout=10.0) is not None
    start = blocks.latest().follower.pos[-1].copy()
    done = blocks.wait(lambda b: b.t_ns > t_start + int((PATH_S + 0.5) * 1e9), timeout=20.0)
    assert done is not None
    moved = done.follower.pos[-1] - start
    assert abs(moved[0] - J1_DELTA) < 0.1 * J1_DELTA, f"joint 1 moved {moved[0]:.3f} rad, wanted {J1_DELTA}"
    assert np.all(np.abs(moved[1:4]) < 0.05)
    # along the way, not just at the end: the follower tracked the time-indexed path
    errs = []
    for b in blocks.items:
        if t_start + 0.2e9 < b.t_ns < t_start + PATH_S * 1e9 and b.mode == "autonomous":
            want = start[0] + J1_DELTA * (b.t_ns - t_start) / (PATH_S * 1e9)
            errs.append(abs(b.follower.pos[0, 0] - want))
    assert len(errs) > 50 and np.median(errs) < 0.05, f"median tracking error {np.median(errs):.3f} rad"


def test_killing_the_publisher_holds_within_the_timeout(blocks, publisher) -> None:  # noqa: ANN001
    publisher.kill()
    publisher.wait()
    t_kill = blocks.latest().t_ns
    held = blocks.wait(lambda b: b.mode == "hold", timeout=10.0)
    assert held is not None, "the follower never went to hold"
    # the last chunk covered at most 0.3 s ahead; the timeout is 0.2 s; plus delivery slack
    assert held.t_ns - t_kill < int((0.3 + 0.2 + 0.3) * 1e9)
    later = blocks.wait(lambda b: b.t_ns > held.t_ns + 500_000_000, timeout=10.0)
    assert later is not None and later.mode == "hold"
    assert np.all(np.abs(later.follower.pos[-1] - held.follower.pos[-1]) < 0.02)  # it holds still


def test_estop_drops_current_to_zero_at_once(session, blocks) -> None:  # noqa: ANN001
    send_command(session, "autonomous")  # current flowing again (hold also drives current)
    before = blocks.wait(lambda b: b.mode in ("hold", "autonomous") and np.abs(b.follower.i_cmd).sum() > 0)
    assert before is not None
    send_command(session, "estop")
    first = blocks.wait(lambda b: b.mode == "estop", timeout=5.0)
    assert first is not None
    for arm in (first.leader, first.follower):
        zero = np.all(arm.i_cmd == 0.0, axis=1)
        k = int(np.argmax(zero))
        assert zero[k] and zero[k:].all(), "current must be zero from the estop tick on"
    nxt = blocks.wait(lambda b: b.first_tick >= first.first_tick + 10, timeout=5.0)
    assert nxt is not None and nxt.mode == "estop"
    assert np.all(nxt.leader.i_cmd == 0.0) and np.all(nxt.follower.i_cmd == 0.0)


def test_garbage_on_every_key_is_counted_and_the_loop_runs_on(session, blocks) -> None:  # noqa: ANN001
    before = blocks.latest()
    good = ActionChunk(
        rig=RIG,
        arm=ARM,
        joints=list(before.joints),
        model="g",
        obs_t_ns=before.t_ns,
        t0_ns=before.t_ns,
        dt_ns=10_000_000,
        ref=np.zeros((5, 3, 5)),
    )
    far = np.zeros((5, 3, 5))
    far[:, 0, 0] = 50.0  # far outside joint 1's limits
    bad_chunks = [
        ActionChunk(
            rig=RIG,
            arm=ARM,
            joints=["a", "b", "c", "d", "e"],
            model="g",
            obs_t_ns=0,
            t0_ns=before.t_ns,
            dt_ns=10_000_000,
            ref=np.zeros((5, 3, 5)),
        ),
        ActionChunk(
            rig=RIG,
            arm=ARM,
            joints=list(before.joints),
            model="g",
            obs_t_ns=0,
            t0_ns=before.t_ns,
            dt_ns=10_000_000,
            ref=far,
        ),
        ActionChunk(
            rig=RIG,
            arm=ARM,
            joints=list(before.joints),
            model="g",
            obs_t_ns=0,
            t0_ns=before.t_ns + 3600 * 10**9,
            dt_ns=10_000_000,
            ref=np.zeros((5, 3, 5)),
        ),
    ]
    garbage = [
        b"",
        b"\x00" * 7,
        b"not msgpack at all",
        encode(good)[:-5],
        encode(good).replace(b"ActionChunk", b"ActionChunX"),
    ]
    pubs = {k: TypedPublisher(session, k) for k in (keys.chunk(RIG, ARM), keys.cmd(RIG), keys.episode(RIG))}
    time.sleep(0.2)
    for pub in pubs.values():
        for g in garbage:
            pub.put_bytes(g)
        # a valid message of the wrong type on this key
        pub.put_bytes(
            encode(EpisodeEvent(rig=RIG, event="start", episode="x")) if "chunk" in pub.key else encode(good)
        )
    for c in bad_chunks:
        pubs[keys.chunk(RIG, ARM)].put(c)
    pubs[keys.cmd(RIG)].put(Command(rig="other_rig", mode="teleop"))
    time.sleep(0.5)
    st = query_status(session, keys.status(RIG, "arm_driver"))
    assert len(st) == 1
    c = st[0].counters
    assert c["chunk.main.invalid"] >= len(garbage) + 1
    assert c["cmd.invalid"] >= len(garbage) + 1
    assert c["episode.invalid"] >= len(garbage) + 1
    for reason in ("wrong_joints", "out_of_limits", "bad_time"):
        assert c.get(f"chunk.main.rejected.{reason}", 0) >= 1, reason
    assert c.get("cmd.misplaced.wrong_rig", 0) >= 1  # another rig's command: dropped by the subscriber
    assert "loop.median_period_s" in st[0].stats
    # the loop is alive and nothing moved it out of estop
    after = blocks.wait(lambda b: b.first_tick > before.first_tick + 200, timeout=10.0)
    assert after is not None and after.mode == "estop"
    assert np.all(after.follower.i_cmd == 0.0)
    for pub in pubs.values():
        pub.undeclare()


def test_presence_clock_and_world_state(session) -> None:  # noqa: ANN001
    from common.messages import Clock, WorldState
    from common.transport import alive_now

    assert alive_now(session, keys.alive(RIG, "arm_driver")) == [keys.alive(RIG, "arm_driver")]
    clock = TypedSubscriber(session, keys.clock(RIG), Clock, queue_size=10_000)
    world = TypedSubscriber(session, keys.world(RIG), WorldState, queue_size=10_000)
    time.sleep(1.0)
    ticks = [m.tick for m, _ in clock.drain()]
    states = [m for m, _ in world.drain()]
    assert len(ticks) > 20 and all(np.diff(ticks) == 10)  # 100/s, every 10th tick
    assert len(states) > 10 and states[-1].qpos.ndim == 1 and len(states[-1].model) == 64
    assert all(np.diff([s.tick for s in states]) == 20)  # world_rate_hz = 50 in the test deployment
    clock.undeclare()
    world.undeclare()


def test_episode_start_and_stop_over_zenoh(session, blocks) -> None:  # noqa: ANN001
    marks = TypedSubscriber(session, keys.episode(RIG), EpisodeEvent, queue_size=1000)
    ev = TypedPublisher(session, keys.episode(RIG))
    time.sleep(0.2)
    ev.put(EpisodeEvent(rig=RIG, event="start", episode="z1", task="pick_place", meta={"seed": 2}))
    time.sleep(0.5)
    assert blocks.latest().mode == "estop"  # an episode never re-arms an estopped arm
    send_command(session, "teleop")  # the operator's explicit command does
    ev.put(EpisodeEvent(rig=RIG, event="start", episode="z2", task="pick_place", meta={"seed": 2}))
    assert blocks.wait(lambda b: b.mode == "teleop", timeout=10.0) is not None
    time.sleep(0.5)
    ev.put(EpisodeEvent(rig=RIG, event="stop", episode="z2", task="pick_place"))
    end = time.monotonic() + 10
    final = None
    while final is None and time.monotonic() < end:
        item = marks.recv(timeout=0.5)
        if item and item[0].event == "mark" and item[0].meta.get("final") and item[0].episode == "z2":
            final = item[0]
    assert final is not None and final.meta["object"] == "foam_ball" and final.meta["success"] == 0
    assert blocks.wait(lambda b: b.mode == "hold", timeout=10.0) is not None
    marks.undeclare()
    ev.undeclare()
