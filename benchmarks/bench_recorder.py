"""`biact bench recorder`: the recorder at the paper's load and above, and its CPU cost per message next to a
bare MCAP writer on the same messages.

Load unit (1x, "the paper's"): 2 leader/follower pairs x 100 state blocks/s (10 samples of 7 joints each, i.e.
1 kHz) + 4 cameras x 100 Hz 640x360 JPEG of about 60 KB. A multiple m runs 2m pairs and 4m cameras, each at
the nominal rate, so every stream stays realistic.

1. CPU per message, in-process on pre-encoded messages: the recorder's writer path (decode, MCAP write,
   Foxglove views) for each camera storage layout, against mcap.Writer.add_message alone: "foxglove" stores
   each frame once as foxglove.CompressedImage (the default), "both" is the older layout (msgpack as received
   plus a Foxglove copy), "msgpack" keeps no image view. The recorder writes with its own MCAP writer
   (services/recorder/mcap_writer.py); its row alone shows how much of the recorder's figure that is.
2. End to end over real Zenoh: a publisher subprocess streams the load for --duration s (default 60) at 1x,
then
   --step-duration s at each higher multiple until one loses a message or cannot be delivered at >= 95 % of
   its
   rate. Loss = published - written (per stream), from the recorder's own episode counts.

Figures are noisy on a shared 2-vCPU VM; the publisher shares the CPU with the recorder here.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from common.report import print_table

RIG = "bench"
JOINTS = 7
MULTIPLIERS = (2, 3, 4, 6, 8, 10, 12, 16)


# ------------------------------------------------------------------------------------------------ load


def make_jpegs(target_kb: float = 60.0, n: int = 16) -> list[bytes]:
    """n distinct JPEGs (fresh sensor noise each), so no chunk compressor can exploit repeated frames."""
    return [make_jpeg(target_kb, seed) for seed in range(n)]


def make_jpeg(target_kb: float = 60.0, seed: int = 0) -> bytes:
    """A 640x360 JPEG of a rendered-looking scene plus sensor noise, tuned to about target_kb."""
    yy, xx = np.mgrid[0:360, 0:640]
    base = np.stack([90 + 60 * np.sin(xx / 40.0), 120 + 40 * np.cos(yy / 25.0), 100 + 0.2 * xx], -1)
    cv2.circle(base, (320, 200), 60, (200, 40, 40), -1)
    cv2.rectangle(base, (80, 60), (220, 160), (30, 160, 60), -1)
    rng = np.random.default_rng(seed)
    noise = rng.normal(0, 1, base.shape)
    lo, hi, best = 0.0, 40.0, b""
    for _ in range(14):  # bisect the noise level that gives the target size
        sigma = (lo + hi) / 2
        img = np.clip(base + sigma * noise, 0, 255).astype(np.uint8)
        best = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
        if len(best) > target_kb * 1024:
            hi = sigma
        else:
            lo = sigma
    return best


def streams(m: int) -> tuple[list[str], list[str]]:
    return [f"pair{i}" for i in range(2 * m)], [f"cam{i}" for i in range(4 * m)]


def encoded_second(m: int, jpegs: list[bytes], seconds: float = 1.0) -> list[tuple[str, bytes]]:
    """Pre-encoded messages for `seconds` of load (for the in-process CPU comparison)."""
    from common import keys
    from common.messages import ArmSignals, CameraFrame, JointStateBlock, encode

    arms, cams = streams(m)
    rng = np.random.default_rng(1)
    out = []
    for k in range(int(100 * seconds)):
        for a in arms:
            sig = ArmSignals(
                **{s: rng.normal(size=(10, JOINTS)) for s in ("pos", "vel", "tau", "i_cmd", "i_meas")}
            )
            out.append(
                (
                    keys.state(RIG, a),
                    encode(
                        JointStateBlock(
                            seq=k,
                            t_ns=k * 10_000_000,
                            rig=RIG,
                            arm=a,
                            joints=[f"j{i}" for i in range(JOINTS)],
                            first_tick=10 * k,
                            n=10,
                            mode="teleop",
                            leader=sig,
                            follower=sig,
                        )
                    ),
                )
            )
        for ci, c in enumerate(cams):
            out.append(
                (
                    keys.camera(RIG, c),
                    encode(
                        CameraFrame(
                            seq=k,
                            t_ns=k * 10_000_000,
                            rig=RIG,
                            camera=c,
                            encoding="jpeg",
                            width=640,
                            height=360,
                            data=jpegs[(k * len(cams) + ci) % len(jpegs)],
                        )
                    ),
                )
            )
    return out


# ------------------------------------------------------------------------------------------------ CPU per
# message


def cpu_recorder(
    msgs: list[tuple[str, bytes]], out: Path, storage: str, joint_views: bool
) -> tuple[float, float]:
    """(CPU µs per message, MB written) of the recorder's writer path, run on this thread."""
    from common import keys
    from common.messages import EpisodeEvent, encode
    from services.recorder.config import RecorderConfig
    from services.recorder.recorder import Recorder

    cfg = RecorderConfig(
        rig=RIG, camera_storage=storage, foxglove_joint_hz=100.0 if joint_views else 0.0, stop_linger_s=0.0
    )
    rec = Recorder(cfg, out)
    ek = keys.episode(RIG)
    rec._handle(ek, encode(EpisodeEvent(t_ns=0, rig=RIG, event="start", episode="cpu")), 0)
    t = time.process_time()
    for i, (key, data) in enumerate(msgs):
        rec._handle(key, data, i * 1_600_000)
        if i % 150 == 0:
            rec._episode.file.maybe_flush()
    cpu = time.process_time() - t
    rec._handle(ek, encode(EpisodeEvent(seq=1, t_ns=1, rig=RIG, event="stop", episode="cpu")), len(msgs))
    size = (out / "cpu.mcap").stat().st_size
    (out / "cpu.mcap").unlink()
    return cpu / len(msgs) * 1e6, size / 1e6


