"""`biact viz --rig R`: a live Foxglove WebSocket server for one rig.

    biact up sim                                    # in one terminal
    biact viz --rig omx --config deploy/sim.toml    # in another; open Foxglove, connect to ws://localhost:8765
                                                    # and import services/viz/layouts/omx_sim.json

Subscribes to the rig's keys and serves joint states (θ, θ̇, τ, currents of leader and follower), camera
images, incoming chunks (the planned leader trajectory), modes and episode state (bridge.py), decimated to
what a viewer needs; a Zenoh callback only copies bytes, so the rig's publishers never wait on a viewer.
`--write-layout FILE` writes a Foxglove layout for the arms and cameras the rig is publishing and exits.
Status is a queryable on biact/<rig>/status/viz, presence a liveliness token.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from pathlib import Path

from common import deployment, keys
from common.entry import standalone_main
from common.errors import BiactError
from common.messages import Status
from common.names import is_name
from common.transport import declare_status, declare_token, open_session

log = logging.getLogger("biact.viz")
SERVICE = "viz"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.entry import add_transport_arguments

    parser.add_argument("--rig", required=True, help="rig to show")
    parser.add_argument("--config", type=Path,
                        help="deployment file: join its network as the rig's host does")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address the WebSocket server binds (default 127.0.0.1; 0.0.0.0: any)")
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765, Foxglove's)")
    parser.add_argument("--joint-hz", type=float, default=100.0,
                        help="joint samples per second per arm (default 100 of the 1 kHz)")
    parser.add_argument("--image-hz", type=float, default=30.0,
                        help="frames per second per camera (default 30)")
    parser.add_argument("--write-layout", type=Path, metavar="FILE",
                        help="write a Foxglove layout for what the rig publishes (waits up to 10 s) and exit")
    add_transport_arguments(parser)


def _transport(args: argparse.Namespace):
    from common.entry import transport_from

    raw = deployment.read_deployment(args.config)
    base = None
    if raw is not None:
        table = deployment.rig_table(raw, args.rig, str(args.config))
        base = deployment.transport_for_host(raw, str(table.get("host", "")), str(args.config), SERVICE)
    elif args.config is not None:
        raise BiactError(f"{args.config}: not a deployment file (no [deployment] table)")
    return transport_from(base, args)


def _write_layout(session, rig: str, path: Path) -> int:
    """Listen to the rig for up to 10 s, then write the layout of the arms and cameras seen."""
    from common.messages import JointStateBlock, decode

    from .layout import write

    arms: dict[str, list[str]] = {}
    cams: set[str] = set()
    last_new = [time.monotonic()]

    def on_sample(sample) -> None:
        try:
            info = keys.parse(str(sample.key_expr))
        except ValueError:
            return
        if info.kind == "state" and info.name not in arms:
            try:
                arms[info.name] = list(decode(sample.payload.to_bytes(), JointStateBlock).joints)
                last_new[0] = time.monotonic()
            except Exception:  # noqa: BLE001 - a bad block is simply not used for the layout
                pass
        elif info.kind == "camera" and info.name not in cams:
            cams.add(info.name)
            last_new[0] = time.monotonic()

    sub = session.declare_subscriber(keys.rig_all(rig), on_sample)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and not (arms and time.monotonic() - last_new[0] > 2.0):
        time.sleep(0.1)
    sub.undeclare()
    if not arms:
        raise BiactError(f"rig {rig}: no state blocks in 10 s (is it running, and is --connect right?)")
    write(path, rig, dict(sorted(arms.items())), sorted(cams))
    cameras = ", ".join(sorted(cams)) or "-"
    print(f"{path}: layout for rig {rig}, arms {', '.join(sorted(arms))}, cameras {cameras}")
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        import foxglove
    except ImportError:
        raise BiactError("biact viz needs foxglove-sdk: pip install foxglove-sdk") from None
    from .bridge import VizBridge

    if not is_name(args.rig):
        raise BiactError(f"--rig {args.rig!r}: must match [a-z][a-z0-9_]{{0,31}}")
    session = open_session(_transport(args))
    try:
        if args.write_layout:
            return _write_layout(session, args.rig, args.write_layout)
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        ctx = foxglove.Context()
        server = foxglove.start_server(name=f"biact {args.rig}", host=args.host, port=args.port, context=ctx,
                                       capabilities=[foxglove.Capability.Time])
        bridge = VizBridge(session, args.rig, ctx, joint_hz=args.joint_hz, image_hz=args.image_hz)

        def status() -> Status:
            return Status(t_ns=time.time_ns(), service=SERVICE, rig=args.rig, state=f"serving :{server.port}",
                          counters=dict(bridge.stats.counters), stats={}, faults=[])

        status_q = declare_status(session, keys.status(args.rig, SERVICE), status)
        token = declare_token(session, keys.alive(args.rig, SERVICE))
        log.info("Foxglove WebSocket server for rig %s on ws://%s:%d (ready)", args.rig, args.host,
                 server.port)
        try:
            while not stop.wait(0.1):
                if bridge.latest_t_ns:
                    server.broadcast_time(bridge.latest_t_ns)  # Foxglove's clock follows the rig's
        finally:
            token.undeclare()
            status_q.undeclare()
            bridge.close()
            server.stop()
        c = bridge.stats.counters
        log.info("viz stopped: %d received, %d published, %d invalid", c["received"], c["published"],
                 c["invalid"])
    finally:
        session.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    return standalone_main("biact viz", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
