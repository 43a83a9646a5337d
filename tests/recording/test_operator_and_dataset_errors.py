"""Operator state machine and pedal decoding; the dataset's clear errors; Foxglove encodings; recorder edge
cases (discard, invalid messages, events outside an episode)."""

from __future__ import annotations

import json
import os
import pty
import select
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common import keys
from common.messages import CameraFrame, Command, EpisodeEvent, encode
from common.transport import TypedSubscriber, open_session
from policy_server.dataset import DatasetError, load_episodes, normalization_stats, split_by_episode
from services.operator.episodes import EpisodeControl
from services.operator.pedal import EVENT, Pedal, key_downs
from services.recorder import foxglove
from services.recorder.config import RecorderConfig
from services.recorder.inspect import inspect_file
from services.recorder.recorder import Recorder, read_index

RIG = "r1"


def test_operator_keys_drive_episode_events_and_modes():
    ctl = EpisodeControl(rig=RIG, task="pick_place", meta={"object": "softball"})
    (start,) = ctl.handle("start_stop", 1)
    assert isinstance(start, EpisodeEvent) and start.event == "start" and start.episode == "ep0001"
    assert start.meta == {"object": "softball"} and start.task == "pick_place"
    assert ctl.handle("mark", 2)[0].meta == {"mark": 1}
    (stop,) = ctl.handle("start_stop", 3)
    assert stop.event == "stop" and stop.meta["marks"] == 1 and ctl.current is None
    assert ctl.handle("mark", 4) == [] and ctl.handle("discard", 5) == []  # nothing to mark or discard
    assert ctl.handle("start_stop", 6)[0].episode == "ep0002"
    assert ctl.handle("discard", 7)[0].event == "discard" and ctl.current is None
    (cmd,) = ctl.handle("estop", 8)
    assert isinstance(cmd, Command) and cmd.mode == "estop" and cmd.arms == []
    for m in (start, stop, cmd):
        encode(m)  # every message the operator makes is valid on the wire


def test_pedal_reads_key_downs_from_an_event_device(tmp_path):
    def ev(etype: int, code: int, value: int) -> bytes:
        return EVENT.pack(0, 0, etype, code, value)

    stream = ev(4, 4, 30) + ev(1, 30, 1) + ev(0, 0, 0) + ev(1, 30, 2) + ev(1, 30, 0) + ev(1, 48, 1)
    assert list(key_downs(stream)) == [30, 48]  # scan codes, autorepeat and key-up ignored
    # A FIFO stands in for /dev/input/eventN: same read() semantics, partial events across reads.
    fifo = tmp_path / "event0"
    os.mkfifo(fifo)
    pedal = Pedal(str(fifo))
    w = os.open(fifo, os.O_WRONLY)
    try:
        os.write(w, stream[:30])
        first = pedal.actions()
        os.write(w, stream[30:])
        assert first + pedal.actions() == ["start_stop", "mark"]
    finally:
        os.close(w)
        pedal.close()
    assert struct.calcsize("llHHi") == EVENT.size


def test_foxglove_compressed_image_round_trip():
    data = bytes(range(256)) * 300
    buf = foxglove.compressed_image(1_700_000_001_250_000_000, "overhead", data, "jpeg")
    img = foxglove.parse_compressed_image(buf)
    assert img == {
        "timestamp_ns": 1_700_000_001_250_000_000,
        "frame_id": "overhead",
        "data": data,
        "format": "jpeg",
    }
    assert len(buf) - len(data) < 40  # no base64: the image bytes plus a little framing
    name, enc, desc = foxglove.COMPRESSED_IMAGE_SCHEMA
    assert (
        name == "foxglove.CompressedImage"
        and enc == "protobuf"
        and b"google/protobuf/timestamp.proto" in desc
    )


def _recorder(tmp_path) -> Recorder:
    rec = Recorder(RecorderConfig(rig=RIG), tmp_path)
    rec.start()
    return rec


def _ev(kind: str, name: str, seq: int) -> bytes:
    return encode(EpisodeEvent(seq=seq, t_ns=time.time_ns(), rig=RIG, event=kind, episode=name, task="t"))