def cpu_bare(msgs: list[tuple[str, bytes]], out: Path) -> tuple[float, float]:
    """Same messages through mcap.Writer.add_message only (same chunking, no compression as the recorder's
    default, no decode, no views)."""
    from mcap.writer import CompressionType, Writer

    path = out / "bare.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=4 * 1024 * 1024, compression=CompressionType.NONE)
        w.start()
        chans: dict[str, int] = {}
        t = time.process_time()
        for i, (key, data) in enumerate(msgs):
            cid = chans.get(key)
            if cid is None:
                cid = chans[key] = w.register_channel(key, "msgpack", 0)
            w.add_message(cid, i, data, i, i)
            if i % 150 == 0:
                w.flush()
        cpu = time.process_time() - t
        w.finish()
    size = path.stat().st_size
    path.unlink()
    return cpu / len(msgs) * 1e6, size / 1e6


def cpu_episode_file(msgs: list[tuple[str, bytes]], out: Path) -> tuple[float, float]:
    """Same messages through the recorder's own writer alone (EpisodeFile.add, services/recorder/
    mcap_writer.py; same chunking and flushes as cpu_bare, no decode, no views): how much of the recorder's
    figure is the writer it uses rather than mcap.Writer."""
    from services.recorder.episode_file import EpisodeFile, FileOptions

    f = EpisodeFile(out / "own.mcap", FileOptions(chunk_size=4 * 1024 * 1024, flush_interval_s=0.0))
    chans: dict[str, int] = {}
    t = time.process_time()
    for i, (key, data) in enumerate(msgs):
        cid = chans.get(key)
        if cid is None:
            cid = chans[key] = f.channel(key, "msgpack")
        f.add(cid, i, data, i, i)
        if i % 150 == 0:
            f.flush()
    cpu = time.process_time() - t
    path = f.finish()
    size = path.stat().st_size
    path.unlink()
    return cpu / len(msgs) * 1e6, size / 1e6


