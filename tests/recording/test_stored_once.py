"""Each camera frame stored once, in a schema Foxglove and our readers both read; joint views as protobuf.

The hand-built descriptors are checked with the real protobuf runtime (what Foxglove's decoders follow), and
every layout a recording can have is read back by the same readers: frames stored once, the older layout
(msgpack + a Foxglove copy), msgpack only, and a camera whose frame size changes mid-episode."""

from __future__ import annotations

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from common import keys
from common.foxglove_wire import COMPRESSED_IMAGE_SCHEMA, JointSampleEncoder, field_names
from common.messages import CameraFrame, EpisodeEvent, encode
from policy_server.dataset import load_episodes
from services.recorder.config import RecorderConfig
from services.recorder.foxglove import JOINT_SIGNALS, JointViews
from services.recorder.inspect import inspect_file
from services.recorder.recorder import Recorder

RIG = "r1"
T0 = 1_700_000_000_000_000_000


def _message_class(schema: tuple[str, str, bytes]):
    name, encoding, data = schema
    assert encoding == "protobuf"
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


@pytest.mark.parametrize(
    ("n_joints", "signals"),
    [(5, JOINT_SIGNALS), (7, JOINT_SIGNALS), (20, JOINT_SIGNALS), (7, ("pos", "tau", "i_meas"))],
)
def test_joint_sample_decodes_with_the_protobuf_runtime(n_joints, signals):
    joints = [f"j{i}" for i in range(n_joints - 2)] + ["wrist-roll", "9th"]
    enc = JointSampleEncoder(joints, signals)
    assert enc.fields[-2:] == ["wrist_roll", "_9th"]
    cls = _message_class(enc.schema)
    # A signal keeps its field number whichever others travel with it (one layout reads every view).
    side = cls.DESCRIPTOR.fields_by_name["leader"].message_type
    assert {f.name: f.number for f in side.fields} == {s: JOINT_SIGNALS.index(s) + 1 for s in signals}
    rng = np.random.default_rng(n_joints)
    values = rng.normal(size=(3, 2, len(signals), n_joints))
    t_ns = [T0 + 123_456_789, T0 + 1_000_000_000, T0]
    msgs = enc.encode(t_ns, [7, 8, 2**40], "teleop", values)
    for k, buf in enumerate(msgs):
        m = cls.FromString(buf)
        assert m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos == t_ns[k]
        assert m.tick == [7, 8, 2**40][k] and m.mode == "teleop"
        for side_i, side in enumerate(("leader", "follower")):
            for s_i, sig in enumerate(signals):
                got = [getattr(getattr(getattr(m, side), sig), f) for f in enc.fields]
                assert got == values[k, side_i, s_i].tolist()
        assert enc.parse(buf)["follower"]["tau"][enc.fields[1]] == values[k, 1, signals.index("tau"), 1]


def test_compressed_image_decodes_with_the_protobuf_runtime(jpeg):
    cls = _message_class(COMPRESSED_IMAGE_SCHEMA)
    frame = CameraFrame(t_ns=T0 + 5, rig=RIG, camera="overhead", encoding="jpeg", width=320, height=180,
                        data=jpeg)
    from common.recorded import frame_record

    m = cls.FromString(frame_record(frame))
    assert m.data == jpeg and m.format == "jpeg" and m.frame_id == "overhead"
    assert m.timestamp.seconds == T0 // 10**9 and m.timestamp.nanos == 5


def test_field_names_are_unique_identifiers():
    assert field_names(["a", "a", "a-b", "1x", ""]) == ["a", "a_2", "a_b", "_1x", "_"]


def test_joint_views_sample_the_rigs_100hz_grid(block_factory):
    views = JointViews(100.0)
    got = views.samples(block_factory(RIG, "left", 0, 5_003))  # ticks 5003..5012: only 5010 is on the grid
    assert [tick for _, tick, _ in got] == [5_010]
    assert got[0][0] == T0 + 5_010 * 1_000_000
    every = JointViews(1000.0).samples(block_factory(RIG, "left", 0, 5_003))
    assert [tick for _, tick, _ in every] == list(range(5_003, 5_013))
    block = block_factory(RIG, "left", 0, 5_003)
    doc = views.encoder(block.joints).parse(every[4][2])
    assert doc["leader"]["i_meas"]["j4"] == block.leader.i_meas[4, 3]


def _record(tmp_path, storage: str, frames: list[CameraFrame], block_factory) -> tuple:
    out = tmp_path / storage
    rec = Recorder(RecorderConfig(rig=RIG, camera_storage=storage, stop_linger_s=0.0), out)
    rec.start()
    ek = keys.episode(RIG)
    rec.offer(ek, encode(EpisodeEvent(t_ns=T0, rig=RIG, event="start", episode="ep", task="t")))
    for i in range(40):
        rec.offer(keys.state(RIG, "left"), encode(block_factory(RIG, "left", 0, 5_000 + 10 * i)))
        if i < len(frames):
            rec.offer(keys.camera(RIG, frames[i].camera), encode(frames[i]))
    rec.offer(ek, encode(EpisodeEvent(seq=1, t_ns=T0 + 10**9, rig=RIG, event="stop", episode="ep", task="t")))
    rec.close()
    assert rec.faults == [] and rec.counters["invalid"] == 0
    return out / "ep.mcap", rec


