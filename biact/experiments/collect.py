"""Scripted teleop episodes written as episode MCAP files, in-process: the training data of sim experiments.

    biact sim collect --objects foam_ball,softball --episodes 25 --out runs/episodes

Each episode is the scripted bilateral teleoperation of `biact sim teleop`: the arm driver's own sim rig and
tick, in this process (biact.experiments.sim_session). What the live services would put on the wire goes
straight to the recorder's own writer (services.recorder.recorder.Recorder, fed with `offer()` instead of
Zenoh): the operator's EpisodeEvent start (meta: task, object, seed), the driver's state blocks of 10 samples
and its stage marks, the camera frames the sim camera service would render from each WorldState the driver
publishes (at --fps, JPEG, stamped with sim time), and a stop. So the file is exactly what the live recorder
writes from the arm driver and camera services.

Failed demonstrations are discarded (an EpisodeEvent discard, as a person would) unless keep_failed: the next
seed is tried, up to 3x the requested number per object.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common import keys
from common.entry import hw_size
from common.errors import BiactError, ConfigError

log = logging.getLogger("biact.collect")

DEFAULT_CAMERAS = ("overhead", "gripper")  # the paper's two cameras (overhead, on the follower's gripper)


@dataclass
class Collected:
    path: Path
    object: str
    seed: int
    stages: dict[str, bool]
    sim_s: float


def _offer(rec: Any, key: str, data: bytes, t_ns: int) -> None:
    """Offer and, if the writer's queue is full, wait for it: a dataset must not have holes."""
    deadline = time.monotonic() + 30.0
    while not rec.offer(key, data, recv_ns=t_ns):
        if time.monotonic() > deadline:
            raise BiactError("recorder queue stayed full for 30 s (disk too slow?)")
        time.sleep(0.01)


class _Wire:
    """What the services would publish, offered to the recorder as it happens: state blocks, the stage
    marks, and the frames of the cameras rendered from each world state."""

    def __init__(self, rec: Any, session: Any, cameras: Sequence[str], image_size: tuple[int, int],
                 quality: int = 90) -> None:
        from sim.render import SceneRenderer

        self.rec, self.session, self.cameras, self.quality = rec, session, list(cameras), quality
        h, w = image_size
        self.renderer = SceneRenderer(session.world.model, width=w, height=h)
        self.rig = session.driver.rig
        self.seq: dict[str, int] = {}

    def _put(self, key: str, msg: Any) -> None:
        from common.messages import encode

        msg.seq = self.seq.get(key, 0)
        self.seq[key] = msg.seq + 1
        _offer(self.rec, key, encode(msg), int(msg.t_ns))

    def attach(self) -> None:
        self.session.on_block = lambda msg, buffer: self._put(keys.state(self.rig, msg.arm), msg)
        self.session.on_world = self._world
        self.session.on_event = lambda ev: self._put(keys.episode(self.rig), ev)

    def detach(self) -> None:
        self.session.on_block = self.session.on_world = self.session.on_event = None

    def _world(self, ws: Any) -> None:
        from services.camera.sim_camera import encode_frame

        self.renderer.set_state(ws.qpos)
        for cam in self.cameras:
            self._put(keys.camera(self.rig, cam),
                      encode_frame(self.renderer.render(cam), self.rig, cam, ws.t_ns, self.quality))

    def event(self, event: str, name: str, task: str, meta: dict[str, Any]) -> None:
        from common.messages import EpisodeEvent

        ev = EpisodeEvent(t_ns=self.session.rig.now_ns(), rig=self.rig, event=event, episode=name, task=task,
                          meta=meta)
        self._put(keys.episode(self.rig), ev)

    def close(self) -> None:
        self.renderer.close()


