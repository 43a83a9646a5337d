"""`biact operator --rig R [--pedal /dev/input/eventN]`: start, stop, discard and mark episodes, change modes.

Interactive: raw terminal keys (space start/stop, d discard, m mark, t teleop, h hold, e estop, q quit) and/or
a foot pedal; the live episode state is printed on one line. Scripted: `--send start --task pick_place
--episode ep0001` publishes one event (or `--send teleop` one mode Command) and exits.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import select
import sys
import termios
import time
import tty
from pathlib import Path

from common import keys
from common.clock import SimClock
from common.deployment import read_deployment, rig_table, transport_for_host
from common.entry import add_transport_arguments, transport_from
from common.errors import BiactError
from common.messages import EVENTS, MODES, Command, EpisodeEvent
from common.transport import TypedPublisher, declare_token, open_session

from .episodes import KEYS, EpisodeControl
from .pedal import Pedal

log = logging.getLogger("biact.operator")


def _meta(items: list[str]) -> dict[str, str | int | float]:
    out: dict[str, str | int | float] = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise BiactError(f"--meta {item!r}: expected KEY=VALUE")
        for conv in (int, float):
            with contextlib.suppress(ValueError):
                out[k] = conv(v)
                break
        else:
            out[k] = v
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rig", required=True, help="rig name")
    parser.add_argument(
        "--config", type=Path, help="deployment file: join the Zenoh network of the rig's host"
    )
    parser.add_argument(
        "--clock",
        choices=("sim", "realtime"),
        help="stamp events with the sim clock (biact/<rig>/clock) or the host clock "
        "(default: the deployment's [deployment] clock, else realtime)",
    )
    parser.add_argument("--pedal", help="foot pedal event device, e.g. /dev/input/event5")
    parser.add_argument("--send", choices=EVENTS + MODES, help="publish one event or mode command and exit")
    parser.add_argument("--episode", default="", help="episode name (--send); interactive: name prefix")
    parser.add_argument("--task", default="", help="task name written into the episode metadata")
    parser.add_argument(
        "--meta",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="episode metadata (object=softball, notes=...), repeatable",
    )
    parser.add_argument("--arms", default="", help="comma-separated arms for a mode command (default all)")
    parser.add_argument(
        "--wait",
        type=float,
        default=3.0,
        help="--send: seconds to wait for a subscriber (recorder/arm driver) before publishing",
    )
    add_transport_arguments(parser)


def _publishers(session, rig: str) -> tuple[TypedPublisher, TypedPublisher]:
    return TypedPublisher(session, keys.episode(rig)), TypedPublisher(session, keys.cmd(rig))


class Stamper:
    """Event times on the deployment clock: the sim time from biact/<rig>/clock in a sim deployment (so events
    line up with the state blocks in the episode file; common.clock.SimClock follows it), the host's realtime
    clock otherwise."""

    def __init__(self, session, rig: str, sim: bool) -> None:  # noqa: ANN001
        self.sim = sim
        self.clock = SimClock().follow(session, rig) if sim else None

    def wait(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while self.clock is not None and not self.clock.started and time.monotonic() < deadline:
            time.sleep(0.02)
        if self.clock is not None and not self.clock.started:
            log.warning("no sim clock on %s yet: stamping with the host clock", "biact/<rig>/clock")

    def now_ns(self) -> int:
        c = self.clock
        return c.now_ns() if c is not None and c.started else time.time_ns()

    def close(self) -> None:
        if self.clock is not None:
            self.clock.close()


def _send(pub: TypedPublisher, msg, wait: float) -> None:
    deadline = time.monotonic() + wait
    while not pub.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    if not pub.matching:
        log.warning("nobody subscribes to %s yet; publishing anyway", pub.key)
    pub.put(msg)


def run(args: argparse.Namespace) -> int:
    meta = _meta(args.meta)
    raw = read_deployment(args.config)
    base = None
    sim_clock = args.clock == "sim"
    if raw is not None:
        if args.clock is None:
            sim_clock = raw.get("deployment", {}).get("clock") == "sim"
        base = transport_for_host(
            raw, str(rig_table(raw, args.rig, str(args.config)).get("host", "")), str(args.config), "operator"
        )
    elif args.config is not None:
        raise BiactError(f"{args.config}: not a deployment file (no [deployment] table)")
    session = open_session(transport_from(base, args))
    stamp = None
    try:
        ev_pub, cmd_pub = _publishers(session, args.rig)
        stamp = Stamper(session, args.rig, sim_clock)
        if args.send:
            stamp.wait(args.wait)
            now = stamp.now_ns()
            if args.send in EVENTS:
                if args.send != "start" and not args.episode:
                    log.info(
                        "no --episode: the recorder applies %s to the episode it is recording", args.send
                    )
                msg = EpisodeEvent(
                    t_ns=now, rig=args.rig, event=args.send, episode=args.episode, task=args.task, meta=meta
                )
                _send(ev_pub, msg, args.wait)
            else:
                arms = [a for a in args.arms.split(",") if a]
                _send(
                    cmd_pub,
                    Command(t_ns=now, rig=args.rig, mode=args.send, arms=arms, reason="operator"),
                    args.wait,
                )
            time.sleep(0.2)  # let the put leave before the session closes
            print(f"sent {args.send} to {args.rig}")
            return 0
        with declare_token(session, keys.alive(args.rig, "operator")):
            return _interactive(args, meta, ev_pub, cmd_pub, stamp)
    finally:
        if stamp is not None:
            stamp.close()
        session.close()


def _interactive(
    args: argparse.Namespace, meta: dict, ev_pub: TypedPublisher, cmd_pub: TypedPublisher, stamp: Stamper
) -> int:
    ctl = EpisodeControl(rig=args.rig, task=args.task, prefix=args.episode or "ep", meta=meta)
    pedal = Pedal(args.pedal) if args.pedal else None
    stdin_tty = sys.stdin.isatty()
    if not stdin_tty and pedal is None:
        raise BiactError("no terminal and no --pedal: nothing to read keys from (use --send for scripts)")
    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd) if stdin_tty else None
    try:
        if stdin_tty:
            tty.setcbreak(fd)  # keys arrive one by one, unechoed; Ctrl-C still interrupts
        sys.stdout.write(ctl.line() + "\n")
        sources = [fd] if stdin_tty else []
        if pedal is not None:
            sources.append(pedal.fileno())
        while True:
            ready, _, _ = select.select(sources, [], [], 0.5)
            actions: list[str] = []
            if fd in ready and stdin_tty:
                ch = os.read(fd, 1).decode(errors="ignore").lower()
                actions.append(KEYS.get(ch, ""))
            if pedal is not None and pedal.fileno() in ready:
                actions += pedal.actions()
            for action in actions:
                if action == "quit":
                    if ctl.current:
                        sys.stdout.write(f"\n{ctl.current} is still recording: stopping it\n")
                        for m in ctl.handle("start_stop", stamp.now_ns()):
                            ev_pub.put(m)
                    sys.stdout.write("\nbye\n")
                    return 0
                for m in ctl.handle(action, stamp.now_ns()):
                    (ev_pub if isinstance(m, EpisodeEvent) else cmd_pub).put(m)
                if action:
                    sys.stdout.write("\r\033[K" + ctl.line())
                    sys.stdout.flush()
    finally:
        if old is not None:
            termios.tcsetattr(fd, termios.TCSADRAIN, old)
        if pedal is not None:
            pedal.close()
