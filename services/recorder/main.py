"""`biact record --config FILE --out DIR`: the recorder service.

Subscribes to everything of its rig (`biact/<rig>/**`), keeps what the TOPICS table marks as recorded, and
writes one MCAP file per episode, started and ended by EpisodeEvents (recorder.py). Status is a queryable
(`biact/<rig>/status/recorder`), presence a liveliness token. Ctrl-C / SIGTERM finish an open episode cleanly.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from pathlib import Path

import zenoh

from common import deployment, keys
from common.deployment import rig_table
from common.entry import add_transport_arguments, standalone_main, transport_from
from common.errors import BiactError
from common.messages import Status
from common.sd_notify import Heartbeat, Notifier
from common.transport import TransportConfig, declare_status, declare_token, open_session

from .config import RecorderConfig, load_recorder_config
from .recorder import Recorder

log = logging.getLogger("biact.recorder")
SERVICE = "recorder"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        help="recorder TOML (services/recorder/config.py) or a deployment file ([recorder] section)",
    )
    parser.add_argument("--out", type=Path, help="output directory (overrides the config's `out`)")
    parser.add_argument(
        "--rig", help="rig name (overrides the config's `rig`; with a deployment: only this rig)"
    )
    add_transport_arguments(parser)


def _robot_config_files(rig: dict) -> list[str]:
    """The robot config TOML a rig names: a path, or a robot name (common.robots)."""
    from common.errors import ConfigError
    from common.robots import robot_config_path

    robot = str(rig.get("robot", ""))
    if not robot:
        return []
    if robot.endswith(".toml"):
        path = Path(robot)
    else:
        try:
            path = robot_config_path(robot)
        except ConfigError:
            return []
    return [str(path)] if path.is_file() else []


def _from_deployment(
    raw: dict, file: str, only_rig: str | None
) -> tuple[list[RecorderConfig], TransportConfig]:
    """One RecorderConfig per rig of the deployment ([recorder] dir/<rig>), and the recorder host's
    transport."""
    from common.config import from_dict

    section = dict(raw.get("recorder", {}))
    host = section.pop("host", "")
    out = section.pop("dir", "runs/episodes")
    rigs = [only_rig] if only_rig else list(raw.get("rigs", {}))
    if not rigs:
        raise BiactError(f"{file}: no [rigs.*] to record")
    cfgs = []
    for rig in rigs:
        table = rig_table(raw, rig, file)
        # Every episode carries the rig's setup: the deployment file (arms, ports, limits, chunk settings) and
        # the robot config with its gains, unless the [recorder] table lists its own files.
        configs = section.get("robot_configs") or [file, *_robot_config_files(table)]
        cfg = from_dict(
            {**section, "rig": rig, "out": str(Path(out) / rig), "robot_configs": configs},
            RecorderConfig,
            file=file,
            path="recorder",
        )
        cfg.source = file
        cfgs.append(cfg)
    return cfgs, deployment.transport_for_host(raw, host, file, SERVICE)


def run(args: argparse.Namespace) -> int:
    raw = deployment.read_deployment(args.config)
    if raw is not None:
        cfgs, base_transport = _from_deployment(raw, str(args.config), args.rig)
        if args.out:
            for c in cfgs:
                c.out = str(args.out / c.rig) if len(cfgs) > 1 else str(args.out)
    else:
        cfg = load_recorder_config(args.config)
        if args.rig:
            cfg.rig = args.rig
        if args.out:
            cfg.out = str(args.out)
        cfgs, base_transport = [cfg], cfg.transport
    recorders = {c.rig: Recorder(c, Path(c.out)) for c in cfgs}
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def status_fn(rig: str, recorder: Recorder):
        def status() -> Status:
            state, counters, stats, faults = recorder.snapshot()
            return Status(
                t_ns=time.time_ns(),
                service=SERVICE,
                rig=rig,
                state=state,
                counters=counters,
                stats=stats,
                faults=faults,
            )

        return status

    def on_sample_for(recorder: Recorder):
        def on_sample(sample: zenoh.Sample) -> None:
            # Zenoh's thread: copy the bytes and stamp the time, nothing else (offer never blocks).
            recorder.offer(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

        return on_sample

    for r in recorders.values():
        r.start()
    session = open_session(transport_from(base_transport, args))
    declared: list = []
    try:
        for rig, r in recorders.items():
            declared.append(session.declare_subscriber(keys.rig_all(rig), on_sample_for(r)))
            declared.append(declare_status(session, keys.status(rig, SERVICE), status_fn(rig, r)))
            declared.append(declare_token(session, keys.alive(rig, SERVICE)))
            log.info("recording rig %s into %s (ready)", rig, Path(r.cfg.out).resolve())
        last = {rig: r.queue.dropped for rig, r in recorders.items()}
        notifier = Notifier()
        notifier.ready()  # systemd Type=notify / `biact up`: subscribed, status and token declared
        heartbeat = Heartbeat(notifier, lambda: all(r._thread is not None and r._thread.is_alive()
                                                    for r in recorders.values())).start()
        while not stop.wait(5.0):
            for rig, r in recorders.items():
                if r.queue.dropped != last[rig]:
                    log.error(
                        "rig %s: dropped %d message(s) in the last 5 s (queue high water %d items)",
                        rig,
                        r.queue.dropped - last[rig],
                        r.queue.high_water_items,
                    )
                last[rig] = r.queue.dropped
        heartbeat.stop()
        for d in reversed(declared):
            d.undeclare()
    finally:
        for r in recorders.values():
            r.close()
        session.close()
    failed = False
    for rig, r in recorders.items():
        _, counters, _, faults = r.snapshot()
        log.info(
            "recorder %s stopped: %d episode(s) finished, %d dropped, %d invalid",
            rig,
            counters["episodes_ok"],
            counters["dropped_queue_full"],
            counters["invalid"],
        )
        failed |= bool(faults)
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    return standalone_main("biact record", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