def collect(objects: Sequence[str], episodes: int, out_dir: Path, *, seed: int = 0, task: str = "pick_place",
            rig: str = "omx", arm: str = "main", cameras: Sequence[str] = DEFAULT_CAMERAS,
            image_size: tuple[int, int] = (360, 640), fps: float = 50.0, max_s: float = 14.0,
            robot_config: str | None = None, keep_failed: bool = False, progress: bool = True,
            on_episode: Callable[[Collected], None] | None = None) -> list[Collected]:
    """`episodes` teleop episodes per object as MCAP files in out_dir. Returns what was written."""
    from tqdm import tqdm

    from biact.experiments.sim_session import SimSession, sim_rig_config
    from services.recorder.config import RecorderConfig
    from services.recorder.recorder import Recorder
    from sim.objects import OBJECTS

    for o in objects:
        if o not in OBJECTS:
            raise ConfigError("--objects", "objects", f"unknown object '{o}'", ", ".join(OBJECTS))
    if episodes < 1:
        raise ConfigError("--episodes", "episodes", f"must be >= 1, got {episodes}")
    if not 1.0 <= fps <= 1000.0:
        raise ConfigError("--fps", "fps", f"got {fps}", "1 .. 1000")
    out_dir = Path(out_dir)
    rec = Recorder(RecorderConfig(rig=rig, stop_linger_s=0.0), out_dir)
    rec.start()
    written: list[Collected] = []
    bar = tqdm(total=len(objects) * episodes, unit="ep", desc="collect", dynamic_ncols=True,
               disable=not progress)
    cfg = sim_rig_config("omx", task, arm, rig=rig, pace="realtime", world_rate_hz=fps)
    try:
        for obj in objects:
            session = SimSession(cfg, object_name=obj, robot=robot_config)
            missing = [c for c in cameras if c not in _camera_names(session.world.model)]
            if missing:
                session.close()
                raise ConfigError("--cameras", "cameras", f"not in the scene: {missing}",
                                  ", ".join(_camera_names(session.world.model)))
            wire = _Wire(rec, session, cameras, image_size)
            try:
                got, s = 0, seed
                while got < episodes and s < seed + 3 * episodes:
                    name = f"{obj}_seed{s:04d}"
                    wire.event("start", name, task, {"task": task, "object": obj, "seed": s,
                                                     "source": "sim_teleop"})
                    wire.attach()
                    try:
                        run = session.teleop_episode(name, s, max_s=max_s)
                    finally:
                        wire.detach()
                    if run.success or keep_failed:
                        wire.event("stop", name, task, {})
                        c = Collected(out_dir / f"{name}.mcap", obj, s, run.stages, run.sim_s)
                        written.append(c)
                        got += 1
                        bar.update(1)
                        if on_episode is not None:
                            on_episode(c)
                    else:
                        wire.event("discard", name, task, {})
                        log.info("%s seed %d: demonstration failed (%s), not kept", obj, s, run.failure)
                    s += 1
                if got < episodes:
                    log.warning("%s: only %d of %d demonstrations succeeded", obj, got, episodes)
            finally:
                wire.close()
                session.close()
    finally:
        bar.close()
        rec.close()
    if rec.faults:
        raise BiactError(f"recorder: {'; '.join(rec.faults)}")
    missing_files = [c.path for c in written if not c.path.is_file()]
    if missing_files:
        raise BiactError(f"recorder did not finish {missing_files[:3]}")
    return written


def _camera_names(model: Any) -> list[str]:
    from sim.render import camera_names

    return camera_names(model)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--objects", default="foam_ball,softball", metavar="A,B,...",
                        help="comma-separated objects, or 'all' (default foam_ball,softball: the paper's)")
    parser.add_argument("--episodes", type=int, default=25, metavar="N",
                        help="successful demonstrations per object (default 25, as in the paper)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="first seed (default 0)")
    parser.add_argument("--out", type=Path, default=Path("runs/episodes"), metavar="DIR")
    parser.add_argument("--cameras", default=",".join(DEFAULT_CAMERAS), metavar="A,B",
                        help="cameras to record (default overhead,gripper)")
    parser.add_argument("--image-size", type=hw_size, default=(360, 640), metavar="HxW",
                        help="recorded frame size (default 360x640, as the sim camera service)")
    parser.add_argument("--fps", type=float, default=50.0, help="camera frames per second (default 50)")
    parser.add_argument("--rig", default="omx", help="rig name in the recorded keys (default omx)")
    parser.add_argument("--arm", default="main", help="arm (pair) name (default main, as deploy/sim.toml)")
    parser.add_argument("--keep-failed", action="store_true", help="also write failed demonstrations")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim.objects import OBJECTS

    objects = list(OBJECTS) if args.objects == "all" else [s.strip() for s in args.objects.split(",") if s]
    cams = [c.strip() for c in args.cameras.split(",") if c.strip()]

    def on_episode(c: Collected) -> None:
        tqdm.write(f"{c.path.name}: {c.sim_s:.1f} s, stages {c.stages}")

    got = collect(objects, args.episodes, args.out, seed=args.seed, rig=args.rig, arm=args.arm, cameras=cams,
                  image_size=args.image_size, fps=args.fps, keep_failed=args.keep_failed,
                  on_episode=on_episode)
    print(f"{len(got)} episodes in {args.out}/")
    return 0
