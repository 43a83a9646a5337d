"""Camera service: the OpenCV capture path fed by a real MJPG .avi (no camera here), frames over real Zenoh,
and the sim camera rendering published world states, refusing a mismatched model."""

from __future__ import annotations

import time

import cv2
import numpy as np

from common import keys
from common.messages import CameraFrame, EpisodeEvent, WorldState
from common.transport import TypedPublisher, TypedSubscriber
from services.camera.capture import OpenCVCapture
from services.camera.config import SimCameraSpec
from services.camera.sim_camera import SimCamera
from services.camera.worker import CameraWorker

RIG = "r1"


def _write_video(path, fourcc: str, n: int = 12) -> list[np.ndarray]:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 30, (640, 360))
    assert w.isOpened(), f"this OpenCV cannot write {fourcc}"
    imgs = []
    for i in range(n):
        img = np.full((360, 640, 3), (10 + 18 * i) % 256, np.uint8)
        cv2.putText(img, str(i), (200, 250), cv2.FONT_HERSHEY_SIMPLEX, 6, (255, 255, 255), 12)
        w.write(img)
        imgs.append(img)
    w.release()
    return imgs


def test_mjpg_frames_pass_through_without_reencoding(tmp_path):
    path = tmp_path / "cam.avi"
    imgs = _write_video(path, "MJPG")
    cap = OpenCVCapture(str(path), fps=1000.0, pace=False)
    frames = []
    while (f := cap.read()) is not None:
        frames.append(f)
    assert cap.eof and len(frames) == len(imgs)
    assert all(f.passthrough and f.data[:2] == b"\xff\xd8" for f in frames)
    assert (frames[0].width, frames[0].height) == (640, 360)
    ts = [f.t_ns for f in frames]
    assert ts == sorted(ts)
    # The bytes are the file's JPEGs: they decode to the written images (JPEG loss only).
    dec = cv2.imdecode(np.frombuffer(frames[5].data, np.uint8), cv2.IMREAD_COLOR)
    assert np.abs(dec.astype(int) - imgs[5].astype(int)).mean() < 8


def test_decoded_sources_are_jpeg_encoded(tmp_path):
    path = tmp_path / "cam.avi"
    _write_video(path, "XVID", n=5)
    cap = OpenCVCapture(str(path), fps=1000.0, pace=False)
    frames = [f for f in iter(cap.read, None)]
    assert len(frames) == 5 and not any(f.passthrough for f in frames)
    assert cv2.imdecode(np.frombuffer(frames[0].data, np.uint8), cv2.IMREAD_COLOR).shape == (360, 640, 3)


def test_camera_worker_publishes_every_frame_with_sequence_numbers(tmp_path, zenoh_pair, wait_for):
    a, b = zenoh_pair
    path = tmp_path / "cam.avi"
    _write_video(path, "MJPG", n=20)
    sub = TypedSubscriber(b, keys.camera(RIG, "overhead"), CameraFrame)
    pub = TypedPublisher(a, keys.camera(RIG, "overhead"))
    assert wait_for(lambda: pub.matching)
    worker = CameraWorker(RIG, "overhead", OpenCVCapture(str(path), fps=100.0), pub)
    worker.start()
    assert wait_for(lambda: worker.state == "end of file", timeout=10)
    assert wait_for(lambda: sub.counters["received"] >= 20, timeout=5)
    got = [m for m, _ in sub.drain()]
    worker.stop()
    assert [m.seq for m in got] == list(range(20)) and worker.counters["frames"] == 20
    assert worker.counters["reencoded"] == 0 and all(m.encoding == "jpeg" and m.width == 640 for m in got)


def _task_world(object_name: str):
    from sim.robots import omx
    from sim.tasks import make_task
    from sim.world import SimWorld

    scene = omx.build_scene()
    make_task("pick_place", object_name=object_name).build(scene)
    return SimWorld(scene)


