"""The recorder's own MCAP writer against mcap's reader: the same messages, metadata, attachments, statistics
and indexes as mcap.Writer writes, in every mode the recorder config allows, and a cut-off file still yields
every closed chunk."""

from __future__ import annotations

import io
import random

import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Chunk, Message, MessageIndex
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from services.recorder.mcap_writer import ChunkedMcapWriter

MODES = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}


_Sink = io.BytesIO  # what mcap.Writer writes to as well; ours needs only write and tell


def _fill(w, *, parts: bool) -> None:
    w.start(profile="biact", library="test")
    s1 = w.register_schema("foxglove.CompressedImage", "protobuf", b"\x0a\x01x")
    c1 = w.register_channel("biact/r/camera/c0", "protobuf", s1, {"schema": "biact.CameraFrame", "w": "640"})
    c2 = w.register_channel("biact/r/arm/a/state", "msgpack", 0, {"schema": "biact.JointStateBlock"})
    w.add_metadata("episode", {"episode": "e1", "task": "t"})
    rng = random.Random(1)  # the same bytes for both writers
    big = rng.randbytes(300_000)  # larger than a whole chunk: the buffer grows for it
    for i in range(400):
        payload = rng.randbytes(3000 + 37 * i) if i % 3 else f"state {i}".encode()
        ch = c1 if i % 3 else c2
        if i == 200:
            payload = big
        log_time = 1_000_000 * i + (5_000 if i % 7 == 0 else 0)
        if parts and ch == c1 and hasattr(w, "add_message_parts"):
            w.add_message_parts(ch, log_time, (payload[:10], memoryview(payload)[10:], b""), log_time - 3, i)
        else:
            w.add_message(ch, log_time, payload, log_time - 3, i)
        if i % 50 == 49:
            w.flush()
    w.add_attachment(create_time=5, log_time=6, name="notes.txt", media_type="text/plain", data=b"hello")
    w.add_metadata("episode_end", {"status": "ok"})
    w.finish()


def _read(buf: bytes, reader_cls) -> dict:
    r = reader_cls(io.BytesIO(buf))
    msgs = [(c.topic, c.message_encoding, dict(c.metadata), s.name if s else None, m.log_time, m.publish_time,
             m.sequence, bytes(m.data)) for s, c, m in r.iter_messages(log_time_order=False)]
    out: dict = {"messages": msgs}
    if reader_cls is SeekingReader:  # a NonSeekingReader answers one query only
        out["metadata"] = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
        summary = r.get_summary()
        st = summary.statistics
        out["stats"] = (st.message_count, st.channel_count, st.schema_count, st.metadata_count,
                        st.attachment_count, st.message_start_time, st.message_end_time,
                        dict(st.channel_message_counts))
        out["attachments"] = [(a.name, a.media_type, a.data) for a in r.iter_attachments()]
        out["chunks"] = len(summary.chunk_indexes)
        window = r.iter_messages(starting_at=100_000_000, ending_before=110_000_000)  # via the indexes
        out["window"] = [m.sequence for _, _, m in window]
    return out


@pytest.mark.parametrize("compression", list(MODES))
def test_same_content_as_mcap_writer(compression: str) -> None:
    theirs = io.BytesIO()
    _fill(Writer(theirs, chunk_size=64 * 1024, compression=MODES[compression]), parts=False)
    ours = _Sink()
    _fill(ChunkedMcapWriter(ours, chunk_size=64 * 1024, compression=compression), parts=True)
    for reader_cls in (SeekingReader, NonSeekingReader):
        a, b = _read(theirs.getvalue(), reader_cls), _read(ours.getvalue(), reader_cls)
        assert len(b["messages"]) == 400
        assert a == b


def test_chunk_crc_and_indexes_check_out() -> None:
    ours = _Sink()
    _fill(ChunkedMcapWriter(ours, chunk_size=64 * 1024), parts=True)
    records = list(StreamReader(io.BytesIO(ours.getvalue()), emit_chunks=True, validate_crcs=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    indexes = [r for r in records if isinstance(r, MessageIndex)]
    assert len(chunks) > 8 and len(indexes) >= len(chunks)
    # validate_crcs makes the reader check every chunk's CRC, so a wrong one would have raised; and a flipped
    # byte inside a chunk must be caught by it.
    data = bytearray(ours.getvalue())
    data[len(data) // 2] ^= 0xFF
    with pytest.raises(Exception, match="(?i)crc"):
        list(SeekingReader(io.BytesIO(bytes(data)), validate_crcs=True).iter_messages())


def test_cut_off_file_keeps_every_closed_chunk() -> None:
    ours = _Sink()
    w = ChunkedMcapWriter(ours, chunk_size=1 << 20)
    w.start()
    cid = w.register_channel("t", "msgpack", 0)
    for i in range(30):
        w.add_message(cid, i, b"x" * 1000, i, i)
        if i == 19:
            w.flush()
    cut = ours.getvalue()  # the process dies here: the last 10 messages were only in memory
    got = []
    with pytest.raises(EndOfFile):  # how a file without its footer ends; recovery.py stops there too
        for r in StreamReader(io.BytesIO(cut), validate_crcs=True).records:
            if isinstance(r, Message):
                got.append(r.sequence)
    assert got == list(range(20))
