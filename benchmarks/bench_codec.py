"""`biact bench codec`: encode and decode time per message type, and bytes on the wire.

Each message is built at its deployment size (a 10-sample state block of J joints, a 100-row chunk, a 67 KB
JPEG frame ...). Times are medians over several timed batches, so a VM freeze in one batch does not move them.
Target (DESIGN.md §10): codec overhead <= 50 µs per state block.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import statistics
import time
from collections.abc import Callable, Iterator

import msgpack
import numpy as np

from common import messages as m
from common.report import print_table

STATE_TARGET_US = 50.0


def sample_messages(joints: int = 5) -> dict[str, object]:
    """One message of each type at deployment size (also used by bench_zenoh)."""
    rng = np.random.default_rng(0)
    names = [f"j{i + 1}" for i in range(joints)]

    def sig() -> m.ArmSignals:
        return m.ArmSignals(**{s: rng.standard_normal((10, joints)) for s in m.SIGNALS})

    return {
        "JointStateBlock": m.JointStateBlock(
            seq=1,
            t_ns=time.time_ns(),
            rig="rig1",
            arm="left",
            joints=names,
            first_tick=12345,
            n=10,
            mode="teleop",
            leader=sig(),
            follower=sig(),
        ),
        "ActionChunk": m.ActionChunk(
            seq=1,
            t_ns=time.time_ns(),
            rig="rig1",
            arm="left",
            joints=names,
            model="bi_act_0001",
            obs_t_ns=1,
            t0_ns=2,
            ref=rng.standard_normal((100, 3, joints)).astype(np.float32),
        ),
        "CameraFrame": m.CameraFrame(
            seq=1,
            t_ns=time.time_ns(),
            rig="rig1",
            camera="top",
            encoding="jpeg",
            width=640,
            height=360,
            data=rng.integers(0, 256, 67_000, dtype=np.uint8).tobytes(),
        ),
        "Command": m.Command(
            seq=1, t_ns=time.time_ns(), rig="rig1", mode="autonomous", arms=["left"], reason="operator"
        ),
        "EpisodeEvent": m.EpisodeEvent(
            seq=1,
            t_ns=time.time_ns(),
            rig="rig1",
            event="start",
            episode="ep_0001",
            task="pick_ball",
            meta={"operator": "a", "n": 3},
        ),
        "Clock": m.Clock(seq=1, t_ns=time.time_ns(), rig="rig1", tick=123456),
        "WorldState": m.WorldState(
            seq=1,
            t_ns=time.time_ns(),
            rig="rig1",
            model="3f2a9c",
            tick=123456,
            qpos=rng.standard_normal(2 * joints + 7),
        ),
        "Status": m.Status(
            seq=1,
            t_ns=time.time_ns(),
            service="arm_driver",
            rig="rig1",
            state="running",
            counters={"invalid": 0, "dropped": 2, "ticks": 100000},
            stats={"median_period_ms": 1.0, "max_dt_ms": 3.2},
            faults=[],
        ),
    }


@contextlib.contextmanager
def state_path(path: str) -> Iterator[None]:
    """Within: state blocks take `path`, "c" (common/_wirefast.c) or "python" (its pure-Python twin)."""
    saved = m._encode_state, m._decode_state
    if path == "python":
        m._encode_state = m._decode_state = None
    try:
        yield
    finally:
        m._encode_state, m._decode_state = saved


def state_paths() -> tuple[str, ...]:
    """The state-block paths this install has: both when the C extension was built, else Python only."""
    return ("c", "python") if m._wirefast is not None else ("python",)


def time_per_call(fn: Callable[[], object], iterations: int, repeats: int) -> float:
    """Median seconds per call over `repeats` batches of `iterations` calls."""
    per_call = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(iterations):
            fn()
        per_call.append((time.perf_counter() - t0) / iterations)
    return statistics.median(per_call)


def measure(joints: int = 5, iterations: int = 2000, repeats: int = 7) -> list[tuple[str, int, float, float]]:
    """(message, wire bytes, encode µs, decode µs) per message type."""
    rows = []
    for name, msg in sample_messages(joints).items():
        data = m.encode(msg)
        cls = type(msg)
        # Big frames copy 67 KB per call; fewer iterations keep the run short without changing the median.
        n = max(10, iterations // 20) if len(data) > 10_000 else iterations
        enc = time_per_call(lambda msg=msg: m.encode(msg), n, repeats)
        dec = time_per_call(lambda data=data, cls=cls: m.decode(data, cls), n, repeats)
        rows.append((name, len(data), enc * 1e6, dec * 1e6))
    return rows


def time_after_idle(fn: Callable[[], object], idle_s: float, calls: int) -> float:
    """Median seconds per call when each call follows `idle_s` of sleep, as in a 100 Hz subscriber: the core
    wakes from idle with cold caches, which is what a service pays per message in the real pipeline."""
    fn()
    per_call = []
    for _ in range(calls):
        time.sleep(idle_s)
        t0 = time.perf_counter()
        fn()
        per_call.append(time.perf_counter() - t0)
    return statistics.median(per_call)


def off_layout_rows(block: m.JointStateBlock, iterations: int, repeats: int) -> list[tuple[str, ...]]:
    """Blocks the fixed layout does not carry: one with minimal-width envelope ints (another encoder, or a
    recording made before the fixed layout; decode only, as nothing here writes them) and one with faults."""
    minimal = msgpack.packb(msgpack.unpackb(m.encode(block)), use_bin_type=True)
    faulted = copy.deepcopy(block)
    faulted.faults = ["overload"]
    faulted_data = m.encode(faulted)
    dec = time_per_call(lambda: m.decode(minimal, m.JointStateBlock), iterations, repeats) * 1e6
    rows = [("minimal-width ints", "-", f"{dec:.1f}", "-")]
    enc = time_per_call(lambda: m.encode(faulted), iterations, repeats) * 1e6
    dec = time_per_call(lambda: m.decode(faulted_data, m.JointStateBlock), iterations, repeats) * 1e6
    rows.append(("with faults", f"{enc:.1f}", f"{dec:.1f}", f"{enc + dec:.1f}"))
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--joints", type=int, default=5, help="joints per arm (default 5, OpenMANIPULATOR-X)")
    parser.add_argument("--iterations", type=int, default=2000, help="calls per timed batch (default 2000)")
    parser.add_argument("--repeats", type=int, default=7, help="timed batches; the median is reported")
    parser.add_argument(
        "--idle-calls", type=int, default=200, help="state-block calls timed after 10 ms idle (default 200)"
    )


def run(args: argparse.Namespace) -> int:
    rows = measure(args.joints, max(1, args.iterations), max(1, args.repeats))
    table = [(name, size, f"{e:.1f}", f"{d:.1f}", f"{e + d:.1f}") for name, size, e, d in rows]
    print_table(
        f"codec: msgpack wire format v1, {args.joints} joints, median of {args.repeats} batches",
        ["message", "wire bytes", "encode us", "decode us", "total us"],
        table,
    )
    state = next(r for r in rows if r[0] == "JointStateBlock")
    total = state[2] + state[3]
    verdict = "ok" if total <= STATE_TARGET_US else "OVER"
    path = "C, common/_wirefast.c" if m._wirefast is not None else "Python: common._wirefast not built"
    print(f"state block codec overhead {total:.1f} us ({path}; target <= {STATE_TARGET_US:.0f} us): "
          f"{verdict}")
    msg = sample_messages(args.joints)["JointStateBlock"]
    data = m.encode(msg)
    hot_rows = []
    for path in state_paths():
        with state_path(path):
            enc = time_per_call(lambda: m.encode(msg), max(1, args.iterations), max(1, args.repeats)) * 1e6
            dec = time_per_call(lambda: m.decode(data, type(msg)), max(1, args.iterations),
                                max(1, args.repeats)) * 1e6
        hot_rows.append((path, f"{enc:.1f}", f"{dec:.1f}", f"{enc + dec:.1f}"))
    print_table("state block, hot loop, side by side: the C path and its pure-Python twin",
                ["path", "encode us", "decode us", "total us"], hot_rows)
    print_table("state block off the fixed layout, hot loop: the generic path (field rules, msgpack)",
                ["block", "encode us", "decode us", "total us"],
                off_layout_rows(msg, max(1, args.iterations), max(1, args.repeats)))
    if args.idle_calls > 0:
        from common.realtime import hold_wake_latency, release_wake_latency

        idle_rows = []
        for held in (False, True):
            if held and not hold_wake_latency(0):
                break  # not permitted (needs write access to /dev/cpu_dma_latency): default rows only
            try:
                for path in state_paths():
                    with state_path(path):
                        enc = time_after_idle(lambda: m.encode(msg), 0.01, args.idle_calls) * 1e6
                        dec = time_after_idle(lambda: m.decode(data, type(msg)), 0.01, args.idle_calls) * 1e6
                    idle_rows.append((
                        "wake-latency hold 0 us (PM QoS)" if held else "kernel default idle", path,
                        f"{enc:.1f}", f"{dec:.1f}", f"{enc + dec:.1f}",
                    ))
            finally:
                if held:
                    release_wake_latency()
        print_table(
            "state block after 10 ms idle (each call follows a sleep, as at 100 messages/s), side by side",
            ["idle states", "path", "encode us", "decode us", "total us"],
            idle_rows,
        )
    return 0
