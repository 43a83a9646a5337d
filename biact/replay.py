"""`biact replay EPISODE.mcap [--speed X] [--loop] [--rig R]`: publish a recorded episode back over Zenoh at
its recorded timing (services/replay/player.py), for `biact viz`, `biact record` or a policy server without a
robot. `biact replay EPISODE.mcap --policy CKPT`: the open-loop regression check instead
(policy_server/open_loop.py): the recorded observations go into the checkpoint in-process, and the report says
how far its chunks are from the recorded leader.

    biact up sim ... / biact record --connect tcp/127.0.0.1:7447 --out /tmp/again
    biact replay runs/episodes/foam_ball_seed0000.mcap --connect tcp/127.0.0.1:7447 --rig replay
    biact replay runs/episodes/foam_ball_seed0000.mcap --policy runs/ckpt --plot /tmp/open_loop.png
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from common.errors import BiactError

log = logging.getLogger("biact.replay")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from common.entry import add_transport_arguments

    parser.add_argument("episode", type=Path, metavar="EPISODE.mcap", help="recorded episode (.mcap.tmp too)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="1 = recorded timing (default), 2 = twice as fast, 0 = as fast as possible")
    parser.add_argument("--loop", action="store_true",
                        help="start over at the end until Ctrl-C (time, seq and ticks move on)")
    parser.add_argument("--rig", help="publish as this rig (default: the recorded one)")
    parser.add_argument("--only", metavar="KINDS",
                        help="topic kinds to publish, e.g. state,camera (of: state, chunk, camera, cmd, "
                        "episode, clock, world; default all)")
    parser.add_argument("--wait", type=float, default=5.0, metavar="S",
                        help="wait up to S seconds for subscribers on every key first (default 5)")
    parser.add_argument("--config", type=Path,
                        help="deployment file: join its network as the recorded rig's host does")
    add_transport_arguments(parser)
    g = parser.add_argument_group("open-loop check (no Zenoh)")
    g.add_argument("--policy", type=Path, metavar="CKPT", help="score this checkpoint on the episode instead")
    g.add_argument("--stride", type=int, default=10, help="one observation every N samples (default 10)")
    g.add_argument("--plot", type=Path, metavar="PNG", help="recorded vs predicted leader angles")
    g.add_argument("--json", type=Path, metavar="FILE", help="the figures as JSON")
    g.add_argument("--device", default="cpu", help="torch device for the policy (default cpu)")


def _open_loop(args: argparse.Namespace) -> int:
    from policy_server.open_loop import check_checkpoint, write_json

    if not args.policy.is_dir():
        raise BiactError(f"{args.policy}: no checkpoint folder")
    res = check_checkpoint(args.episode, args.policy, stride=args.stride, device=args.device, plot=args.plot)
    print(res.table())
    if args.json:
        write_json(res, args.json)
        print(f"figures: {args.json}")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def _transport(args: argparse.Namespace, rig: str):
    from common import deployment
    from common.entry import transport_from

    raw = deployment.read_deployment(args.config)
    base = None
    if raw is not None:
        table = deployment.rig_table(raw, rig, str(args.config))
        base = deployment.transport_for_host(raw, str(table.get("host", "")), str(args.config), "replay")
    elif args.config is not None:
        raise BiactError(f"{args.config}: not a deployment file (no [deployment] table)")
    return transport_from(base, args)


def run(args: argparse.Namespace) -> int:
    if not args.episode.is_file():
        raise BiactError(f"{args.episode}: no such file")
    if args.policy is not None:
        return _open_loop(args)
    from tqdm import tqdm

    from common import keys
    from common.transport import open_session
    from services.replay.player import EpisodePlayer, ReplayOptions

    kinds = [k.strip() for k in args.only.split(",") if k.strip()] if args.only else None
    opts = ReplayOptions(speed=args.speed, loop=args.loop, rig=args.rig, kinds=kinds, wait_s=args.wait)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = None
    try:
        from services.replay.player import read_items

        found, count = read_items(args.episode, kinds)
        rig = args.rig or keys.parse(found[0]).rig
        session = open_session(_transport(args, rig))
        player = EpisodePlayer(session, args.episode, opts)
        log.info("replaying %s (%d messages on %d keys) as rig %s at %sx%s", args.episode, count, len(found),
                 player.rig, args.speed or "max", ", looping" if args.loop else "")
        total = None if args.loop else count
        with tqdm(total=total, unit="msg", desc="replay", disable=not sys.stderr.isatty()) as bar:
            report = player.run(stop, bar.update)
    finally:
        if session is not None:
            session.close()
    print(f"published {report.total} messages on {len(report.published)} keys in {report.seconds:.1f} s "
          f"({report.loops} pass(es)); late > 5 ms: {report.late}, worst {report.max_late_ms:.1f} ms")
    for key, n in sorted(report.published.items()):
        print(f"  {key}: {n}")
    return 0
