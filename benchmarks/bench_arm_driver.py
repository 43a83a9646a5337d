"""`biact bench arm-driver`: the arm driver service's 1 kHz loop on sim rigs publishing state blocks over
Zenoh, side by side with a bare RateKeeper loop in the same run (DESIGN.md 10): one OMX pair, two OMX pairs
and the ALPHA-alpha pair set (two 7-joint pairs, model compensation), each with its unpaced work per tick.

Target (issue 16): median period 1.000 ms +- 1 %, and ticks over 1.5 ms no more than the bare loop gets
(ratio <= 1.1). The VM this runs on freezes several times a second, so the bare loop's count is the floor;
its runs are interleaved with the driver's (a quarter before each rig and after the last), so load that
comes and goes falls on both. Compare ratios, not tails.
A subscriber in a second process counts the blocks it receives, so publishing is real, not to nobody.
Every rig is built by Rig.build through ArmDriverService.build (services.arm_driver.rig), the same as the
deployed service: `rig_toml(robot, arms)` is the deployment section each row runs.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np

from common.realtime import RateKeeper
from common.report import print_table
from common.transport import TransportConfig, open_session

COUNTER = textwrap.dedent("""
    import sys, time
    from common.transport import TransportConfig, TypedSubscriber, open_session
    from common.messages import JointStateBlock
    s = open_session(TransportConfig(connect=[sys.argv[1]]))
    sub = TypedSubscriber(s, "biact/bench/arm/*/state", JointStateBlock, queue_size=1_000_000)
    print("ready", flush=True)
    sys.stdin.readline()
    time.sleep(0.5)
    print(sub.counters["received"], sub.counters["invalid"], flush=True)
    s.close()
""")


# (row label, robot, arms): the rigs side by side
RIGS = (
    ("OMX, 1 pair", "omx", ("arm",)),
    ("OMX, 2 pairs", "omx", ("left", "right")),
    ("ALPHA-alpha pair set (2 x 7 joints, model comp.)", "alpha", ("left", "right")),
)


def rig_toml(robot: str, arms: tuple[str, ...]) -> str:
    """A one-rig sim deployment with no task and no operator: the pairs under their controllers."""
    tables = "".join(f"[rigs.bench.arms.{a}]\n" for a in arms)
    return f"""
[deployment]
clock = "sim"
[hosts.local]
roles = ["arm"]
[rigs.bench]
host = "local"
robot = "{robot}"
backend = "sim"
task = ""
pace = "realtime"
operator = "none"
world_rate_hz = 100
{tables}"""


def _toml(path: Path, robot: str = "omx", arms: tuple[str, ...] = ("left", "right")) -> Path:
    path.write_text(rig_toml(robot, arms))
    return path


def bare_loop(seconds: float) -> dict[str, float]:
    rk = RateKeeper(1000.0)
    for _ in range(int(seconds * 1000)):
        rk.keep_time()
    return rk.stats()


def driver_loop(seconds: float, endpoint: str, tmp: Path, robot: str = "omx",
                arms: tuple[str, ...] = ("left", "right")) -> tuple[dict[str, float], dict[str, float]]:
    from services.arm_driver.config import load_driver_config
    from services.arm_driver.service import ArmDriverService

    cfg = load_driver_config(_toml(tmp / f"bench_{robot}_{len(arms)}.toml", robot, arms), "bench")
    service = ArmDriverService.build(cfg)
    session = open_session(TransportConfig(listen=[endpoint]))
    service.attach(session)
    counter = subprocess.Popen(
        [sys.executable, "-c", COUNTER, endpoint], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert counter.stdout is not None and counter.stdin is not None
    counter.stdout.readline()
    time.sleep(0.3)
    d = service.driver
    # both pairs under the 4-channel law: the heaviest per-tick work
    for p in d.pairs:
        d.set_mode(p, "teleop")
    original = d.set_mode
    d.set_mode = lambda p, mode, reason="": original(p, "teleop" if mode == "idle" else mode, reason)
    stop = threading.Event()
    try:
        service.run(stop, max_ticks=int(seconds * 1000))
    finally:
        sent = sum(p.block.emitted for p in d.pairs)
        stats = service.pacer.stats()
        service.close()
        counter.stdin.write("\n")
        counter.stdin.flush()
        got = counter.stdout.readline().split()
        counter.wait(timeout=10)
        session.close()
    pub = {
        "sent": float(sent),
        "received": float(got[0]) if got else -1.0,
        "invalid": float(got[1]) if len(got) > 1 else -1.0,
    }
    return stats, pub


def work_per_tick(ticks: int, tmp: Path, robot: str = "omx",
                  arms: tuple[str, ...] = ("left", "right")) -> float:
    """Median compute time of one unpaced tick (every pair + physics), no Zenoh: the loop's spare time."""
    from services.arm_driver.config import load_driver_config
    from services.arm_driver.service import ArmDriverService

    cfg = load_driver_config(_toml(tmp / f"work_{robot}_{len(arms)}.toml", robot, arms), "bench")
    service = ArmDriverService.build(cfg)
    rig = service.rig
    for p in rig.driver.pairs:
        rig.driver.set_mode(p, "teleop")
    times = np.zeros(ticks)
    for i in range(ticks):
        t = time.perf_counter()
        rig.tick(rig.now_ns())
        times[i] = time.perf_counter() - t
        rig.discard_output()  # nobody publishes here: recycle the buffers
    service.close()
    return float(np.median(times))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each loop run (default 10 s)")
    parser.add_argument("--robot", default="all", choices=["all", "omx", "alpha"],
                        help="which rigs beside the bare loop: the OMX ones (one and two pairs), the "
                             "ALPHA-alpha pair set (2 x 7 motors, model-based compensation), or all")