def test_sim_camera_renders_world_states_and_refuses_other_models(zenoh_pair, wait_for):
    a, b = zenoh_pair
    world = _task_world("foam_ball")  # what the sim arm driver would own
    spec = SimCameraSpec(task="pick_place", cameras=["overhead", "gripper"], width=160, height=90, fps=50.0)
    cam = SimCamera(b, RIG, spec)  # builds its own model from the same scene description
    cam.start()
    try:
        assert cam.model_hash == world.model_hash
        sub = TypedSubscriber(a, keys.any_of("camera", RIG), CameraFrame)
        pub = TypedPublisher(a, keys.world(RIG))
        assert wait_for(lambda: pub.matching)
        pub.put(
            WorldState(t_ns=123_000_000, rig=RIG, model="not-this-model", tick=123, qpos=world.qpos.copy())
        )
        assert wait_for(lambda: cam.counters["model_mismatch"] == 1)
        qpos = world.qpos.copy()
        sent: set[int] = set()

        # Latest-value semantics: a world state may be superseded by the next one, never queued.
        def publish_until_rendered() -> bool:
            t = 20_000_000 * len(sent)
            pub.put(WorldState(t_ns=t, rig=RIG, model=world.model_hash, tick=len(sent), qpos=qpos))
            sent.add(t)
            time.sleep(0.05)
            return sub.counters["received"] >= 4

        assert wait_for(publish_until_rendered, timeout=10), cam.counters
        frames = [m for m, _ in sub.drain()]
        assert {m.camera for m in frames} == {"overhead", "gripper"}
        img = cv2.imdecode(np.frombuffer(frames[0].data, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (90, 160, 3) and img.std() > 5  # a picture of something, not a blank buffer
        assert {m.t_ns for m in frames} <= sent
        assert cam.counters["render_errors"] == 0

        # A new episode with another object: the driver rebuilds its world (new hash) and so does the camera.
        other = _task_world("softball")
        assert other.model_hash != world.model_hash
        ev = TypedPublisher(a, keys.episode(RIG))
        assert wait_for(lambda: ev.matching)
        ev.put(EpisodeEvent(t_ns=0, rig=RIG, event="start", episode="e2", meta={"object": "softball"}))
        assert wait_for(lambda: other.model_hash in cam._known, timeout=20), cam.last_error
        pub.put(WorldState(t_ns=99_000_000, rig=RIG, model=other.model_hash, tick=99, qpos=other.qpos.copy()))
        assert wait_for(lambda: any(m.t_ns == 99_000_000 for m, _ in sub.drain()), timeout=10), cam.counters
    finally:
        cam.stop()


def test_an_image_sized_offscreen_buffer_renders_the_same_pixels():
    """make_fast sizes the offscreen buffer to the image (cheaper on a software rasterizer); the pixels are
    those of a renderer with the model's larger buffer, for every camera, and a second renderer of another
    size on the same model keeps its own buffer."""
    from sim.render import SceneRenderer

    world = _task_world("foam_ball")
    model = world.model
    q = world.qpos.copy()
    q[:5] += np.array([0.3, -0.2, 0.25, 0.1, 0.5])
    big = SceneRenderer(model, width=224, height=128, exact_buffer=False)
    assert (model.vis.global_.offwidth, model.vis.global_.offheight) == (640, 360)
    small = SceneRenderer(model, width=224, height=128)
    assert (model.vis.global_.offwidth, model.vis.global_.offheight) == (224, 128)
    video = SceneRenderer(model, width=320, height=180)  # made after the small one, sized for itself
    try:
        for r in (big, small, video):
            r.set_state(q)
        for cam in small.cameras:
            a, b = big.render(cam), small.render(cam)
            assert a.std() > 1.0 and np.array_equal(a, b), cam
        assert video.render(small.cameras[0]).shape == (180, 320, 3)
    finally:
        for r in (big, small, video):
            r.close()