# ------------------------------------------------------------------------------------------------ end to end


def _publisher(port: int, m: int, duration: float, jpeg_path: str) -> int:
    """Subprocess body: stream m x the paper's load for duration s, print per-key counts as JSON."""
    from common import keys
    from common.messages import ArmSignals, CameraFrame, EpisodeEvent, JointStateBlock
    from common.transport import TransportConfig, TypedPublisher, open_session

    jpegs = [p.read_bytes() for p in sorted(Path(jpeg_path).glob("*.jpg"))]
    arms, cams = streams(m)
    s = open_session(TransportConfig.loopback(port, listen=False))
    try:
        ev = TypedPublisher(s, keys.episode(RIG))
        sp = {a: TypedPublisher(s, keys.state(RIG, a)) for a in arms}
        cp = {c: TypedPublisher(s, keys.camera(RIG, c)) for c in cams}
        deadline = time.monotonic() + 20
        while not all(p.matching for p in (ev, *sp.values(), *cp.values())) and time.monotonic() < deadline:
            time.sleep(0.02)
        ev.put(EpisodeEvent(t_ns=time.time_ns(), rig=RIG, event="start", episode=f"load{m}"))
        time.sleep(0.3)
        sig = ArmSignals(**{k: np.zeros((10, JOINTS)) for k in ("pos", "vel", "tau", "i_cmd", "i_meas")})
        joints = [f"j{i}" for i in range(JOINTS)]
        ticks = int(duration * 100)
        t0 = time.monotonic()
        for k in range(ticks):
            delay = t0 + k * 0.01 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.time_ns()
            for a, p in sp.items():
                p.put(
                    JointStateBlock(
                        t_ns=now,
                        rig=RIG,
                        arm=a,
                        joints=joints,
                        first_tick=10 * k,
                        n=10,
                        mode="teleop",
                        leader=sig,
                        follower=sig,
                    )
                )
            for ci, (c, p) in enumerate(cp.items()):
                p.put(
                    CameraFrame(
                        t_ns=now,
                        rig=RIG,
                        camera=c,
                        encoding="jpeg",
                        width=640,
                        height=360,
                        data=jpegs[(k * len(cp) + ci) % len(jpegs)],
                    )
                )
        elapsed = time.monotonic() - t0
        time.sleep(0.5)
        ev.put(EpisodeEvent(seq=1, t_ns=time.time_ns(), rig=RIG, event="stop", episode=f"load{m}"))
        time.sleep(0.5)
        counts = {p.key: p.seq for p in (*sp.values(), *cp.values())}
        print(json.dumps({"counts": counts, "elapsed": elapsed}), flush=True)
    finally:
        s.close()
    return 0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def end_to_end(m: int, duration: float, jpeg_path: Path, out: Path, storage: str = "foxglove") -> dict:
    """One load step: recorder in this process (as the service wires it), publisher in a subprocess."""
    from common import keys
    from common.transport import TransportConfig, open_session
    from services.recorder.config import RecorderConfig
    from services.recorder.recorder import Recorder, read_index

    out.mkdir(parents=True, exist_ok=True)
    rec = Recorder(RecorderConfig(rig=RIG, camera_storage=storage), out)
    rec.start()
    port = _free_port()
    session = open_session(TransportConfig.loopback(port, listen=True))

    def on_sample(sample) -> None:
        rec.offer(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    sub = session.declare_subscriber(keys.rig_all(RIG), on_sample)
    cpu0, wall0 = time.process_time(), time.monotonic()
    pub = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.bench_recorder",
            "--publisher",
            str(port),
            str(m),
            str(duration),
            str(jpeg_path),
        ],
        capture_output=True,
        text=True,
        timeout=duration * 3 + 120,
        cwd=Path(__file__).resolve().parents[1],
    )
    deadline = time.monotonic() + 60
    c = rec.counters
    while c["episodes_finished"] + c["episodes_failed"] == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    sub.undeclare()
    rec.close()
    session.close()
    if pub.returncode != 0:
        raise RuntimeError(f"publisher failed: {pub.stderr[-2000:]}")
    sent = json.loads(pub.stdout.strip().splitlines()[-1])
    index = read_index(out)
    written = index[-1].get("counts", {}) if index else {}
    lost = sum(max(0, n - written.get(k, 0)) for k, n in sent["counts"].items())
    total = sum(sent["counts"].values())
    size = sum(p.stat().st_size for p in out.glob("*.mcap*"))
    _, counters, _, faults = rec.snapshot()
    target = 600 * m
    shutil.rmtree(out, ignore_errors=True)
    return {
        "m": m,
        "streams": f"{2 * m}+{4 * m}",
        "target": target,
        "rate": total / sent["elapsed"],
        "mb_s": size / 1e6 / sent["elapsed"],
        "lost": lost,
        "dropped": counters["dropped_queue_full"],
        "hw": counters["queue_high_water_items"],
        "cpu_pct": 100 * cpu / wall,
        "us_msg": cpu / max(total, 1) * 1e6,
        "faults": faults,
        "total": total,
    }


