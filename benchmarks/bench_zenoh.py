"""`biact bench zenoh`: state-block latency from a driver process to a subscriber process over loopback.

Two paths run interleaved in one run, on the same two sessions and the same QoS (reliable, congestion BLOCK):
- typed: TypedPublisher.put(block) -> TypedSubscriber (encode + put + decode + validate);
- raw:   a plain Zenoh put of the SAME pre-encoded bytes -> a plain subscriber that only takes the bytes.
The publisher stamps each send with CLOCK_MONOTONIC (shared by processes on one host): the typed block
carries it in t_ns, the raw put in a Zenoh attachment. The subscriber runs in a second process
(multiprocessing spawn), so the latency includes a real process boundary. Median typed minus median raw is
the codec overhead per message. Both run side by side: with the kernel's default idle states, and with
the PM QoS wake-latency hold the arm driver and the policy server take (common/realtime.py), which keeps an
idle vCPU polling instead of halting into cold caches; and each with the state-block codec's C path
(common/_wirefast.c) and its pure-Python twin, when the C extension is built. The in-situ rows time the
same work where it runs: the typed put minus the raw put, and the typed subscriber callback minus the raw
callback's payload.to_bytes() (both pay that copy). The raw path also carries and reads an 8-byte
attachment the typed path does not: that leans, slightly, in the typed path's favour in the latency row,
never against it.
Targets (DESIGN.md §10): median <= 1 ms, codec overhead <= 50 µs.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time
from typing import Any

from common.report import print_table

# the rig and arm of bench_codec.sample_messages' block: a subscriber drops a block misplaced on another key
TYPED_KEY = "biact/rig1/arm/left/state"
RAW_KEY = "biact/bench/arm/raw/state"
TARGET_MEDIAN_US = 1000.0
TARGET_CODEC_US = 50.0


def _subscriber_main(port: int, conn: Any, path: str = "c") -> None:
    """Child process: subscribe to both keys, record receive-minus-send in µs, report when told to stop.
    `path` picks the state-block decoder, as in the publisher (bench_codec.state_path)."""
    from benchmarks.bench_codec import state_path

    with state_path(path):
        _subscribe(port, conn)


def _subscribe(port: int, conn: Any) -> None:
    import zenoh

    from common.messages import JointStateBlock
    from common.transport import TransportConfig, TypedSubscriber, open_session

    typed: list[float] = []
    raw: list[float] = []
    sub_cost: list[float] = []
    raw_cost: list[float] = []

    class TimedSubscriber(TypedSubscriber):
        """Times the subscriber's own work per sample (decode + validate + dispatch), in situ."""

        def _on_sample(self, sample: zenoh.Sample) -> None:
            t0 = time.perf_counter()
            super()._on_sample(sample)
            sub_cost.append((time.perf_counter() - t0) * 1e6)

    def on_typed(msg: JointStateBlock, _key: str) -> None:
        typed.append((time.monotonic_ns() - msg.t_ns) / 1000.0)

    def on_raw(sample: zenoh.Sample) -> None:
        t0 = time.perf_counter()
        sample.payload.to_bytes()  # the same work a raw consumer must do to see the bytes
        raw_cost.append((time.perf_counter() - t0) * 1e6)
        t1 = time.monotonic_ns()
        att = sample.attachment
        if att is not None:
            raw.append((t1 - int.from_bytes(att.to_bytes(), "little")) / 1000.0)

    session = open_session(TransportConfig.loopback(port, listen=False))
    try:
        sub = TimedSubscriber(session, TYPED_KEY, JointStateBlock, on_message=on_typed)
        raw_sub = session.declare_subscriber(RAW_KEY, on_raw)
        conn.send("ready")
        conn.recv()  # "stop": the publisher has sent everything
        time.sleep(0.3)  # let the last samples land
        conn.send({"typed": typed, "raw": raw, "sub_cost": sub_cost, "raw_cost": raw_cost,
                   "invalid": sub.counters["invalid"]})
        raw_sub.undeclare()
        sub.undeclare()
    finally:
        session.close()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _med(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def measure(seconds: float = 5.0, rate_hz: float = 100.0, joints: int = 5, path: str = "c") -> dict[str, Any]:
    """Run both paths interleaved for `seconds`, the state-block codec on `path` ("c" or "python") in both
    processes; returns the latency lists and counts."""
    from benchmarks.bench_codec import state_path

    with state_path(path):
        return _measure(seconds, rate_hz, joints, path)


def _measure(seconds: float, rate_hz: float, joints: int, path: str) -> dict[str, Any]:
    from benchmarks.bench_codec import sample_messages, time_per_call
    from common import messages as m
    from common.realtime import RateKeeper
    from common.transport import TransportConfig, TypedPublisher, open_session

    block = sample_messages(joints)["JointStateBlock"]
    raw_bytes = m.encode(block)
    port = _free_port()
    session = open_session(TransportConfig.loopback(port, listen=True))
    ctx = mp.get_context("spawn")  # a fresh interpreter: no inherited zenoh runtime
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_subscriber_main, args=(port, child, path), daemon=True)
    proc.start()
    try:
        import zenoh

        typed_pub = TypedPublisher(session, TYPED_KEY)
        raw_pub = session.declare_publisher(
            RAW_KEY, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK)
        if not parent.poll(60.0) or parent.recv() != "ready":
            raise RuntimeError("subscriber process did not start")
        deadline = time.monotonic() + 20.0
        while not (typed_pub.matching and raw_pub.matching_status.matching):
            if time.monotonic() > deadline:
                raise RuntimeError("subscriber never matched")
            time.sleep(0.01)
        time.sleep(0.2)
        n = max(1, int(seconds * rate_hz))
        rk = RateKeeper(rate_hz)
        put_typed: list[float] = []
        put_raw: list[float] = []
        for i in range(n):
            rk.keep_time()
            t0 = time.perf_counter()
            if i % 2 == 0:
                block.t_ns = time.monotonic_ns()
                typed_pub.put(block)
                put_typed.append((time.perf_counter() - t0) * 1e6)
            else:
                raw_pub.put(raw_bytes, attachment=time.monotonic_ns().to_bytes(8, "little"))
                put_raw.append((time.perf_counter() - t0) * 1e6)
        parent.send("stop")
        if not parent.poll(30.0):
            raise RuntimeError("subscriber process did not report")
        result = parent.recv()
        result["sent_typed"] = (n + 1) // 2
        result["sent_raw"] = n // 2
        result["bytes"] = len(raw_bytes)
        result["put_typed"], result["put_raw"] = put_typed, put_raw
        enc = time_per_call(lambda: m.encode(block), 500, 5)
        dec = time_per_call(lambda: m.decode(raw_bytes, m.JointStateBlock), 500, 5)
        result["codec_inprocess_us"] = (enc + dec) * 1e6
        return result
    finally:
        proc.join(10.0)
        if proc.is_alive():
            proc.kill()
        session.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=5.0, help="publishing time (default 5 s)")
    parser.add_argument("--rate", type=float, default=200.0,
                        help="puts per second, alternating typed and raw (default 200: 100/s each, "
                             "the state-block rate)")
    parser.add_argument("--joints", type=int, default=5, help="joints per arm (default 5)")
    parser.add_argument("--topology", choices=("with", "only", "skip"), default="with",
                        help="the one-host topology table (direct peers vs through a router, plain and mTLS "
                             "+ ACL): after the codec tables (default), alone, or not at all")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of the topology table (default 2)")


