"""The episode file's MCAP writer: the same records as mcap.Writer (chunked, indexed, summary with CRC), with
each message's bytes copied once on the way to the kernel.

Why not mcap.Writer: its chunk is a BytesIO that a message reaches through a Message dataclass and five small
writes, and a closed chunk is copied twice more (getvalue, then into the Chunk record's own BytesIO) before
the file gets it. At camera rates those copies and Python steps were most of the recorder's writer cost.
Here a message is one struct.pack_into of its 31-byte header plus one slice copy of its payload into a
reused chunk buffer, and a closed chunk gets its CRC and goes to the sink as a memoryview of the buffer,
without another copy. A payload
may be given in parts (`add_message_parts`): a camera frame's CompressedImage is its framing around a view
of the received JPEG, never joined into one bytes object first.

What is written is plain MCAP as mcap.Writer writes it with the recorder's settings (schemas and channels
inside the chunks, message indexes after each chunk, metadata and attachments in the data section, a summary
with schemas, channels, statistics, chunk, attachment and metadata indexes and summary offsets, CRCs on
chunks and the summary): mcap's readers, its StreamReader (recovery) and Foxglove read it, and the tests
check that with mcap's own reader.
"""

from __future__ import annotations

import struct
import sys
import zlib
from array import array
from collections import defaultdict
from collections.abc import Sequence
from typing import Protocol

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = 2 + 4 + 8 + 8  # the record length without the payload
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, uncompressed crc
_U32, _U64 = struct.Struct("<I"), struct.Struct("<Q")
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, records byte length
_LITTLE = sys.byteorder == "little"


class Sink(Protocol):
    def write(self, data: bytes | memoryview) -> int: ...
    def tell(self) -> int: ...


def _compressor(name: str):
    """(mcap compression string, function) for "none", "lz4" or "zstd"."""
    if name == "none":
        return "", None
    if name == "lz4":
        import lz4.frame

        return "lz4", lz4.frame.compress
    if name == "zstd":
        import zstandard

        return "zstd", zstandard.compress
    raise ValueError(f"compression {name!r} (allowed: none, lz4, zstd)")