def _frames(jpeg: bytes, png: bytes) -> list[CameraFrame]:
    out = []
    for i in range(12):
        size = (320, 180) if i < 8 else (64, 36)  # the camera is reconfigured mid-episode
        data = jpeg if i < 8 else png
        out.append(CameraFrame(seq=i, t_ns=T0 + 5_000_000_000 // 1000 + i * 30_000_000, rig=RIG,
                               camera="overhead", encoding="jpeg" if i < 8 else "png", width=size[0],
                               height=size[1], data=data))
    return out


@pytest.mark.parametrize("storage", ["foxglove", "both", "msgpack"])
def test_every_layout_reads_back_the_same_frames(tmp_path, jpeg, block_factory, storage):
    import cv2

    png = cv2.imencode(".png", np.full((36, 64, 3), 77, np.uint8))[1].tobytes()
    frames = _frames(jpeg, png)
    path, rec = _record(tmp_path, storage, frames, block_factory)
    rep = inspect_file(path)
    assert rep.clean, rep.problems
    cam = rep.channels[keys.camera(RIG, "overhead")]
    assert cam.count == len(frames) and cam.gaps == 0 and cam.schema == "biact.CameraFrame"
    assert cam.encoding == ("protobuf" if storage == "foxglove" else "msgpack")
    copy = f"foxglove/{RIG}/camera/overhead"
    assert (copy in rep.channels) == (storage == "both")
    assert rep.channels[f"foxglove/{RIG}/arm/left/joints"].count == 40  # one 100 Hz sample per block

    from common.episode_reader import scan
    from common.recorded import recorded_message

    back: list[CameraFrame] = []
    def keep(ch, m) -> None:
        msg = recorded_message(ch, m)
        if isinstance(msg, CameraFrame):
            back.append(msg)

    scan(path, keep)
    assert [(f.seq, f.t_ns, f.encoding, f.width, f.height, bytes(f.data)) for f in back] == [
        (f.seq, f.t_ns, f.encoding, f.width, f.height, f.data) for f in frames
    ]
    # The training dataset reads the same frames from every layout (resized to one size).
    eps = load_episodes([path], image_size=(18, 32), dabi=False)
    assert eps[0].images["overhead"].shape == (len(frames), 18, 32, 3)

    if storage == "foxglove":
        # Foxglove's way in: the seeking reader finds CompressedImage records on the camera's key, two
        # channels (one per frame size), and the stored file holds each image's bytes once.
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            topic = keys.camera(RIG, "overhead")
            chans = [c for c in reader.get_summary().channels.values() if c.topic == topic]
            assert len(chans) == 2 and {c.metadata["width"] for c in chans} == {"320", "64"}
            schema, _, _ = next(reader.iter_messages(topics=[keys.camera(RIG, "overhead")]))
            assert schema.name == "foxglove.CompressedImage"
        assert path.read_bytes().count(jpeg[:4096]) == 8


def test_a_broken_stored_frame_is_counted_invalid_not_fatal(tmp_path, jpeg, block_factory):
    from common.errors import MessageError
    from common.recorded import frame_from_record

    class Ch:
        message_encoding = "protobuf"
        metadata = {"schema": "biact.CameraFrame", "rig": RIG, "camera": "c", "encoding": "jpeg",
                    "width": "x", "height": "2"}

    class Msg:
        sequence = 1
        data = b"\x0a\x02\x08\x01"

    with pytest.raises(MessageError, match="width"):
        frame_from_record(Ch, Msg)
    Msg.data = b"\xff\xff"
    with pytest.raises(MessageError, match="CompressedImage"):
        frame_from_record(Ch, Msg)


@pytest.mark.parametrize("signals", [("pos", "vel", "tau"), ("tau",), JOINT_SIGNALS, ("vel", "i_meas")])
@pytest.mark.parametrize("first_tick", [0, 5_003, 7])
def test_joint_views_of_received_bytes_equal_those_of_decoded_arrays(block_factory, signals, first_tick):
    # A block decoded by the fixed-layout path is viewed straight from its bytes where its signals are evenly
    # spaced; every message must equal the one built from plain arrays (the generic decoder's).
    from common.messages import decode
    from common.messages.codec import decode_generic
    from common.messages.state_fast import wire_side

    block = block_factory(RIG, "left", 0, first_tick)
    for side in (block.leader, block.follower):  # contiguous arrays: what a driver sends (fixed layout)
        for s in JOINT_SIGNALS:
            setattr(side, s, np.ascontiguousarray(getattr(side, s)))
    block.leader.tau = np.linspace(-3, 3, block.leader.tau.size).reshape(block.leader.tau.shape)
    data = encode(block)
    decode(data)  # the first block of a layout decodes the generic way and teaches the fixed-layout path
    wire, plain = decode(data), decode_generic(data)
    assert wire_side(wire.leader) is not None and wire_side(plain.leader) is None
    for hz in (100.0, 1000.0, 333.0):
        got, want = JointViews(hz, signals).samples(wire), JointViews(hz, signals).samples(plain)
        assert got == want and len(got) >= 1
