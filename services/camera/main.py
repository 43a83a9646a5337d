"""`biact camera --config FILE` (or `--sim`): publishes JPEG CameraFrames on biact/<rig>/camera/<name>.

Real cameras: one OpenCV capture thread per [[cameras]] entry. Sim: renders the world state the sim arm driver
publishes ([sim] section, or `--sim` with defaults). Status (frames, dropped, model mismatches) is a
queryable on
biact/<rig>/status/camera, presence a liveliness token. Ctrl-C / SIGTERM stop it.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from pathlib import Path

from common import keys
from common.config import load_config
from common.deployment import read_deployment
from common.entry import add_transport_arguments, transport_from
from common.errors import BiactError
from common.messages import Status
from common.sd_notify import Heartbeat, Notifier
from common.transport import TypedPublisher, declare_status, declare_token, open_session

from .capture import OpenCVCapture
from .config import CameraServiceConfig, SimCameraSpec, config_from_deployment
from .sim_camera import SimCamera
from .worker import CameraWorker

log = logging.getLogger("biact.camera")
SERVICE = "camera"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        help="camera TOML (services/camera/config.py) or a deployment file (with --camera)",
    )
    parser.add_argument("--camera", help="deployment file: the [cameras.<name>] entry this process runs")
    parser.add_argument("--sim", action="store_true", help="render the sim world (default [sim] settings)")
    parser.add_argument("--rig", help="rig name (overrides the config)")
    parser.add_argument("--task", help="sim: task whose objects the scene holds (e.g. pick_place)")
    parser.add_argument("--fps", type=float, help="sim: frames per second per camera")
    add_transport_arguments(parser)


def run(args: argparse.Namespace) -> int:
    raw = read_deployment(args.config)
    if raw is not None:
        cfg = config_from_deployment(raw, str(args.config), args.camera)
    else:
        cfg = load_config(args.config, CameraServiceConfig) if args.config else CameraServiceConfig()
    if args.rig:
        cfg.rig = args.rig
    if args.sim and cfg.sim is None:
        cfg.sim = SimCameraSpec()
    if cfg.sim is not None:
        if args.task:
            cfg.sim.task = args.task
        if args.fps:
            cfg.sim.fps = args.fps
    if not cfg.cameras and cfg.sim is None:
        raise BiactError("no cameras configured: add [[cameras]] or [sim] to the config, or pass --sim")
    session = open_session(transport_from(cfg.transport, args))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    workers: list[CameraWorker] = []
    sim: SimCamera | None = None
    try:
        for cam in cfg.cameras:
            cap = OpenCVCapture(
                cam.device,
                width=cam.width,
                height=cam.height,
                fps=cam.fps,
                fourcc=cam.fourcc,
                jpeg_quality=cam.jpeg_quality,
                loop=cam.loop,
            )
            workers.append(
                CameraWorker(cfg.rig, cam.name, cap, TypedPublisher(session, keys.camera(cfg.rig, cam.name)))
            )
        if cfg.sim is not None:
            sim = SimCamera(session, cfg.rig, cfg.sim)
            sim.start()
            log.info(
                "sim camera rendering %s at %.0f fps, model %.12s",
                ", ".join(cfg.sim.cameras),
                cfg.sim.fps,
                sim.model_hash,
            )
        for w in workers:
            w.start()
            log.info(
                "camera %s: %s %dx%d @ %.0f fps",
                w.name,
                w.capture.source,
                w.capture.width,
                w.capture.height,
                w.capture.fps,
            )

        def status() -> Status:
            counters: dict[str, int] = {}
            states = []
            for w in workers:
                counters.update({f"{w.name}.{k}": v for k, v in w.counters.items()})
                states.append(f"{w.name}:{w.state}")
            if sim is not None:
                counters.update({f"sim.{k}": v for k, v in sim.counters.items()})
                states.append(f"sim:{sim.state}")
            faults = [sim.last_error] if sim is not None and sim.last_error else []
            return Status(
                t_ns=time.time_ns(),
                service=SERVICE,
                rig=cfg.rig,
                state=" ".join(states),
                counters=counters,
                faults=faults,
            )

        status_server = declare_status(session, keys.status(cfg.rig, SERVICE), status)
        with declare_token(session, keys.alive(cfg.rig, SERVICE)):
            notifier = Notifier()
            notifier.ready()  # systemd Type=notify / `biact up`: publishing, status and token declared
            def healthy() -> bool:  # every capture thread (and the sim renderer) still runs
                return all(w.alive for w in workers) and (sim is None or sim._thread.is_alive())

            heartbeat = Heartbeat(notifier, healthy).start()
            while not stop.wait(0.5):
                if workers and not any(w.alive for w in workers) and sim is None:
                    log.info("every camera source ended")
                    break
            heartbeat.stop()
        status_server.undeclare()
    finally:
        for w in workers:
            w.stop()
        if sim is not None:
            sim.stop()
        session.close()
    return 0
