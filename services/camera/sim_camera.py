"""The sim camera: renders named cameras from the WorldState the sim arm driver publishes.

The renderer's model must be the arm driver's model, or the pictures lie. Both are built from the same scene
description (a callable such as sim.robots.omx.build_scene, plus the task that adds its objects) and compiled
by SimWorld, whose model_hash is sha256 of the scene's MJCF; a WorldState whose `model` differs is refused and
counted (`model_mismatch`), never rendered.

The sim arm driver rebuilds its world when an episode asks for another object (EpisodeEvent start meta
`object`),
which changes the hash. The camera follows: it listens to episode events and, when the object changes, builds
that scene too and keeps every model it built by hash, so it switches as soon as the new world states arrive.

Rendering runs at the camera rate on one thread (it owns the GL context) from the newest world state; world
states that arrive faster are superseded, counted as `superseded`, not queued. Frame t_ns is the world's sim
time, so images line up with the state blocks of the same tick.
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from common import keys
from common.messages import CameraFrame, EpisodeEvent, WorldState
from common.transport import TypedPublisher, TypedSubscriber

from .config import SimCameraSpec

log = logging.getLogger("biact.camera.sim")

ModelBuilder = Callable[
    [str | None], tuple[Any, str]
]  # (object name or None) -> (mujoco.MjModel, model hash)


def scene_builder(spec: SimCameraSpec) -> ModelBuilder:
    """A builder that makes the same compiled world as the sim arm driver: scene callable, task, SimWorld.

    The task gets the first pair of the scene (as the arm driver does) unless task_args names one; a bimanual
    (ALPHA-alpha) task gets all of them."""

    def build(object_name: str | None) -> tuple[Any, str]:
        from sim.world import SimWorld

        module, _, func = spec.scene.partition(":")
        scene_args = _tuples(spec.scene_args)
        scene = getattr(importlib.import_module(module), func)(**scene_args)
        if spec.task:
            from sim.tasks import TASKS, make_task

            kw = dict(spec.task_args)
            pairs = tuple(scene_args.get("pairs", ("arm",)))
            if spec.task in TASKS and TASKS[spec.task][2] == "alpha":
                kw.setdefault("pairs", pairs)  # a bimanual task works with both pairs (sim.operators.setup)
            else:
                kw.setdefault("pair", pairs[0])
            if object_name:
                kw["object_name"] = object_name
            make_task(spec.task, **kw).build(scene)
        world = SimWorld(scene)
        return world.model, world.model_hash

    return build


def encode_frame(rgb: np.ndarray, rig: str, camera: str, t_ns: int, quality: int) -> CameraFrame:
    """A rendered RGB image as the CameraFrame this service publishes (JPEG at `quality`): the one encoding
    of a sim frame, so in-process runs (biact eval, biact sim collect) see what the recorder and the policy
    server get from the service."""
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError(f"JPEG encoding of a {rgb.shape[1]}x{rgb.shape[0]} frame failed")
    h, w = rgb.shape[:2]
    return CameraFrame(t_ns=int(t_ns), rig=rig, camera=camera, encoding="jpeg", width=w, height=h,
                       data=jpg.tobytes())


def _tuples(args: dict[str, Any]) -> dict[str, Any]:
    # TOML has no tuples; scene builders take tuples (pairs=("arm",)).
    return {k: tuple(v) if isinstance(v, list) else v for k, v in args.items()}


class SimCamera:
    """Subscribes to biact/<rig>/sim/world, renders spec.cameras at spec.fps, publishes CameraFrames."""

    def __init__(
        self, session: Any, rig: str, spec: SimCameraSpec, builder: ModelBuilder | None = None
    ) -> None:
        self.rig, self.spec = rig, spec
        self.session = session
        self._builder = builder or scene_builder(spec)
        self.counters = {
            "worlds": 0,
            "rendered": 0,
            "frames": 0,
            "model_mismatch": 0,
            "superseded": 0,
            "render_errors": 0,
        }
        self.state = "starting"
        self.model_hash = ""
        self.last_error = ""
        self._latest: WorldState | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-camera", daemon=True)
        self._pubs = {c: TypedPublisher(session, keys.camera(rig, c)) for c in spec.cameras}
        self._sub: TypedSubscriber | None = None
        self._ev_sub: TypedSubscriber | None = None
        self._known: set[str] = set()  # hashes of every model built so far
        self._want_object: str | None = None

    def start(self, timeout: float = 60.0) -> None:
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError("sim camera did not build its model in time")
        if self.state == "failed":
            raise RuntimeError(f"sim camera failed to start: {self.last_error}")
        self._sub = TypedSubscriber(self.session, keys.world(self.rig), WorldState, on_message=self._on_world)
        self._ev_sub = TypedSubscriber(
            self.session, keys.episode(self.rig), EpisodeEvent, on_message=self._on_event
        )

    def _on_event(self, ev: EpisodeEvent, key: str) -> None:
        obj = ev.meta.get("object") if ev.event == "start" else None
        if isinstance(obj, str) and obj:
            self._want_object = obj
            self._wake.set()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        for sub in (self._sub, self._ev_sub):
            if sub is not None:
                sub.undeclare()
        self._thread.join(5.0)

    def _on_world(self, msg: WorldState, key: str) -> None:
        self.counters["worlds"] += 1
        if msg.model not in self._known:
            self.counters["model_mismatch"] += 1
            if self.counters["model_mismatch"] in (1, 100) or self.counters["model_mismatch"] % 10000 == 0:
                log.error(
                    "world state for model %.12s refused: this camera renders model %.12s (%d refused)",
                    msg.model,
                    self.model_hash,
                    self.counters["model_mismatch"],
                )
            return
        with self._lock:
            if self._latest is not None:
                self.counters["superseded"] += 1
            self._latest = msg
        self._wake.set()

    def _run(self) -> None:
        from sim.render import SceneRenderer

        renderers: dict[str, SceneRenderer] = {}

        def build(obj: str | None) -> None:
            model, model_hash = self._builder(obj)
            if model_hash in renderers:
                return
            r = SceneRenderer(model, self.spec.width, self.spec.height)
            missing = [c for c in self.spec.cameras if c not in r.cameras]
            if missing:
                r.close()
                raise ValueError(f"camera(s) {missing} not in the model (it has {r.cameras})")
            renderers[model_hash] = r
            self._known.add(model_hash)
            self.model_hash = model_hash

        try:
            build(None)
        except Exception as exc:  # noqa: BLE001 - reported through state and start()
            self.state, self.last_error = "failed", f"{type(exc).__name__}: {exc}"
            self._ready.set()
            return
        self.state = "running"
        self._ready.set()
        period = 1.0 / self.spec.fps
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                self._wake.wait(0.5)
                self._wake.clear()
                obj, self._want_object = self._want_object, None
                if obj is not None:
                    try:
                        build(obj)
                        log.info(
                            "sim camera: built the scene with object %s (model %.12s)", obj, self.model_hash
                        )
                    except Exception as exc:  # noqa: BLE001 - unknown object: keep rendering what we can
                        self.last_error = f"object {obj!r}: {type(exc).__name__}: {exc}"
                        log.warning("sim camera: %s", self.last_error)
                with self._lock:
                    world, self._latest = self._latest, None
                if world is None:
                    continue
                try:
                    renderer = renderers[world.model]
                    renderer.set_state(world.qpos)
                    for cam, pub in self._pubs.items():
                        pub.put(encode_frame(renderer.render(cam), self.rig, cam, world.t_ns,
                                             self.spec.jpeg_quality))
                        self.counters["frames"] += 1
                    self.counters["rendered"] += 1
                except Exception as exc:  # noqa: BLE001 - a bad world state (wrong nq) is counted, not fatal
                    self.counters["render_errors"] += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    next_t = time.monotonic()
        finally:
            for r in renderers.values():
                r.close()
            self.state = "stopped"
