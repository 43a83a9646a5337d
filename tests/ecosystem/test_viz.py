"""`biact viz`: a live Foxglove WebSocket server, read by a real WebSocket client speaking Foxglove's protocol
(advertise -> subscribe -> binary message data).

1. Against a running sim rig: a real `biact arm-driver` (MuJoCo, 1 kHz loop, scripted operator), a real sim
   `biact camera` and `biact viz` as processes; the client receives joint samples, images and the rig view,
   and a direct subscriber sees every state block while the viewer pulls (the bridge never holds the rig up).
2. In-process, against messages this test publishes: the views carry exactly what was sent (joint values at
   the 100 Hz grid, the JPEG bytes, the chunk rows), at the decimated rates, and messages on the wrong key
   are counted, not shown.
3. The layout file in the repository is the generated one, and names only topics viz serves.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import websockets

from common import keys
from common.foxglove_wire import JointSampleEncoder, parse_compressed_image
from common.messages import (
    ActionChunk,
    ArmSignals,
    CameraFrame,
    Command,
    EpisodeEvent,
    JointStateBlock,
)
from common.transport import TransportConfig, TypedPublisher, TypedSubscriber, open_session
from services.recorder.foxglove import JOINT_SIGNALS

REPO = Path(__file__).resolve().parents[2]
OMX_JOINTS = ["j1", "j2", "j3", "j4", "gripper"]


class FoxgloveClient:
    """A Foxglove WebSocket client: subscribes to every advertised channel and keeps what arrives."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.channels: dict[int, dict] = {}  # channel id -> advertisement
        self.messages: dict[str, list[tuple[int, bytes]]] = {}  # topic -> (log time, payload)
        self.server_info: dict | None = None
        self.times: list[int] = []

    async def _run(self, until, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while True:  # the server may still be starting
            try:
                ws = await websockets.connect(self.url, subprotocols=["foxglove.sdk.v1"], max_size=None)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.2)
        sub_topic: dict[int, str] = {}
        async with ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            while time.monotonic() < deadline and not until(self):
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=0.25)
                except TimeoutError:
                    continue
                if isinstance(msg, str):
                    doc = json.loads(msg)
                    if doc["op"] == "serverInfo":
                        self.server_info = doc
                    elif doc["op"] == "advertise":
                        subs = []
                        for ch in doc["channels"]:
                            self.channels[ch["id"]] = ch
                            sid = len(sub_topic) + 1
                            sub_topic[sid] = ch["topic"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif msg[0] == 0x01:  # message data: u32 subscription id, u64 log time, payload
                    sid, t = struct.unpack_from("<IQ", msg, 1)
                    self.messages.setdefault(sub_topic[sid], []).append((t, bytes(msg[13:])))
                elif msg[0] == 0x02:  # server time
                    self.times.append(struct.unpack_from("<Q", msg, 1)[0])

    def run(self, until, timeout: float) -> FoxgloveClient:
        asyncio.run(self._run(until, timeout))
        return self

    def topics(self) -> dict[str, dict]:
        return {c["topic"]: c for c in self.channels.values()}

    def count(self, topic: str) -> int:
        return len(self.messages.get(topic, []))


def _deployment(path: Path) -> Path:
    path.write_text("""
[deployment]
name = "viz_test"
clock = "sim"
[hosts.local]
roles = ["arm", "camera"]
[rigs.omx]
host = "local"
robot = "omx"
backend = "sim"
task = "pick_place"
pace = "realtime"
operator = "scripted"
world_rate_hz = 30
[rigs.omx.arms.main]
[cameras.overhead]
rig = "omx"
host = "local"
device = "sim"
width = 160
height = 90
fps = 10
""")
    return path


def test_viz_serves_a_running_sim_rig(tmp_path, free_port):
    port, ws_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = _deployment(tmp_path / "sim.toml")
    hub = open_session(TransportConfig(mode="router", listen=[endpoint]))  # the host's router
    env = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    procs: list[subprocess.Popen] = []
    logs = []

    def start(name: str, *argv: str) -> None:
        log = open(tmp_path / f"{name}.log", "w")  # noqa: SIM115 - closed at the end
        logs.append(log)
        procs.append(subprocess.Popen([sys.executable, "-m", "biact", *argv], cwd=REPO, env=env, stdout=log,
                                      stderr=subprocess.STDOUT))

    def output() -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(tmp_path.glob("*.log")))

    try:
        start("driver", "arm-driver", "--config", str(cfg), "--rig", "omx", "--connect", endpoint)
        start("camera", "camera", "--config", str(cfg), "--camera", "overhead", "--connect", endpoint)
        start("viz", "viz", "--rig", "omx", "--connect", endpoint, "--port", str(ws_port), "--image-hz", "5")
        direct = TypedSubscriber(hub, keys.state("omx", "main"), JointStateBlock, queue_size=100_000)
        joints_topic, cam_topic, rig_topic = ("foxglove/omx/arm/main/joints", "biact/omx/camera/overhead",
                                              "foxglove/omx/rig")

        def enough(c: FoxgloveClient) -> bool:
            return c.count(joints_topic) >= 200 and c.count(cam_topic) >= 5 and c.count(rig_topic) >= 3

        client = FoxgloveClient(f"ws://127.0.0.1:{ws_port}").run(enough, timeout=120.0)
        assert enough(client), f"got { {t: len(v) for t, v in client.messages.items()} }\n{output()}"
        # A layout for what this rig publishes: its one arm with the robot's joints, its one camera.
        layout = tmp_path / "layout.json"
        res = subprocess.run([sys.executable, "-m", "biact", "viz", "--rig", "omx", "--connect", endpoint,
                              "--write-layout", str(layout)], cwd=REPO, capture_output=True, text=True,
                             timeout=60)
        assert res.returncode == 0, res.stdout + res.stderr
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        for log in logs:
            log.close()
    blocks = [m for m, _ in direct.drain()]
    hub.close()

    assert client.server_info["name"] == "biact omx" and "time" in client.server_info["capabilities"]
    advertised = client.topics()
    assert advertised[joints_topic]["schemaName"] == "biact.JointSample"
    assert advertised[cam_topic]["schemaName"] == "foxglove.CompressedImage"
    want = {"foxglove/omx/episode", "foxglove/omx/cmd", rig_topic, "foxglove/omx/arm/main/chunk"}
    assert want <= set(advertised)
    # Joint samples: the 100 Hz grid of the 1 kHz loop, decodable with the advertised schema's fields.
    enc = JointSampleEncoder(OMX_JOINTS, JOINT_SIGNALS)
    assert advertised[joints_topic]["encoding"] == "protobuf"
    samples = [enc.parse(p) for _, p in client.messages[joints_topic]]
    ticks = np.array([s["tick"] for s in samples])
    assert np.all(ticks % 10 == 0) and np.median(np.diff(ticks)) == 10
    assert all(np.isfinite(list(s["follower"]["tau"].values())).all() for s in samples)
    assert {s["mode"] for s in samples} <= {"teleop", "hold", "idle", "autonomous", "unilateral", "replay"}
    # Images: the sim camera's JPEGs as sent, at the decimated rate (<= 5 Hz of the camera's 10).
    img = parse_compressed_image(client.messages[cam_topic][-1][1])
    assert img["format"] == "jpeg"
    assert cv2.imdecode(np.frombuffer(img["data"], np.uint8), 1).shape == (90, 160, 3)
    t_img = np.array([t for t, _ in client.messages[cam_topic]])
    assert np.median(np.diff(t_img)) >= 0.19e9
    rig_view = json.loads(client.messages[rig_topic][-1][1])
    assert rig_view["modes"]["main"] in {"teleop", "hold", "idle"} and rig_view["rates_hz"]
    assert client.times  # server time follows the rig clock
    from services.viz.layout import build

    assert json.loads(layout.read_text()) == build("omx", {"main": OMX_JOINTS}, ["overhead"])
    # While the viewer pulled, the rig's stream reached a direct subscriber whole: no tick missing.
    first = np.array([b.first_tick for b in blocks])
    gaps = np.flatnonzero(np.diff(first) != 10)
    where = [f"after block {i} of {len(first)} (tick {first[i]} -> {first[i + 1]}, "
             f"t {blocks[i].t_ns / 1e9:.3f} -> {blocks[i + 1].t_ns / 1e9:.3f} s)" for i in gaps[:5]]
    assert len(first) > 100 and not len(gaps), (f"state blocks missing while viz ran: {len(gaps)} gap(s), "
                                                f"{'; '.join(where)}; {direct.counters}\n{output()}")