def _sum_stats(parts: list[dict[str, float]]) -> dict[str, float]:
    return {
        "frames": sum(p["frames"] for p in parts),
        "median_period_s": float(np.median([p["median_period_s"] for p in parts])),
        "ticks_over_1p5": sum(p["ticks_over_1p5"] for p in parts),
        "missed": sum(p["missed"] for p in parts),
        "max_dt_s": max(p["max_dt_s"] for p in parts),
    }


def _per_tick(st: dict[str, float]) -> float:
    return st["ticks_over_1p5"] / max(st["frames"], 1.0)


def run(args: argparse.Namespace) -> int:
    import tempfile

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    quarter = args.seconds / 4
    bare_parts: list[dict[str, float]] = []
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, robot, arms in [r for r in RIGS if args.robot in ("all", r[1])]:
            work = work_per_tick(2000, Path(tmp), robot, arms)
            bare_parts.append(bare_loop(quarter))
            drv, pub = driver_loop(args.seconds, endpoint, Path(tmp), robot, arms)
            results.append((label, drv, pub, work))
            print(f"  {label}: done", flush=True)
        bare_parts.append(bare_loop(quarter))
    bare = _sum_stats(bare_parts)
    b = _per_tick(bare)

    def loop_row(name: str, st: dict[str, float], work: str, pub: str) -> list[str]:
        d = _per_tick(st)
        ratio = d / b if b > 0 else float("inf") if d > 0 else 1.0
        err = abs(st["median_period_s"] - 1e-3) / 1e-3
        return [name, f"{st['frames']:.0f}", f"{st['median_period_s'] * 1e3:.4f}", f"{err * 100:.2f}",
                f"{st['ticks_over_1p5']:.0f}", f"{1e4 * d:.1f}", f"{ratio:.2f}", f"{st['missed']:.0f}",
                f"{st['max_dt_s'] * 1e3:.1f}", work, pub]

    rows = [loop_row(f"bare RateKeeper loop ({len(bare_parts)} interleaved runs)", bare, "-", "-")]
    for label, drv, pub, work in results:
        rows.append(loop_row(f"arm driver + Zenoh: {label}", drv, f"{work * 1e6:.0f}",
                             f"{pub['sent']:.0f} / {pub['received']:.0f}"))
    print_table(
        "arm-driver loop, 1 kHz target, side by side in one run (noisy shared VM: compare within this run)",
        ["loop", "ticks", "median ms", "period err %", ">1.5 ms", ">1.5 ms per 10k", "misses vs bare",
         "missed", "max ms", "work/tick us (unpaced)", "blocks sent / received"],
        rows,
    )
    verdict = []
    for label, drv, pub, work in results:
        d = _per_tick(drv)
        ratio = d / b if b > 0 else float("inf") if d > 0 else 1.0
        err = abs(drv["median_period_s"] - 1e-3) / 1e-3
        ok = err <= 0.01 and ratio <= 1.1 and work < 1e-3 and pub["sent"] == pub["received"]
        verdict.append([label, f"{err * 100:.2f} % (<= 1 %)", f"{ratio:.2f} (<= 1.1)",
                        f"{work * 1e6:.0f} us (< 1000)", "yes" if ok else "no"])
    print_table("verdict per rig", ["rig", "median period error", "misses vs bare", "work per tick",
                                    "meets all"], verdict)
    return 0