def test_recorder_discard_invalid_and_stray_events(tmp_path, block_factory):
    rec = _recorder(tmp_path)
    ek, sk = keys.episode(RIG), keys.state(RIG, "left")
    rec.offer(ek, _ev("stop", "nothing", 0))  # no episode: ignored, counted
    rec.offer(sk, encode(block_factory(RIG, "left", 0, 0)))  # outside an episode: not recorded
    rec.offer(ek, _ev("start", "gone", 1))
    rec.offer(sk, encode(block_factory(RIG, "left", 0, 10)))
    rec.offer(ek, _ev("discard", "gone", 2))
    rec.offer(ek, _ev("start", "../kept", 3))  # a path in the name cannot escape the output directory
    rec.offer(sk, b"\x93garbage")
    for i in range(3):
        rec.offer(sk, encode(block_factory(RIG, "left", 0, 100 + 10 * i)))
    rec.offer(ek, _ev("stop", "", 4))
    rec.close()
    _, counters, _, _ = rec.snapshot()
    assert counters["events_ignored"] == 1 and counters["idle"] == 1 and counters["invalid"] == 1
    assert counters["episodes_discarded"] == 1 and counters["episodes_ok"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index.jsonl", "kept.mcap"]
    assert [e["episode"] for e in read_index(tmp_path)] == ["kept"]
    rep = inspect_file(tmp_path / "kept.mcap")
    assert rep.clean and rep.channels[sk].ticks == 30


def _record(tmp_path, name: str, block_ticks: list[int], frame_seqs: list[int], block_factory, jpeg):
    rec = Recorder(RecorderConfig(rig=RIG), tmp_path)
    rec.start()
    rec.offer(keys.episode(RIG), _ev("start", name, 0))
    for t in block_ticks:
        rec.offer(keys.state(RIG, "left"), encode(block_factory(RIG, "left", 0, t)))
    for s in frame_seqs:
        rec.offer(
            keys.camera(RIG, "overhead"),
            encode(
                CameraFrame(
                    seq=s,
                    t_ns=1_700_000_000_000_000_000 + s * 10_000_000,
                    rig=RIG,
                    camera="overhead",
                    encoding="jpeg",
                    width=320,
                    height=180,
                    data=jpeg,
                )
            ),
        )
    rec.offer(keys.episode(RIG), _ev("stop", name, 1))
    rec.close()
    return tmp_path / f"{name}.mcap"


def test_dataset_errors_name_the_problem(tmp_path, block_factory, jpeg):
    gap = _record(tmp_path, "gap", [0, 10, 30], [0, 1], block_factory, jpeg)
    with pytest.raises(DatasetError, match=r"gap in arm left's state: ticks 20..29"):
        load_episodes([gap])
    assert not inspect_file(gap).clean
    lost = _record(tmp_path, "lost", [0, 10, 20], [0, 1, 3], block_factory, jpeg)
    with pytest.raises(DatasetError, match=r"camera overhead frames 2..2 are missing"):
        load_episodes([lost])
    good = _record(tmp_path, "good", list(range(0, 300, 10)), [0, 1, 2], block_factory, jpeg)
    with pytest.raises(DatasetError, match=r"camera\(s\) side not in the file \(it has overhead\)"):
        load_episodes([good], cameras=["side"])
    nostate = _record(tmp_path, "nostate", [], [0], block_factory, jpeg)
    with pytest.raises(DatasetError, match="no JointStateBlock channel"):
        load_episodes([nostate])
    eps = load_episodes([good], image_size=(18, 32), dabi=False)
    assert len(eps) == 1 and eps[0].phase == 0 and np.all(np.diff(eps[0].t_ns) == 10_000_000)
    stats = normalization_stats(eps)
    assert stats["follower_std"].shape == (3, 5) and (stats["follower_std"] >= 1e-2).all()


def test_split_keeps_every_phase_of_a_file_together(tmp_path, block_factory, jpeg):
    files = [_record(tmp_path, f"e{i}", list(range(0, 200, 10)), [0], block_factory, jpeg) for i in range(5)]
    eps = load_episodes(files, image_size=(18, 32))
    assert len(eps) == 50
    train, val = split_by_episode(eps, 0.4, seed=3)
    assert len(val) == 20 and len(train) == 30
    assert not ({e.source for e in train} & {e.source for e in val})
    assert split_by_episode(eps, 0.4, seed=3)[1][0].source == val[0].source  # deterministic
    assert json.loads((tmp_path / "index.jsonl").read_text().splitlines()[-1])["episode"] == "e4"


def test_plot_writes_a_png_of_leader_and_follower(tmp_path, block_factory, jpeg):
    from services.recorder.plot import load_traces, plot_file

    path = _record(tmp_path, "p", list(range(0, 500, 10)), [0], block_factory, jpeg)
    traces, arms, _ = load_traces(path)
    assert arms == ["left"] and traces["left"]["leader.pos"].shape == (500, 5)
    out = plot_file(path, tmp_path / "p.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_interactive_operator_on_a_real_terminal(zenoh_cfg_factory, wait_for):
    """`biact operator` in a pseudo-terminal: space starts, m marks, space stops, t sends teleop, q quits."""
    session = open_session(zenoh_cfg_factory(listen=True))
    try:
        events = TypedSubscriber(session, keys.episode(RIG), EpisodeEvent)
        cmds = TypedSubscriber(session, keys.cmd(RIG), Command)
        master, slave = pty.openpty()
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "biact",
                "operator",
                "--rig",
                RIG,
                "--task",
                "pick_place",
                "--connect",
                zenoh_cfg_factory.endpoint,
            ],
            stdin=slave,
            stdout=slave,
            stderr=subprocess.PIPE,
            cwd=Path(__file__).resolve().parents[2],
        )
        os.close(slave)
        screen = b""

        def read_screen() -> bytes:
            nonlocal screen
            while select.select([master], [], [], 0.05)[0]:
                try:
                    screen += os.read(master, 4096)
                except OSError:
                    break
            return screen

        assert wait_for(lambda: b"idle (not recording)" in read_screen(), timeout=30), screen
        assert wait_for(lambda: session.info.peers_zid() and list(session.info.peers_zid()), timeout=10)
        time.sleep(0.3)  # the operator's declarations reach this session
        for key in (b" ", b"m", b" ", b"t", b"q"):
            os.write(master, key)
            time.sleep(0.15)
        assert proc.wait(20) == 0, proc.stderr.read()
        assert wait_for(lambda: events.counters["received"] >= 3 and cmds.counters["received"] >= 1)
        got = [m for m, _ in events.drain()]
        assert [m.event for m in got] == ["start", "mark", "stop"]
        assert got[0].episode == "ep0001" and got[0].task == "pick_place"
        assert [m.mode for m, _ in cmds.drain()] == ["teleop"]
        assert b"RECORDING ep0001" in read_screen()
        os.close(master)
    finally:
        session.close()