def _block(rig: str, arm: str, first_tick: int) -> JointStateBlock:
    ticks = np.arange(first_tick, first_tick + 10, dtype=np.float64)[:, None]
    j = np.arange(5)[None, :]
    sides = [ArmSignals(pos=0.001 * ticks + j + s, vel=-ticks - j, tau=0.5 * j + s + 0 * ticks,
                        i_cmd=j + 0 * ticks, i_meas=-j + 0 * ticks) for s in (0.0, 10.0)]
    return JointStateBlock(t_ns=first_tick * 1_000_000, rig=rig, arm=arm, joints=OMX_JOINTS,
                           first_tick=first_tick, n=10, mode="teleop", leader=sides[0], follower=sides[1])


def test_viz_views_carry_what_was_published(zenoh_pair, jpeg_bytes):
    import foxglove

    from services.viz.bridge import VizBridge

    a, b = zenoh_pair
    ctx = foxglove.Context()
    server = foxglove.start_server(host="127.0.0.1", port=0, context=ctx)
    bridge = VizBridge(a, "r1", ctx, joint_hz=50.0, image_hz=10.0)
    pubs = {k: TypedPublisher(b, k) for k in (keys.state("r1", "left"), keys.camera("r1", "top"),
                                             keys.chunk("r1", "left"), keys.cmd("r1"), keys.episode("r1"))}
    wrong = TypedPublisher(b, keys.state("r1", "right"))  # a block claiming arm "left" on right's key
    done = {"sent": False}

    def publish() -> None:
        time.sleep(0.5)
        pubs[keys.episode("r1")].put(EpisodeEvent(t_ns=1, rig="r1", event="start", episode="ep7", task="t"))
        pubs[keys.cmd("r1")].put(Command(t_ns=2, rig="r1", mode="teleop", reason="test"))
        for i in range(100):  # 1 s of 1 kHz at 100 blocks/s, frames at 100 Hz
            pubs[keys.state("r1", "left")].put(_block("r1", "left", 1000 + 10 * i))
            frame = CameraFrame(t_ns=(1000 + 10 * i) * 1_000_000, rig="r1", camera="top", encoding="jpeg",
                                width=64, height=36, data=jpeg_bytes)
            pubs[keys.camera("r1", "top")].put(frame)
            if i == 50:
                ref = np.arange(4 * 3 * 5, dtype=np.float64).reshape(4, 3, 5)
                chunk = ActionChunk(t_ns=5, rig="r1", arm="left", joints=OMX_JOINTS, model="m1",
                                    obs_t_ns=1_500_000_000, t0_ns=1_510_000_000, ref=ref)
                pubs[keys.chunk("r1", "left")].put(chunk)
                wrong.put(_block("r1", "left", 99_990))
            time.sleep(0.01)
        pubs[keys.episode("r1")].put(EpisodeEvent(t_ns=3, rig="r1", event="stop", episode="ep7", task="t"))
        done["sent"] = True

    import threading

    t = threading.Thread(target=publish, daemon=True)
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{server.port}")
        started = {"yes": False}

        def until(c: FoxgloveClient) -> bool:
            if not started["yes"] and "foxglove/r1/rig" in c.topics():
                started["yes"] = True
                t.start()
            joints_seen = c.count("foxglove/r1/arm/left/joints")
            rig_views = c.messages.get("foxglove/r1/rig", [])
            last = json.loads(rig_views[-1][1])["episode"] if rig_views else {}
            ended = not last.get("recording", True) and last.get("name") == "ep7"
            return done["sent"] and c.count("foxglove/r1/episode") >= 2 and joints_seen >= 45 and ended

        client.run(until, timeout=60.0)
    finally:
        t.join(10)
        bridge.close()
        server.stop()
    joints = client.messages["foxglove/r1/arm/left/joints"]
    enc = JointSampleEncoder(OMX_JOINTS, JOINT_SIGNALS)
    docs = [enc.parse(p) for _, p in joints]
    # 50 Hz of the 1 kHz stream: ticks on the grid of 20, every one from the first the client was subscribed
    # for (the channel is advertised with the arm's first block) to the last published.
    ticks = [d["tick"] for d in docs]
    assert ticks[0] <= 1100 and ticks == list(range(ticks[0], 2000, 20))
    d = docs[7]
    tick = d["tick"]
    assert d["leader"]["pos"]["j3"] == pytest.approx(0.001 * tick + 2)
    assert d["follower"]["vel"]["j2"] == -tick - 1
    assert [t for t, _ in joints][:2] == [ticks[0] * 1_000_000, (ticks[0] + 20) * 1_000_000]  # sample time
    frames = client.messages["biact/r1/camera/top"]
    assert parse_compressed_image(frames[0][1])["data"] == jpeg_bytes  # the bytes as sent, no re-encode
    assert 8 <= len(frames) <= 11  # 100 frames in 1 s at image_hz 10
    chunk = json.loads(client.messages["foxglove/r1/arm/left/chunk"][-1][1])
    assert chunk["model"] == "m1" and chunk["obs_age_ms"] == 10.0
    assert chunk["pos"]["j2"] == [1.0, 16.0, 31.0, 46.0]
    assert chunk["tau"]["gripper"] == [14.0, 29.0, 44.0, 59.0]
    log = [json.loads(p)["message"] for _, p in client.messages["foxglove/r1/episode"]]
    assert log[0].startswith("start ep7") and log[-1].startswith("stop ep7")
    assert json.loads(client.messages["foxglove/r1/cmd"][0][1])["message"] == "mode teleop for all arms: test"
    rig = [json.loads(p) for _, p in client.messages["foxglove/r1/rig"]]
    assert any(r["episode"]["recording"] and r["episode"]["name"] == "ep7" for r in rig)
    assert not rig[-1]["episode"]["recording"] and rig[-1]["modes"] == {"left": "teleop"}
    assert 0.9 <= rig[-1]["episode"]["elapsed_s"] <= 2.0  # on the rig's clock: about the 1 s of blocks sent
    assert bridge.stats.counters["invalid"] == 1  # the block on the wrong key
    assert "foxglove/r1/arm/right/joints" not in client.topics()