def topology_table(args: argparse.Namespace) -> None:
    from benchmarks.bench_topology import compare

    rows = compare(args.seconds, args.rounds)
    direct = rows[0][1]
    print_table(
        f"zenoh: state block (typed) driver -> subscriber on one host by topology, side by side "
        f"({args.rounds} rounds x {args.seconds:g} s each, 100/s; direct = TLS off, services are loopback "
        "peers; router + mTLS + ACL = TLS on, every service a client of its router)",
        ["topology", "median us", "p90 us", "vs direct", "received/sent"],
        [(t, f"{m:.0f}", f"{p90:.0f}", f"{m / direct:.2f}x", f"{n}/{sent}") for t, m, p90, n, sent in rows],
    )


def run(args: argparse.Namespace) -> int:
    from benchmarks.bench_codec import state_paths
    from common.realtime import hold_wake_latency, release_wake_latency

    if args.topology == "only":
        topology_table(args)
        return 0
    summary = []
    for held in (False, True):
        if held and not hold_wake_latency(0):
            print("\n(wake-latency hold not permitted: /dev/cpu_dma_latency needs write access; skipped)")
            break
        try:
            mode = ("wake-latency hold 0 us (PM QoS, as the arm driver and policy server run)" if held
                    else "kernel default idle (no PM QoS request)")
            for path in state_paths():
                label = f"{mode}, {path} codec"
                result = measure(args.seconds, args.rate, args.joints, path)
                summary.append((mode, path, *_report(result, args, label)))
        finally:
            if held:
                release_wake_latency()
    print_table(
        "zenoh: side by side (same run; per row a fresh pair of processes; c = common/_wirefast.c, python = "
        "its pure-Python twin)",
        ["idle states", "codec", "raw median us", "typed median us", "codec overhead us", "target us",
         "verdict"],
        [(mode, path, f"{r:.0f}", f"{t:.0f}", f"{t - r:.1f}", f"<= {TARGET_CODEC_US:.0f}",
          "ok" if t - r <= TARGET_CODEC_US else "OVER") for mode, path, r, t in summary],
    )
    if args.topology == "with":
        topology_table(args)
    return 0


