"""`biact bench dxl`: one DynamixelBus read+write cycle (fast sync read of 126-135 + sync write of
Goal_Current) against the protocol emulator, for 5 and 7 motors at 1, 3 and 4 Mbps.

A pty has no baud rate, so the emulator (in its own process, so it does not share our GIL) models the wire: it
answers only once the request and the reply would have crossed a real bus at that rate (10 bits per byte).
Then
    wire time      = bytes on the wire per cycle × 10 / baud            (computed from the packet sizes)
    measured cycle = median wall time of bus.read() + bus.write_current()
    overhead       = measured − wire time (host Python + SDK + pty hops + the emulator's own Python, shown
    apart)
The DESIGN.md §10 target: ≤ 0.6 ms of bus time per cycle for 7 motors at 4 Mbps.

Then a robot PC's whole rig (`--rig-buses 4`, 0 skips it): two ALPHA-α pairs (7 motors a bus) on four
emulated buses at 4 Mbps with wire timing, each emulator in its own process, through the arm driver's own
bus reader (services.arm_driver.bus_io) and its own tick (ArmDriver.step: read all four -> controllers ->
write all four -> state blocks). Side by side, in interleaved rounds so the shared VM's load falls on every
row alike: the four reads in sequence with the SDK's packet code, in sequence on the bus's lean path,
concurrently (one thread per port) and multiplexed (every request out, the replies awaited in one select() on
the loop thread: the driver's default on hardware); then the full driver tick in sequence, concurrently and
multiplexed. The target
(issue 16): read + write of all four within 1 ms. On a 2-vCPU VM the four emulators' Python shares the two
cores with the host, which no robot PC's motors do (they run at a lower priority than the host, so that
waking one does not preempt the driver under test): the rows beside each other are the comparison.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

try:
    from common.report import print_table
except ImportError:  # pragma: no cover - the shared printer is optional
    def print_table(title: str, headers: list[str], rows: list[list[object]]) -> None:
        print(title)
        for r in [headers, *rows]:
            print("  ".join(str(c) for c in r))
        print()


def wire_bytes(n: int, fast: bool) -> int:
    """Bytes on the wire per cycle (no stuffing): sync read request, its status packet(s), the sync write."""
    request = 14 + n  # header 7 + INST + addr 2 + len 2 + n IDs + CRC 2
    # fast: one 0xFE packet with ERR, ID, 10 data bytes, CRC per motor; plain: n status packets of 21 B
    reply = 8 + 14 * n if fast else 21 * n
    write = 14 + 3 * n  # header 7 + INST + addr 2 + len 2 + (ID + 2 data) per motor + CRC 2
    return request + reply + write


def baud_rates(text: str) -> list[int]:
    """A comma-separated list of baud rates, each in bit/s or with a k/M suffix: "57600,1M,4M"."""
    rates = []
    for item in text.split(","):
        item = item.strip()
        scale = {"k": 1_000, "m": 1_000_000}.get(item[-1:].lower(), 1)
        try:
            value = float(item[:-1] if scale != 1 else item) * scale
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"baud rate {item!r}: expected bit/s (4000000) or with a k/M suffix (57.6k, 4M)") from None
        if value <= 0 or value != int(value):
            raise argparse.ArgumentTypeError(f"baud rate {item!r}: expected a positive whole number of bit/s")
        rates.append(int(value))
    return rates


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cycles", type=int, default=2000, help="measured cycles per configuration")
    parser.add_argument("--motors", default="5,7", help="motor counts to test (default 5,7)")
    parser.add_argument("--bauds", type=baud_rates, default=[1_000_000, 3_000_000, 4_000_000],
                        help="baud rates, bit/s or with a k/M suffix (default 1M,3M,4M)")
    parser.add_argument("--no-wire-model", action="store_true",
                        help="let the emulator answer at once (shows the pure software cost)")
    parser.add_argument("--rig-buses", type=int, default=4,
                        help="buses of the whole-rig rows (2 ALPHA-alpha pairs need 4; 0 skips them)")
    parser.add_argument("--rig-cycles", type=int, default=2000, help="measured cycles per whole-rig row")
    parser.add_argument("--emulator-nice", type=int, default=5,
                        help="niceness of the whole-rig rows' emulators (default 5: below the host under "
                             "test, as motors never take its CPU; 0: the host's own)")


def _measure(port: str, n: int, baud: int, fast: bool, cycles: int, emu) -> dict[str, float]:
    from common.motor_bus import OperatingMode
    from services.arm_driver.hardware.dynamixel_bus import DynamixelBus

    ids = list(range(1, n + 1))
    pos, vel, cur = np.zeros(n), np.zeros(n), np.zeros(n)
    zero = np.zeros(n)
    with DynamixelBus(port, ids, baud=baud, fast_sync_read=fast, rx_timeout_ms=50.0, retries=3,
                      setup_timeout_ms=200.0) as bus:
        bus.set_mode(OperatingMode.CURRENT)
        bus.enable()
        for _ in range(200):
            bus.read(pos, vel, cur)
            bus.write_current(zero)
        emu.call("reset_stats")
        dts = np.empty(cycles)
        clock = time.perf_counter
        emu_cpu0 = emu.cpu_s()
        cpu0 = time.process_time()
        for k in range(cycles):
            t0 = clock()
            bus.read(pos, vel, cur)
            bus.write_current(zero)
            dts[k] = clock() - t0
        cpu = (time.process_time() - cpu0) / cycles
        emu_cpu = (emu.cpu_s() - emu_cpu0) / cycles
        st = emu.stats()
        retries = bus.stats["retries"]
    return {"median": float(np.median(dts)), "p10": float(np.percentile(dts, 10)),
            "over_1ms": int((dts > 1e-3).sum()), "emu_busy": st["busy_s"] / cycles,
            "emu_wire": st["wire_s"] / cycles, "bytes": (st["bytes_in"] + st["bytes_out"]) / cycles,
            "retries": retries, "cpu": cpu, "emu_cpu": emu_cpu}


def _drain(driver) -> None:  # noqa: ANN001
    """Hand the tick's finished state blocks straight back to their pools (no publisher in a benchmark)."""
    from services.arm_driver.state_block import BlockBuffer

    while not driver.out.empty():
        item = driver.out.get_nowait()
        if isinstance(item, BlockBuffer):
            driver.pairs[item.arm_index].block.release(item)