@pytest.fixture
def jpeg_bytes() -> bytes:
    img = np.zeros((36, 64, 3), np.uint8)
    img[:, :32] = 200
    return cv2.imencode(".jpg", img)[1].tobytes()


def test_the_repository_layout_is_the_generated_one():
    from services.viz.layout import SIM_LAYOUT, sim_layout

    assert json.loads(SIM_LAYOUT.read_text()) == sim_layout(), (
        "services/viz/layouts/omx_sim.json is stale: regenerate it with "
        "`python -c 'from services.viz.layout import *; write(SIM_LAYOUT, **SIM_RIG)'`"
    )
    text = SIM_LAYOUT.read_text()
    for topic in ("biact/omx/camera/overhead", "biact/omx/camera/gripper", "foxglove/omx/arm/main/joints",
                  "foxglove/omx/arm/main/chunk", "foxglove/omx/rig", "foxglove/omx/episode"):
        assert topic in text
    layout = json.loads(text)
    kinds = {pid.split("!")[0] for pid in layout["configById"]}
    assert {"Image", "Plot", "StateTransitions", "Log", "RawMessages"} <= kinds
    plot_paths = [p["value"] for c in layout["configById"].values() for p in c.get("paths", [])]
    assert "foxglove/omx/arm/main/joints.follower.tau.j1" in plot_paths