def _report(r: dict[str, Any], args: argparse.Namespace, label: str) -> tuple[float, float]:
    """Print one mode's tables; returns (raw median, typed median) in µs."""
    typed, raw = r["typed"], r["raw"]
    t_med = statistics.median(typed) if typed else float("nan")
    r_med = statistics.median(raw) if raw else float("nan")
    rows = [
        ("raw zenoh put (same bytes)", f"{r_med:.0f}", f"{_pct(raw, 0.9):.0f}",
         f"{len(raw)}/{r['sent_raw']}"),
        ("typed (encode+put+decode)", f"{t_med:.0f}", f"{_pct(typed, 0.9):.0f}",
         f"{len(typed)}/{r['sent_typed']}"),
    ]
    print_table(
        f"zenoh [{label}]: JointStateBlock ({r['bytes']} B) driver process -> subscriber process, loopback, "
        f"{args.rate / 2:.0f}/s per path, interleaved",
        ["path", "median us", "p90 us", "received/sent"],
        rows,
    )
    overhead = t_med - r_med
    in_pub = _med(r["put_typed"]) - _med(r["put_raw"])
    # The typed callback's time includes payload.to_bytes(), which the raw consumer pays too (timed the same
    # way, without its attachment bookkeeping): only the difference is codec overhead.
    in_sub_abs = _med(r["sub_cost"])
    in_sub = in_sub_abs - _med(r["raw_cost"])
    print_table(
        f"zenoh [{label}]: codec overhead per message",
        ["measure", "us", "target us", "verdict"],
        [
            ("typed median - raw median", f"{overhead:.1f}", f"<= {TARGET_CODEC_US:.0f}",
             "ok" if overhead <= TARGET_CODEC_US else "OVER"),
            ("in situ: typed put - raw put (encode)", f"{in_pub:.1f}", "", ""),
            ("in situ: typed subscriber callback", f"{in_sub_abs:.1f}", "", ""),
            ("in situ: subscriber decode+validate", f"{in_sub:.1f}", "", ""),
            ("in situ: sum", f"{in_pub + in_sub:.1f}", "", ""),
            ("encode+decode in a hot loop", f"{r['codec_inprocess_us']:.1f}", "", ""),
            ("typed median latency", f"{t_med:.0f}", f"<= {TARGET_MEDIAN_US:.0f}",
             "ok" if t_med <= TARGET_MEDIAN_US else "OVER"),
        ],
    )
    if r["invalid"]:
        print(f"warning: {r['invalid']} invalid samples at the subscriber")
    return r_med, t_med