class ChunkedMcapWriter:
    """An MCAP file being written to `sink` (write + tell). Not thread-safe: one writer thread owns it."""

    def __init__(self, sink: Sink, *, chunk_size: int, compression: str = "none") -> None:
        self._sink = sink
        self._chunk_size = int(chunk_size)
        self._compression, self._compress = _compressor(compression)
        self._buf = bytearray(self._chunk_size + (1 << 20))
        self._view = memoryview(self._buf)
        self._pos = 0  # bytes of records in the open chunk
        self._n = 0  # messages in the open chunk
        self._start = self._end = 0  # their log-time range
        self._index: dict[int, array] = {}  # channel id -> (log time, offset in chunk) pairs
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._counts: defaultdict[int, int] = defaultdict(int)
        self._messages = self._chunks = self._metadata = self._attachments = 0
        self._first = self._last = 0  # log-time range of the file
        self._finished = False

    # ------------------------------------------------------------------------------------------ records
    def start(self, profile: str = "", library: str = "") -> None:
        rb = RecordBuilder()
        Header(profile, library).write(rb)
        self._sink.write(MCAP_MAGIC + rb.end())

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        schema = self._schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._chunk_record(schema)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        cid = len(self._channels) + 1
        channel = self._channels[cid] = Channel(id=cid, topic=topic, message_encoding=message_encoding,
                                                schema_id=schema_id, metadata=dict(metadata or {}))
        self._chunk_record(channel)
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes | memoryview, publish_time: int,
                    sequence: int = 0) -> None:
        """One message; `data` is copied once, into the open chunk."""
        n = len(data)
        pos = self._reserve(31 + n)
        _MESSAGE.pack_into(self._buf, pos, Opcode.MESSAGE, _MESSAGE_FIXED + n, channel_id, sequence, log_time,
                           publish_time)
        self._view[pos + 31 : pos + 31 + n] = data
        self._landed(channel_id, log_time, pos, 31 + n)

    def add_message_parts(self, channel_id: int, log_time: int, parts: Sequence[bytes | memoryview],
                          publish_time: int, sequence: int = 0) -> None:
        """One message whose payload is the concatenation of `parts` (each copied once, into the chunk)."""
        n = sum(len(p) for p in parts)
        pos = self._reserve(31 + n)
        _MESSAGE.pack_into(self._buf, pos, Opcode.MESSAGE, _MESSAGE_FIXED + n, channel_id, sequence, log_time,
                           publish_time)
        view, at = self._view, pos + 31
        for p in parts:
            view[at : at + len(p)] = p
            at += len(p)
        self._landed(channel_id, log_time, pos, 31 + n)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._sink.tell()
        rb = RecordBuilder()
        Metadata(name=name, metadata=data).write(rb)
        record = rb.end()
        self._sink.write(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))
        self._metadata += 1

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        offset = self._sink.tell()
        rb = RecordBuilder()
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=data).write(rb)
        record = rb.end()
        self._sink.write(record)
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=len(record), create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))
        self._attachments += 1

    # ------------------------------------------------------------------------------------------ chunks
    def _reserve(self, size: int) -> int:
        """The offset in the chunk buffer where `size` more bytes go (grown if a message is that large)."""
        pos = self._pos
        if pos + size > len(self._buf):
            self._view.release()
            self._buf.extend(bytes(pos + size - len(self._buf) + (1 << 20)))
            self._view = memoryview(self._buf)
        return pos

    def _landed(self, channel_id: int, log_time: int, pos: int, size: int) -> None:
        end = pos + size
        self._pos = end
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = array("Q")
        idx.append(log_time)
        idx.append(pos)
        if self._n == 0:
            self._start = self._end = log_time
        elif log_time < self._start:
            self._start = log_time
        elif log_time > self._end:
            self._end = log_time
        self._n += 1
        self._counts[channel_id] += 1
        if end > self._chunk_size:
            self.flush()

    def _chunk_record(self, record) -> None:
        """A schema or channel record, into the open chunk (where mcap.Writer puts them too)."""
        rb = RecordBuilder()
        record.write(rb)
        data = rb.end()
        pos = self._reserve(len(data))
        self._view[pos : pos + len(data)] = data
        self._pos = pos + len(data)

    def flush(self) -> None:
        """Close the open chunk (if it has a message) and write it and its message indexes to the sink."""
        if self._n == 0:
            return
        records = self._view[: self._pos]
        # One CRC call per chunk, not per message: zlib releases the GIL for each call, and every release
        # lets Zenoh's receive thread take it, after which this thread may wait a switch interval for it.
        crc = zlib.crc32(records)
        body = records if self._compress is None else self._compress(bytes(records))
        comp = self._compression.encode()
        length = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(body)
        head = (_CHUNK_HEAD.pack(Opcode.CHUNK, length, self._start, self._end, self._pos, crc)
                + _U32.pack(len(comp)) + comp + _U64.pack(len(body)))
        chunk_start = self._sink.tell()
        self._sink.write(head)
        self._sink.write(body)
        index_start = self._sink.tell()
        offsets: dict[int, int] = {}
        parts = []
        at = index_start
        for cid, pairs in self._index.items():
            if not _LITTLE:  # pragma: no cover - x86/ARM are little-endian
                pairs.byteswap()
            raw = pairs.tobytes()
            offsets[cid] = at
            part = _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(raw), cid, len(raw)) + raw
            parts.append(part)
            at += len(part)
        self._sink.write(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._start, message_end_time=self._end, chunk_start_offset=chunk_start,
            chunk_length=9 + length, message_index_offsets=offsets, message_index_length=at - index_start,
            compression=self._compression, compressed_size=len(body), uncompressed_size=self._pos))
        if self._messages == 0:
            self._first, self._last = self._start, self._end
        else:
            self._first, self._last = min(self._first, self._start), max(self._last, self._end)
        self._messages += self._n
        self._chunks += 1
        self._pos = self._n = 0
        self._index = {}

    # ------------------------------------------------------------------------------------------ summary
    def finish(self) -> None:
        """The last chunk, DataEnd, the summary section and the footer (as mcap.Writer.finish writes them)."""
        self.flush()
        rb = RecordBuilder()
        DataEnd(0).write(rb)  # no data-section CRC (mcap.Writer's default too)
        self._sink.write(rb.end())
        summary_start = self._sink.tell()
        sb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records) -> None:
            start = sb.count
            for r in records:
                r.write(sb)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=sb.count - start))

        stats = Statistics(
            message_count=self._messages, schema_count=len(self._schemas), channel_count=len(self._channels),
            attachment_count=self._attachments, metadata_count=self._metadata, chunk_count=self._chunks,
            message_start_time=self._first, message_end_time=self._last,
            channel_message_counts=dict(self._counts))
        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = summary_start + sb.count
        for o in offsets:
            o.write(sb)
        summary = sb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start), crc)
        self._sink.write(summary)
        fb = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc).write(fb)
        self._sink.write(fb.end() + MCAP_MAGIC)
        self._finished = True

    def release(self) -> None:
        """Free the chunk buffer (after finish or when the file is abandoned)."""
        self._view.release()
        self._buf = bytearray()
        self._view = memoryview(self._buf)


__all__ = ["MCAP_MAGIC", "ChunkedMcapWriter"]