# ------------------------------------------------------------------------------------------------ CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--duration", type=float, default=60.0, help="seconds at the paper's load (default 60)"
    )
    parser.add_argument(
        "--step-duration", type=float, default=10.0, help="seconds per higher multiple (default 10)"
    )
    parser.add_argument("--max-multiplier", type=int, default=10, help="highest multiple to try (default 10)")
    parser.add_argument("--jpeg-kb", type=float, default=60.0, help="JPEG size (default 60 KB)")
    parser.add_argument("--out", type=Path, help="scratch directory (default: a temp dir; files are deleted)")
    parser.add_argument("--skip-load", action="store_true", help="only the CPU-per-message comparison")
    parser.add_argument("--cpu-rounds", type=int, default=7,
                        help="interleaved rounds of the CPU comparison, best kept (default 7)")
    parser.add_argument(
        "--layouts",
        default="foxglove",
        metavar="A,B",
        help="camera storage layouts to run the load steps with, one table each: foxglove (each frame once, "
        "the default), both (the older layout: msgpack + a Foxglove copy), msgpack (no image view)",
    )


def run(args: argparse.Namespace) -> int:
    scratch = Path(args.out or tempfile.mkdtemp(prefix="bench_recorder_"))
    scratch.mkdir(parents=True, exist_ok=True)
    logging.getLogger("biact.recorder").setLevel(logging.WARNING)  # per-episode lines would drown the table
    jpegs = make_jpegs(args.jpeg_kb)
    jpeg_path = scratch / "frames"
    jpeg_path.mkdir(exist_ok=True)
    for i, j in enumerate(jpegs):
        (jpeg_path / f"frame_{i:02d}.jpg").write_bytes(j)
    jpeg = jpegs[0]
    print(
        f"load unit (1x): 2 pairs x 100 blocks/s (7 joints, 10 samples) + 4 cameras x 100 Hz, JPEG "
        f"{len(jpeg) / 1024:.0f} KB 640x360 = 600 msg/s, {(400 * len(jpeg) + 200 * 2300) / 1e6:.1f} MB/s\n",
        flush=True,
    )

    msgs = encoded_second(1, jpegs, seconds=2.0)

    def recorder(storage: str, views: bool):
        return lambda: cpu_recorder(msgs, scratch, storage, views)

    paths = (
        ("bare mcap.Writer.add_message", lambda: cpu_bare(msgs, scratch)),
        ("the recorder's own MCAP writer alone", lambda: cpu_episode_file(msgs, scratch)),
        ("recorder, msgpack frames, no views", recorder("msgpack", False)),
        ("recorder, older layout: msgpack + Foxglove copy", recorder("both", True)),
        ("recorder, frames stored once (default)", recorder("foxglove", True)),
    )
    for _, fn in paths:
        fn()  # warm up
    # Rounds interleave the paths, so a busy spell of a shared CPU hits all of them alike; best of the rounds.
    best: dict[str, tuple[float, float]] = {}
    for _ in range(args.cpu_rounds):
        for name, fn in paths:
            us, mb = fn()
            if name not in best or us < best[name][0]:
                best[name] = (us, mb)
    rows = [(name, f"{best[name][0]:.1f}", f"{best[name][1] / 2.0:.1f}") for name, _ in paths]
    bare = float(rows[0][1])
    rows = [(*r, f"{float(r[1]) / bare:.2f}") for r in rows]
    print_table(
        f"CPU per message on the paper's mix (in-process, best of {args.cpu_rounds} interleaved rounds, "
        f"{len(msgs)} msgs)",
        ("path", "CPU µs/msg", "MB per s of load", "x bare"),
        rows,
    )
    if args.skip_load:
        return 0

    layouts = [x.strip() for x in args.layouts.split(",") if x.strip()]
    bad = [x for x in layouts if x not in ("foxglove", "both", "msgpack")]
    if bad:
        raise SystemExit(f"--layouts: unknown {bad} (allowed: foxglove, both, msgpack)")
    all_ok = True
    for storage in layouts:
        first, best = _load_steps(args, storage, jpeg_path, scratch)
        all_ok &= first["ok"]
        print(
            f"[{storage}] paper load for {args.duration:.0f} s: {'no loss' if first['ok'] else 'LOSS'} "
            f"({first['total']} messages, {first['lost']} lost)"
        )
        print(f"[{storage}] highest load sustained without loss: {best}x the paper's "
              "(target >= 3x; design target 10x)\n")
    shutil.rmtree(scratch, ignore_errors=True)
    return 0 if all_ok else 1