DEPLOYMENT = """
[deployment]
name = "t"
[hosts.local]
address = "127.0.0.1"
roles = ["camera", "recorder"]
[zenoh.routers]
local = "tcp/127.0.0.1:7999"
[rigs.omx]
host = "local"
robot = "omx"
task = "pick_place"
[rigs.omx.arms.main]
leader_ids = [11]
[rigs.bi]
host = "local"
robot = "omx"
[rigs.bi.arms.left]
[rigs.bi.arms.right]
[cameras.overhead]
rig = "omx"
device = "sim"
width = 320
height = 180
fps = 50
[cameras.wrist]
rig = "bi"
device = "/dev/video3"
fps = 90
[recorder]
host = "local"
dir = "runs/x"
compression = "zstd"
"""


def test_services_read_the_deployment_file(tmp_path):
    from common.deployment import read_deployment
    from common.errors import ConfigError
    from services.camera.config import config_from_deployment
    from services.recorder.main import _from_deployment

    path = tmp_path / "dep.toml"
    path.write_text(DEPLOYMENT)
    raw = read_deployment(path)
    assert raw is not None and read_deployment(None) is None
    cfgs, net = _from_deployment(raw, str(path), None)
    assert [(c.rig, c.out, c.compression) for c in cfgs] == [
        ("omx", "runs/x/omx", "zstd"),
        ("bi", "runs/x/bi", "zstd"),
    ]
    assert net.connect == ["tcp/127.0.0.1:7999"] and net.mode == "peer"
    # every episode carries the rig's setup: the deployment file and the robot config with its gains
    assert [Path(p).name for p in cfgs[0].robot_configs] == ["dep.toml", "omx.toml"]
    assert "kp" in Path(cfgs[0].robot_configs[1]).read_text()
    sim = config_from_deployment(raw, str(path), "overhead")
    assert sim.rig == "omx" and sim.sim is not None and sim.sim.cameras == ["overhead"]
    assert (sim.sim.task, sim.sim.scene_args, sim.sim.width, sim.sim.fps) == (
        "pick_place",
        {"pairs": ["main"]},
        320,
        50,
    )
    real = config_from_deployment(raw, str(path), "wrist")
    assert real.sim is None and real.cameras[0].device == "/dev/video3" and real.cameras[0].fps == 90
    with pytest.raises(ConfigError, match="cameras.side.*no such camera.*overhead, wrist"):
        config_from_deployment(raw, str(path), "side")
    path.write_text(DEPLOYMENT.replace('compression = "zstd"', 'compression = "gzip"'))
    with pytest.raises(ConfigError, match="recorder.compression.*gzip"):
        _from_deployment(read_deployment(path), str(path), None)


