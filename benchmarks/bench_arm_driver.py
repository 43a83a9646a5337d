"""`biact bench arm-driver`: the arm driver's 1 kHz loop with two simulated pairs publishing state blocks over
Zenoh, side by side with a bare RateKeeper loop in the same run (DESIGN.md 10).

Target: median period 1.000 ms +- 1 %, and ticks over 1.5 ms no more than the bare loop gets (ratio <= 1.1).
The VM this runs on freezes several times a second, so the bare loop's count is the floor; compare ratios, not
tails.
A subscriber in a second process counts the blocks it receives, so publishing is real, not to nobody.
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


def _toml(path: Path, robot: str = "omx") -> Path:
    path.write_text(f"""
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
[rigs.bench.arms.left]
[rigs.bench.arms.right]
""")
    return path


def bare_loop(seconds: float) -> dict[str, float]:
    rk = RateKeeper(1000.0)
    for _ in range(int(seconds * 1000)):
        rk.keep_time()
    return rk.stats()


def driver_loop(seconds: float, endpoint: str, tmp: Path,
                robot: str = "omx") -> tuple[dict[str, float], dict[str, float]]:
    from services.arm_driver.config import load_driver_config
    from services.arm_driver.service import ArmDriverService

    cfg = load_driver_config(_toml(tmp / "bench.toml", robot), "bench")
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


def work_per_tick(ticks: int, tmp: Path, robot: str = "omx") -> float:
    """Median compute time of one unpaced tick (both pairs + physics), no Zenoh: the loop's spare time."""
    from services.arm_driver.config import load_driver_config
    from services.arm_driver.service import ArmDriverService

    service = ArmDriverService.build(load_driver_config(_toml(tmp / "work.toml", robot), "bench"))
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
    parser.add_argument("--robot", default="omx", choices=["omx", "alpha"],
                        help="the two sim pairs' robot: omx (5 motors per arm) or alpha (ALPHA-alpha, 7 per "
                             "arm, model-based compensation; default omx)")


def run(args: argparse.Namespace) -> int:
    import tempfile

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    with tempfile.TemporaryDirectory() as tmp:
        work = work_per_tick(2000, Path(tmp), args.robot)
        bare1 = bare_loop(args.seconds / 2)
        drv, pub = driver_loop(args.seconds, endpoint, Path(tmp), args.robot)
        bare2 = bare_loop(args.seconds / 2)
    bare = {
        "frames": bare1["frames"] + bare2["frames"],
        "median_period_s": (bare1["median_period_s"] + bare2["median_period_s"]) / 2,
        "ticks_over_1p5": bare1["ticks_over_1p5"] + bare2["ticks_over_1p5"],
        "missed": bare1["missed"] + bare2["missed"],
        "max_dt_s": max(bare1["max_dt_s"], bare2["max_dt_s"]),
    }
    rows = []
    for name, st in (
        ("bare RateKeeper loop (halves before/after)", bare),
        (f"arm driver, 2 sim {args.robot} pairs + Zenoh", drv),
    ):
        per10k = 1e4 * st["ticks_over_1p5"] / max(st["frames"], 1.0)
        rows.append(
            [
                name,
                f"{st['frames']:.0f}",
                f"{st['median_period_s'] * 1e3:.4f}",
                f"{st['ticks_over_1p5']:.0f}",
                f"{per10k:.1f}",
                f"{st['missed']:.0f}",
                f"{st['max_dt_s'] * 1e3:.1f}",
            ]
        )
    print_table(
        "arm-driver loop, 1 kHz target (noisy shared VM: compare within this run)",
        ["loop", "ticks", "median ms", ">1.5 ms", ">1.5 ms per 10k", "missed", "max ms"],
        rows,
    )
    b10k = bare["ticks_over_1p5"] / max(bare["frames"], 1.0)
    d10k = drv["ticks_over_1p5"] / max(drv["frames"], 1.0)
    ratio = d10k / b10k if b10k > 0 else float("inf") if d10k > 0 else 1.0
    med_err = abs(drv["median_period_s"] - 1e-3) / 1e-3
    print_table(
        "verdict",
        ["figure", "value", "target"],
        [
            ["median period error", f"{med_err * 100:.2f} %", "<= 1 %"],
            ["misses vs bare (per tick)", f"{ratio:.2f}", "<= 1.1"],
            ["work per tick, unpaced (2 pairs + physics)", f"{work * 1e6:.0f} us", "< 1000 us"],
            [
                "state blocks sent / received by another process",
                f"{pub['sent']:.0f} / {pub['received']:.0f}",
                "equal",
            ],
        ],
    )
    return 0
