"""A recorded episode over real Zenoh, end to end: publishers in this process, the recorder as a real
subprocess, the operator's scripted --send, `biact inspect`, and the dataset with DABI."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from common import keys
from common.foxglove_wire import JointSampleEncoder
from common.messages import EpisodeEvent
from common.transport import TransportConfig, TypedPublisher, alive_now, open_session, query_status
from policy_server.dataset import load_episodes, split_by_episode
from services.recorder.foxglove import JOINT_SIGNALS, parse_compressed_image
from services.recorder.inspect import inspect_file

REPO = Path(__file__).resolve().parents[2]
RIG = "r1"
T0 = 1_700_000_000_000_000_000


def _status(session, wait_for, pred):
    def check():
        st = query_status(session, keys.status(RIG, "recorder"), timeout=1.0)
        return st[0] if st and pred(st[0]) else None

    return wait_for(check, timeout=15.0)


def test_recorded_episode_is_complete_and_trains(
    tmp_path, free_port, wait_for, recorder_proc, state_publisher, frame_publisher, jpeg, signals
):
    port = free_port()
    out = tmp_path / "episodes"
    proc = recorder_proc(port, out)
    session = open_session(TransportConfig.loopback(port, listen=False))
    try:
        assert wait_for(lambda: alive_now(session, keys.alive(RIG, "recorder"), 0.5), timeout=20.0), Path(
            proc.log_path
        ).read_text()
        # Start through the operator CLI, as a script would.
        sent = subprocess.run(
            [
                sys.executable,
                "-m",
                "biact",
                "operator",
                "--rig",
                RIG,
                "--send",
                "start",
                "--task",
                "pick_place",
                "--episode",
                "ep0001",
                "--meta",
                "object=softball",
                "--connect",
                f"tcp/127.0.0.1:{port}",
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert sent.returncode == 0, sent.stderr
        assert _status(session, wait_for, lambda s: s.state.startswith("recording")), "episode did not start"

        state = state_publisher(session, RIG, ("left", "right"))
        def t_of_tick() -> int:  # frames are stamped on the state's clock, as in a real deployment
            return T0 + state.tick * 1_000_000

        cams = [frame_publisher(session, RIG, c, jpeg, 30.0, t_of_tick) for c in ("overhead", "gripper")]
        for p in (state, *cams):
            assert wait_for(
                lambda p=p: all(x.matching for x in getattr(p, "pubs", [getattr(p, "pub", None)]))
            )
        state.start()
        for c in cams:
            c.start()
        time.sleep(2.0)
        for c in cams:
            c.stop()
        state.stop()
        n_blocks, n_frames = state.blocks, [c.frames for c in cams]
        expected = 2 * n_blocks + sum(n_frames) + 1
        assert _status(session, wait_for, lambda s: s.counters["written"] >= expected), (
            "not everything arrived"
        )

        stop = TypedPublisher(session, keys.episode(RIG))
        stop.put(
            EpisodeEvent(t_ns=time.time_ns(), rig=RIG, event="stop", episode="ep0001", task="pick_place")
        )
        assert wait_for(lambda: (out / "ep0001.mcap").exists(), timeout=15.0), Path(proc.log_path).read_text()
        st = _status(session, wait_for, lambda s: s.counters["episodes_ok"] == 1)
        assert st.counters["dropped_queue_full"] == 0 and st.counters["invalid"] == 0
    finally:
        session.close()

    path = out / "ep0001.mcap"
    assert not (out / "ep0001.mcap.tmp").exists()
    index = [json.loads(x) for x in (out / "index.jsonl").read_text().splitlines()]
    assert [e["episode"] for e in index] == ["ep0001"] and index[0]["status"] == "ok"

    # Every published tick and frame is in the file, with no gap.
    rep = inspect_file(path)
    assert rep.complete and rep.clean, rep.problems
    for arm in ("left", "right"):
        ch = rep.channels[keys.state(RIG, arm)]
        assert ch.count == n_blocks and ch.ticks == 10 * n_blocks and ch.gaps == 0
    for cam, n in zip(("overhead", "gripper"), n_frames, strict=True):
        # Each frame stored once, in the form Foxglove reads: no second image channel.
        ch = rep.channels[keys.camera(RIG, cam)]
        assert ch.count == n and ch.encoding == "protobuf" and ch.schema == "biact.CameraFrame"
        assert f"foxglove/{RIG}/camera/{cam}" not in rep.channels
    assert rep.metadata["episode"]["task"] == "pick_place" and rep.metadata["episode"]["object"] == "softball"

    # The CLI agrees, and the seeking reader (Foxglove's way in) reads the finished file.
    cli = subprocess.run(
        [sys.executable, "-m", "biact", "inspect", str(path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert cli.returncode == 0 and "clean" in cli.stdout, cli.stdout + cli.stderr
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary.statistics.message_count == rep_total(rep)
        schema, channel, msg = next(reader.iter_messages(topics=[keys.camera(RIG, "overhead")]))
        assert schema.name == "foxglove.CompressedImage" and schema.encoding == "protobuf"
        img = parse_compressed_image(msg.data)
        assert img["data"] == jpeg and img["format"] == "jpeg" and img["timestamp_ns"] == msg.publish_time
        schema, channel, msg = next(reader.iter_messages(topics=[f"foxglove/{RIG}/arm/left/joints"]))
        assert schema.name == "biact.JointSample" and schema.encoding == "protobuf"
        # The recorder's view carries θ, θ̇, τ (its default foxglove_joint_signals); the record has all five.
        doc = JointSampleEncoder(["j1", "j2", "j3", "j4", "gripper"], JOINT_SIGNALS[:3]).parse(msg.data)
        assert set(doc["follower"]) == {"pos", "vel", "tau"}
        assert set(doc["follower"]["pos"]) == {"j1", "j2", "j3", "j4", "gripper"}
        tick = doc["tick"]
        assert tick % 10 == 0 and doc["mode"] == "teleop"
        np.testing.assert_allclose(
            [doc["follower"]["tau"][j] for j in ("j1", "j2", "j3", "j4", "gripper")],
            signals(np.array([tick]), 0, 0)[0, 2],
        )

    # Dataset: 10 DABI phases, values equal the 1 kHz signals at the decimated ticks, images matched by time.
    cache = tmp_path / "cache"
    t = time.perf_counter()
    eps = load_episodes([path], image_size=(36, 64), cache_dir=cache)
    first_load = time.perf_counter() - t
    assert len(eps) == 10 and sorted(e.phase for e in eps) == list(range(10))
    # Samples start at the first tick every camera has a frame for; all later ticks are kept.
    first_tick = 5_003
    ticks_all = np.arange(first_tick, first_tick + 10 * n_blocks)
    first_seen = max((c.first_t_ns - T0) // 1_000_000 for c in cams)
    assert sum(len(e) for e in eps) == int(np.sum(ticks_all >= first_seen))
    assert eps[0].joints[:2] == ["left/j1", "left/j2"] and eps[0].follower.shape[1:] == (3, 10)
    for e in eps:
        ticks = (e.t_ns - T0) // 1_000_000
        assert np.all(ticks % 10 == e.phase)
        assert np.all(np.diff(ticks) == 10)
        for i in range(2):
            sl = slice(5 * i, 5 * i + 5)
            np.testing.assert_allclose(e.follower[:, :, sl], signals(ticks, i, 0), rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(e.leader[:, :, sl], signals(ticks, i, 1), rtol=1e-5, atol=1e-5)
        for cam in ("overhead", "gripper"):
            assert e.images[cam].shape[1:] == (36, 64, 3) and e.images[cam] is eps[0].images[cam]
            assert np.all(np.diff(e.frame_index[cam]) >= 0) and e.frame_index[cam].max() < len(e.images[cam])
    t = time.perf_counter()
    again = load_episodes([path], image_size=(36, 64), cache_dir=cache)
    assert time.perf_counter() - t < first_load
    np.testing.assert_array_equal(again[3].follower, eps[3].follower)
    train, val = split_by_episode(eps, 0.5, seed=0)
    assert len(train) + len(val) == 10 and len({str(e.source) for e in train}) == 1


def rep_total(rep) -> int:
    return sum(c.count for c in rep.channels.values())