def test_marks_right_after_stop_still_go_into_the_episode(tmp_path, block_factory):
    """The sim driver reports the episode's stages in a mark sent just after the stop: it must not be lost,
    while data after the stop stays out."""
    rec = _recorder(tmp_path)
    ek, sk = keys.episode(RIG), keys.state(RIG, "left")
    rec.offer(ek, _ev("start", "e1", 0))
    rec.offer(sk, encode(block_factory(RIG, "left", 0, 0)))
    rec.offer(ek, _ev("stop", "e1", 1))
    rec.offer(sk, encode(block_factory(RIG, "left", 0, 10)))  # after the stop: not recorded
    rec.offer(
        ek,
        encode(
            EpisodeEvent(seq=2, t_ns=1, rig=RIG, event="mark", episode="e1", meta={"final": 1, "success": 1})
        ),
    )
    deadline = time.monotonic() + 10
    while not (tmp_path / "e1.mcap").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    rep = inspect_file(tmp_path / "e1.mcap")
    assert rep.channels[keys.episode(RIG)].count == 3 and rep.channels[sk].count == 1
    rec.offer(ek, _ev("start", "e2", 3))  # the next episode starts normally
    rec.close()
    c = rec.counters  # e1 whole, e2 cut short by the recorder's close
    assert (c["episodes_finished"], c["episodes_ok"], c["episodes_interrupted"], c["idle"]) == (2, 1, 1, 1)


def test_a_sim_episode_starts_where_its_world_was_reset(tmp_path, block_factory, jpeg):
    """The recorder opens the file on the start event, while the driver resets the world on its next tick: a
    few blocks and frames of the previous episode's last pose land first. The driver's {reset: 1, tick} mark
    says where the episode's world begins; the file keeps everything, the data starts there."""
    rec = Recorder(RecorderConfig(rig=RIG, stop_linger_s=0.0), tmp_path)
    rec.start()
    ek, sk, ck = keys.episode(RIG), keys.state(RIG, "left"), keys.camera(RIG, "overhead")
    rec.offer(ek, _ev("start", "reset", 0))
    for t in range(0, 300, 10):
        if t == 50:
            mark = EpisodeEvent(seq=1, t_ns=time.time_ns(), rig=RIG, event="mark", episode="reset", task="t",
                                meta={"reset": 1, "tick": 50})
            rec.offer(ek, encode(mark))
        rec.offer(sk, encode(block_factory(RIG, "left", 0, t)))
    t0 = block_factory(RIG, "left", 0, 0).t_ns
    for s in range(30):  # a frame at each block's first sample, on the blocks' clock
        t_ns = block_factory(RIG, "left", 0, 10 * s).t_ns
        frame = CameraFrame(seq=s, t_ns=t_ns, rig=RIG, camera="overhead", encoding="jpeg",
                            width=320, height=180, data=jpeg)
        rec.offer(ck, encode(frame))
    rec.offer(ek, _ev("stop", "reset", 2))
    rec.close()
    path = tmp_path / "reset.mcap"
    assert inspect_file(path).channels[sk].ticks == 300  # nothing dropped from the file
    (ep,) = load_episodes([path], image_size=(18, 32), dabi=False)
    assert ep.meta["first_tick"] == 50 and ep.t_ns[0] == t0 + 50_000_000
    assert len(ep.images["overhead"]) == 25  # frames 5..29: none rendered before the reset
    first = block_factory(RIG, "left", 0, 50).follower  # the reset world's first sample
    want = np.stack([first.pos[0], first.vel[0], first.tau[0]])
    np.testing.assert_allclose(ep.follower[0], want, rtol=1e-6, atol=1e-6)