def _load_steps(args: argparse.Namespace, storage: str, jpeg_path: Path, scratch: Path) -> tuple[dict, int]:
    """The 1x run, then higher multiples until one loses; prints the table. (1x result, best multiple)."""
    results = []
    steps = [(1, args.duration)] + [(m, args.step_duration) for m in MULTIPLIERS if m <= args.max_multiplier]
    try:
        from tqdm import tqdm

        bar = tqdm(steps, desc=f"load steps ({storage})", unit="step")
    except ImportError:  # pragma: no cover
        bar = steps
    best = 0
    for m, dur in bar:
        r = end_to_end(m, dur, jpeg_path, scratch / f"{storage}_m{m}", storage)
        ok = r["lost"] == 0 and r["dropped"] == 0 and r["rate"] >= 0.95 * r["target"] and not r["faults"]
        r["ok"] = ok
        results.append((r, dur))
        if not ok:
            break
        best = m
    table = [
        (
            f"{r['m']}x",
            r["streams"],
            f"{dur:.0f}",
            r["target"],
            f"{r['rate']:.0f}",
            f"{r['mb_s']:.0f}",
            r["lost"],
            r["hw"],
            f"{r['cpu_pct']:.0f}",
            f"{r['us_msg']:.0f}",
            "ok" if r["ok"] else "LOSS/SLOW",
        )
        for r, dur in results
    ]
    print_table(
        f"End to end over Zenoh (publisher subprocess -> recorder in this process, camera_storage={storage})",
        (
            "load",
            "pairs+cams",
            "s",
            "target msg/s",
            "delivered msg/s",
            "MB/s on disk",
            "lost",
            "queue high water",
            "recorder CPU %",
            "CPU µs/msg",
            "result",
        ),
        table,
    )
    return results[0][0], best


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--publisher":
        port, m, dur, jp = sys.argv[2:6]
        sys.exit(_publisher(int(port), int(m), float(dur), jp))
    p = argparse.ArgumentParser(prog="biact bench recorder", description=__doc__.splitlines()[0])
    add_arguments(p)
    sys.exit(run(p.parse_args()))
