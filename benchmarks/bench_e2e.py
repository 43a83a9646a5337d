"""`biact bench e2e`: observation published -> chunk received at the arm, minus the model's own time.

Three processes on loopback Zenoh (scouting off, a free port):
- this one plays the rig: at 100 Hz it publishes two JPEG camera frames (640x360, like the camera service) and
  then a state block whose last sample is stamped with the wall clock (time.time_ns()), frames stamped the
  same, so a chunk's obs_t_ns is the moment its observation was published;
- the policy server (`python -m policy_server.server`, the real one) with the tiny model, threshold 1.0 so it
  answers every new observation;
- a stand-in for the arm driver that subscribes to the chunk key and records time.time_ns() - obs_t_ns on
  arrival (same host, same CLOCK_REALTIME).
The figure is median(observation -> chunk at the arm) - median(model forward), the model time read from the
server's status queryable. Target (DESIGN.md 10): <= 3 ms on loopback. Noisy on this shared VM: medians only.

It runs twice, side by side: the server as deployed (holding the CPU wake-up latency at 0 µs through PM QoS,
common/realtime.py) and the server with `--wake-latency-us -1` (the kernel's default idle states), because on
a VM a halted vCPU wakes into cold caches and that shows up in every stage of the path.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common.entry import standalone_main
from common.report import print_table

RIG = "bench"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stand_in(endpoint: str, n: int, timeout_s: float) -> int:
    """The arm-driver stand-in: print a JSON list of arrival latencies (ms) of up to n chunks."""
    from common import keys
    from common.messages import ActionChunk
    from common.transport import TransportConfig, TypedSubscriber, open_session

    lat: list[float] = []
    with open_session(TransportConfig(connect=[endpoint])) as session:

        def on_chunk(msg: ActionChunk, key: str) -> None:
            lat.append((time.time_ns() - msg.obs_t_ns) / 1e6)

        sub = TypedSubscriber(session, keys.chunk(RIG, "main"), ActionChunk, on_message=on_chunk)
        print("ready", flush=True)
        deadline = time.monotonic() + timeout_s
        while len(lat) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    print(json.dumps(lat), flush=True)
    return 0


def _tiny_checkpoint(folder: Path) -> Path:
    from policy_server.synthetic import make_episodes
    from policy_server.train import TrainConfig, train

    eps = make_episodes(2, steps=40, image_size=(64, 112))
    return train(
        TrainConfig(data=eps, out=folder / "tiny", preset="tiny", steps=5, progress=False, val_fraction=0.5)
    )


def bench(checkpoint: Path | None, seconds: float, threads: int, compare: bool = False) -> None:
    with tempfile.TemporaryDirectory(prefix="bench_e2e_") as tmp:
        ckpt = checkpoint or _tiny_checkpoint(Path(tmp))
        rows = []
        passes: list[tuple[str, int, int, tuple[str, ...]]] = [
            ("kernel default idle (--wake-latency-us -1)", -1, threads, ()),
            ("as deployed: wake-latency hold 0 us", 0, threads, ()),
        ]
        if compare:
            other = 2 if threads == 1 else 1
            passes += [(f"hold 0 us, {other} torch threads", 0, other, ()),
                       ("hold 0 us, frames decoded on the loop thread (--decoders 0)", 0, threads,
                        ("--decoders", "0")),
                       ("hold 0 us, one decoder thread (--decoders 1)", 0, threads, ("--decoders", "1"))]
        for label, wake, n_threads, extra in passes:
            rows.append((label, *_bench_once(ckpt, seconds, n_threads, wake, label, extra)))
    print_table(
        "end to end: side by side (same checkpoint, same load)",
        ["server", "obs -> chunk ms", "model ms", "e2e minus model ms", "target", "verdict"],
        [(label, f"{e2e:.2f}", f"{model:.2f}", f"{e2e - model:.2f}", "<= 3.00",
          "ok" if e2e - model <= 3.0 else "OVER") for label, e2e, model in rows],
    )


def _bench_once(ckpt: Path, seconds: float, threads: int, wake_us: int, label: str,
                extra: tuple[str, ...] = ()) -> tuple[float, float]:
    """One pass; prints its table and returns (median obs -> chunk ms, median model forward ms)."""
    import cv2

    from common import keys
    from common.messages import ArmSignals, CameraFrame, JointStateBlock
    from common.transport import TransportConfig, TypedPublisher, alive_now, open_session, query_status

    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    n_expected = int(seconds * 100)
    with open_session(TransportConfig(listen=[ep])) as session:
        server = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "policy_server.server",
                "--checkpoint",
                str(ckpt),
                "--rig",
                RIG,
                "--connect",
                ep,
                "--threshold",
                "1.0",
                "--wake-latency-us",
                str(wake_us),
                "--threads",
                str(threads),
                *extra,
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        arm = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "benchmarks.bench_e2e",
                "--stand-in",
                ep,
                "--n",
                str(n_expected),
                "--timeout",
                str(seconds + 30),
            ],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        try:
            assert arm.stdout is not None and arm.stdout.readline().strip() == "ready"
            deadline = time.monotonic() + 90
            while not alive_now(session, keys.alive(RIG, "policy"), timeout=0.5):
                if server.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("policy server did not come up")
            rng = np.random.default_rng(0)
            img = cv2.GaussianBlur(rng.integers(0, 255, (360, 640, 3), dtype=np.uint8), (9, 9), 3)
            jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
            pubs = {c: TypedPublisher(session, keys.camera(RIG, c)) for c in ("top", "wrist")}
            state = TypedPublisher(session, keys.state(RIG, "main"))
            joints = ["j1", "j2", "j3", "j4", "gripper"]
            sig = ArmSignals.zeros(10, 5)
            t_end = time.monotonic() + seconds
            next_t = time.monotonic()
            sent = 0
            put_ms: list[float] = []  # the rig's own side: the two frames and the state block put
            while time.monotonic() < t_end:
                now = time.time_ns()
                for c, p in pubs.items():
                    p.put(
                        CameraFrame(
                            t_ns=now, rig=RIG, camera=c, encoding="jpeg", width=640, height=360, data=jpeg
                        )
                    )
                state.put(
                    JointStateBlock(
                        t_ns=now - 9_000_000,
                        rig=RIG,
                        arm="main",
                        joints=joints,
                        first_tick=sent * 10,
                        n=10,
                        dt_ns=1_000_000,
                        mode="autonomous",
                        leader=sig,
                        follower=sig,
                    )
                )
                put_ms.append((time.time_ns() - now) / 1e6)
                sent += 1
                next_t += 0.01
                time.sleep(max(0.0, next_t - time.monotonic()))
            status = query_status(session, keys.status(RIG, "policy"))
            out, _ = arm.communicate(timeout=60)
            lat = json.loads(out.strip().splitlines()[-1])
        finally:
            for p in (server, arm):
                if p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(10)
                    except subprocess.TimeoutExpired:
                        p.kill()
    st = status[0] if status else None
    model = st.stats.get("model_ms_median", float("nan")) if st else float("nan")
    predict = st.stats.get("infer_ms_median", float("nan")) if st else float("nan")
    med = float(np.median(lat)) if lat else float("nan")

    def stat(name: str) -> float:
        return st.stats.get(name, float("nan")) if st else float("nan")

    # where the time goes, on the one wall clock of this host: the rig's puts, transport to the server (the
    # state's age on arrival, which includes the puts), the server (arrival -> chunk published), and the
    # rest, transport back to the arm (obs -> chunk minus the two before it; medians: roughly additive)
    hop_in, server_ms = stat("state_age_on_arrival_ms_median"), stat("state_to_chunk_ms_median")
    rows = [
        [
            "observation -> chunk at the arm",
            len(lat),
            f"{med:.2f}",
            f"{np.percentile(lat, 90):.2f}" if lat else "-",
        ],
        ["model forward (server status)", st.counters.get("inferences", 0) if st else 0, f"{model:.2f}", ""],
        ["predict incl. preprocessing", "", f"{predict:.2f}", ""],
        ["state arrival -> forward starts (server: assembly, decode wait)", "",
         f"{st.stats.get('state_to_forward_ms_median', float('nan')):.2f}" if st else "-", ""],
        ["state arrival -> chunk published (server)", "", f"{server_ms:.2f}", ""],
        ["rig: two frames + state block put", len(put_ms), f"{np.median(put_ms):.2f}" if put_ms else "-", ""],
        ["observation -> state at the server (puts + transport in)", "", f"{hop_in:.2f}", ""],
        ["chunk published -> at the arm (rest: transport out)", "", f"{med - hop_in - server_ms:.2f}", ""],
        ["e2e minus model (target <= 3 ms)", "", f"{med - model:.2f}", ""],
    ]
    print_table(
        f"end to end [{label}]: loopback, tiny model, 2 JPEG cameras 640x360, {sent} observations at 100 Hz",
        ["what", "n", "median ms", "p90 ms"],
        rows,
    )
    if st:
        print(f"server counters: {st.counters}")
        settings = {k.split(":", 1)[1]: v for k, v in st.stats.items() if k.startswith("setting:")}
        engine = [k.split(":", 1)[1] for k in st.stats if k.startswith("engine:")]
        print(f"server settings (its status): engine {', '.join(engine) or '?'}; "
              + ", ".join(f"{k} {v:g}" for k, v in settings.items()))
    return med, model


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", type=Path, help="checkpoint to serve (default: train a tiny one first)")
    p.add_argument(
        "--seconds", type=float, default=10.0, help="how long to publish observations (default 10)"
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads in the server (default 1)")
    p.add_argument("--compare", action="store_true",
                   help="also run the other torch thread count and the decoder placements (0, 1 threads), "
                        "side by side, to choose them by measurement")
    p.add_argument("--stand-in", metavar="ENDPOINT", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, default=1000, help=argparse.SUPPRESS)
    p.add_argument("--timeout", type=float, default=60.0, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    if args.stand_in:
        return stand_in(args.stand_in, args.n, args.timeout)
    bench(args.checkpoint, args.seconds, args.threads, args.compare)
    return 0


def main(argv: list[str] | None = None) -> int:
    return standalone_main("python -m benchmarks.bench_e2e", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