def rig_rows(n_buses: int, cycles: int, wire_model: bool, nice: int = 5) -> list[list[object]]:
    """The whole-rig rows (module docstring): ALPHA-alpha pairs on `n_buses` emulated buses."""
    import queue

    from services.arm_driver.bus_io import BusReader
    from services.arm_driver.config import ArmConfig, RigConfig
    from services.arm_driver.control import load_robot_config
    from services.arm_driver.driver import ArmDriver
    from services.arm_driver.hardware.dynamixel_bus import DynamixelBus
    from services.arm_driver.rig import make_pair
    from sim.dynamixel.process import EmulatorProcess

    robot = load_robot_config("alpha")
    n = len(robot.joints)
    ids = list(range(1, n + 1))
    baud = 4_000_000
    # the emulators sleep instead of spinning before a reply is due: four spinning processes would take the
    # two cores from the host under test (replies come a little late, never early); and they run at a lower
    # priority than the host (`nice`), so that waking one does not preempt the driver under test, as
    # motors on a real bus never do
    emus = [EmulatorProcess(ids, baud=baud, wire_timing=wire_model, spin_s=0.0, nice=nice)
            for _ in range(n_buses)]
    buses = []
    try:
        for e in emus:
            # generous timeouts: a shared VM can keep an emulator off the CPU for tens of ms
            buses.append(DynamixelBus(e.port, ids, baud=baud, rx_timeout_ms=100.0, retries=3,
                                      setup_timeout_ms=200.0).connect())
        arms = tuple(f"arm{k}" for k in range(n_buses // 2))
        rig = RigConfig(name="bench", host="", robot="alpha", backend="dynamixel", task="", operator="none",
                        arms=tuple(ArmConfig(a) for a in arms))
        out: queue.SimpleQueue = queue.SimpleQueue()
        pairs = [make_pair(i, a, rig, robot, buses[2 * i], buses[2 * i + 1], out) for i, a in enumerate(arms)]
        driver = ArmDriver("bench", pairs, out, bus_io="sequential")
        for p in pairs:
            driver.set_mode(p, "teleop", reason="bench")
        readers = {how: BusReader(pairs, how) for how in ("sequential", "multiplexed", "concurrent")}
        zero = np.zeros(n)

        bus_faults = [0]

        def bus_cycle(how: str) -> None:
            bus_faults[0] += len(readers[how].read())  # counted and shown; the bench goes on
            for p in pairs:
                p.leader.write_current(zero)
                p.follower.write_current(zero)

        def tick(how: str) -> None:
            driver.io = readers[how]
            driver.step(driver.now_ns + 1_000_000)
            _drain(driver)
            for p in pairs:
                if p.estopped:  # a fault (counted by the driver): back into teleop, as an operator would
                    driver.set_mode(p, "teleop", reason="bench re-arm")

        def lean(on: bool) -> None:
            for b in buses:
                b.lean_path = on

        configs = [  # (label, lean path, call)
            (f"{n_buses} buses read in sequence, SDK packets", False, lambda: bus_cycle("sequential")),
            (f"{n_buses} buses read in sequence, lean path", True, lambda: bus_cycle("sequential")),
            (f"{n_buses} buses read concurrently (thread per port), lean path", True,
             lambda: bus_cycle("concurrent")),
            (f"{n_buses} buses read multiplexed (one select), lean path", True,
             lambda: bus_cycle("multiplexed")),
            ("driver tick (read, teleop, write, blocks), sequential", True, lambda: tick("sequential")),
            ("driver tick (read, teleop, write, blocks), concurrent", True, lambda: tick("concurrent")),
            ("driver tick (read, teleop, write, blocks), multiplexed", True, lambda: tick("multiplexed")),
        ]
        rounds = 10
        per_round = max(1, cycles // rounds)
        times = {c[0]: [] for c in configs}
        cpu = dict.fromkeys(times, 0.0)
        emu_cpu = dict.fromkeys(times, 0.0)
        clock = time.perf_counter
        for _label, on, call in configs:  # warm up every path
            lean(on)
            for _ in range(100):
                call()
        for _ in range(rounds):
            for label, on, call in configs:
                lean(on)
                e0 = sum(e.cpu_s() for e in emus)
                c0 = time.process_time()
                for _ in range(per_round):
                    t0 = clock()
                    call()
                    times[label].append(clock() - t0)
                cpu[label] += time.process_time() - c0
                emu_cpu[label] += sum(e.cpu_s() for e in emus) - e0
        faults = bus_faults[0] + sum(p.counters["bus_faults"] for p in pairs)
        retries = sum(b.stats["retries"] for b in buses)
        for reader in readers.values():
            reader.close()
        driver.torque_off()
    finally:
        for b in buses:
            b.close()
        for e in emus:
            e.close()
    wire_ms = n_buses * wire_bytes(n, True) * 10 / baud * 1e3
    base = float(np.median(times[configs[0][0]]))
    rows = []
    for label, _, _ in configs:
        t = np.array(times[label])
        med = float(np.median(t))
        rows.append([label, f"{med * 1e3:.3f}", f"{np.percentile(t, 10) * 1e3:.3f}",
                     f"{cpu[label] / len(t) * 1e3:.3f}", f"{emu_cpu[label] / len(t) * 1e3:.3f}",
                     f"{base / med:.2f}x", int((t > 1e-3).sum()),
                     "yes" if med <= 1e-3 else "no"])
    rows.append([f"(wire time of {n_buses} buses back to back: {wire_ms:.3f} ms; one bus alone "
                 f"{wire_ms / n_buses:.3f} ms; bus faults {faults}, retries {retries})", *[""] * 7])
    return rows


def run(args: argparse.Namespace) -> int:
    from common.motor_bus import BusFault
    from sim.dynamixel.process import EmulatorProcess

    counts = [int(x) for x in args.motors.split(",")]
    bauds = list(args.bauds)
    rows: list[list[object]] = []
    configs = [(b, n, True) for b in bauds for n in counts]
    configs.append((bauds[-1], max(counts), False))  # plain sync read, for comparison
    print(f"bench dxl: {args.cycles} cycles per row, emulator in a child process, "
          f"wire model {'off' if args.no_wire_model else 'on'}", flush=True)
    for baud in bauds:
        with EmulatorProcess(range(1, max(counts) + 1), baud=baud, wire_timing=not args.no_wire_model) as emu:
            for b, n, fast in configs:
                if b != baud:
                    continue
                wb = wire_bytes(n, fast)
                try:
                    m = _measure(emu.port, n, baud, fast, args.cycles, emu)
                except BusFault as exc:  # the emulator missed its replies (a busy host): say so, go on
                    rows.append([f"{n} motors", f"{baud / 1e6:g}M", "fast" if fast else "plain", wb,
                                 f"{wb * 10 / baud * 1e3:.3f}", "", f"bus fault: {str(exc)[:60]}", *[""] * 7])
                    continue
                wire_ms = wb * 10 / baud * 1e3
                med_ms = m["median"] * 1e3
                rows.append([
                    f"{n} motors", f"{baud / 1e6:g}M", "fast" if fast else "plain", wb, f"{wire_ms:.3f}",
                    f"{m['emu_wire'] * 1e3:.3f}", f"{med_ms:.3f}", f"{med_ms - wire_ms:.3f}",
                    f"{m['cpu'] * 1e3:.3f}", f"{m['emu_busy'] * 1e3:.3f}", f"{m['emu_cpu'] * 1e3:.3f}",
                    m["over_1ms"], m["retries"],
                    "yes" if wire_ms <= 0.6 and med_ms < 1.0 else ("bus yes" if wire_ms <= 0.6 else "no")])
    print_table(
        "DYNAMIXEL read+write cycle (ms; median of measured cycles; 'wire' = bytes x 10 / baud)",
        ["config", "baud", "read", "B/cycle", "wire calc", "wire emu", "measured", "overhead", "host CPU",
         "emu python", "emu CPU", ">1ms", "retries", "1 kHz fits"], rows)
    print("overhead = measured - wire calc: host Python + dynamixel-sdk + pty hops + scheduling. host CPU = "
          "process CPU time per\ncycle of the bus side (the Python cost proper). The emulator's own Python "
          "('emu python': decoding and answering\npackets) runs inside the modelled wire time; 'emu CPU' is "
          "its whole process's CPU time per cycle (serving loop,\nsyscalls, physics), which a real bus's "
          "motors do not take from the host. Target (DESIGN.md 10): wire calc "
          "<= 0.6 ms for 7 motors at 4 Mbps.\nThis VM is shared and freezes; quote medians.", flush=True)
    if args.rig_buses > 0:
        rows = rig_rows(args.rig_buses, args.rig_cycles, not args.no_wire_model, args.emulator_nice)
        print_table(
            f"whole rig: {args.rig_buses // 2} ALPHA-alpha pair(s), {args.rig_buses} buses x 7 motors "
            f"at 4 Mbps (emulators at nice {args.emulator_nice:+d}), "
            f"{args.rig_cycles} cycles per row in 10 interleaved rounds (ms; target: read + write of all "
            "within 1 ms)",
            ["cycle", "median", "p10", "host CPU", "emus CPU", "vs SDK seq.", ">1ms", "1 kHz fits"], rows)
        print("host CPU = this process's CPU time per cycle (all its threads); emus CPU = the emulators' "
              "processes together, per\ncycle. They share this VM's cores with the host under test; on a "
              "robot PC the motors cost no CPU. Compare rows\nwithin this run.", flush=True)
    return 0
