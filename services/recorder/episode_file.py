"""One episode's MCAP file: crash-safe chunking, a temp name until finished, and disk errors as one exception.

Crash safety (DESIGN.md §11: a kill loses at most the last second, the file stays readable):
* The writer (mcap_writer.py) keeps the open chunk in memory. `maybe_flush()` closes it and writes it
  through every `flush_interval_s` (0.25 s by default) or when it reaches `chunk_size` bytes, so at most
  that much is only in memory. A closed chunk is a complete record on disk; NonSeekingReader recovers
  every one of them from a file whose footer was never written.
* Writes go straight to the OS (no Python buffer) through `_Sink`: after a chunk is written, a kill -9 of the
  process cannot lose it (the kernel owns it). `fsync_interval_s` additionally forces it to the device
  (power loss); off by default because an fsync on a busy disk can stall the writer thread for a long time.
* The file is `<name>.mcap.tmp` until `finish()` writes the summary and renames it to `<name>.mcap`, so a
  finished-looking name always means a complete file.

Any OSError while writing (ENOSPC, EIO, EDQUOT ...) surfaces as `EpisodeWriteError`; the caller ends the
episode.
Other files are never touched, so earlier episodes stay intact.
"""

from __future__ import annotations

import contextlib
import errno
import os
import time
from dataclasses import dataclass
from pathlib import Path

from .mcap_writer import ChunkedMcapWriter

COMPRESSIONS = ("none", "lz4", "zstd")
TMP_SUFFIX = ".mcap.tmp"
PROFILE = "biact"  # MCAP header profile: tools can tell a biact episode from any other MCAP


class EpisodeWriteError(OSError):
    """Writing the episode file failed (disk full, I/O error); the episode cannot continue."""

    def __init__(self, path: Path, exc: OSError) -> None:
        self.path, self.cause = path, exc
        what = "disk full" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else (exc.strerror or str(exc))
        super().__init__(exc.errno, f"writing {path}: {what}")

    @property
    def disk_full(self) -> bool:
        return self.cause.errno in (errno.ENOSPC, errno.EDQUOT)


class _Sink:
    """Unbuffered file object for the MCAP writer: every write goes to the kernel at once, tell() is tracked
    here.

    Unbuffered on purpose: a buffer would delay writes and move ENOSPC to some later flush."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.pos = 0

    def write(self, data: bytes | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
            self.pos += n
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:  # nothing is buffered here
        pass

    def fsync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


@dataclass(frozen=True, slots=True)
class FileOptions:
    chunk_size: int = 4 * 1024 * 1024
    flush_interval_s: float = 0.25
    compression: str = "none"
    fsync_interval_s: float = 0.0


class EpisodeFile:
    """An MCAP file being written. Not thread-safe: one writer thread owns it."""

    def __init__(self, final_path: Path, options: FileOptions) -> None:
        self.final_path = Path(final_path)
        self.tmp_path = self.final_path.with_name(self.final_path.name[: -len(".mcap")] + TMP_SUFFIX)
        self.options = options
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.chunks_flushed = 0
        self._dirty = False
        try:
            self._sink = _Sink(self.tmp_path)
            self._writer = ChunkedMcapWriter(
                self._sink, chunk_size=options.chunk_size, compression=options.compression
            )
            self._writer.start(profile=PROFILE, library="biact-recorder")
        except OSError as exc:
            raise EpisodeWriteError(self.tmp_path, exc) from exc
        now = time.monotonic()
        self._last_flush = now
        self._last_fsync = now

    @property
    def bytes_written(self) -> int:
        return self._sink.pos

    def channel_id(self, topic: str) -> int | None:
        """The id of an already registered channel, else None (cheap: the per-message fast path)."""
        return self._channels.get(topic)

    def channel(
        self,
        topic: str,
        encoding: str,
        schema: tuple[str, str, bytes] | None = None,
        metadata: dict[str, str] | None = None,
        cache_key: str | None = None,
    ) -> int:
        """The channel id for topic, registering it (and its schema) the first time. `cache_key` (default:
        the topic) tells apart channels of one topic, e.g. a camera whose frame size changed."""
        cache_key = topic if cache_key is None else cache_key
        cid = self._channels.get(cache_key)
        if cid is not None:
            return cid
        sid = 0
        try:
            if schema is not None:
                # Keyed on the schema's bytes too: two arms' joint views share a name, not always the fields.
                sid = self._schemas.get(schema, 0)
                if not sid:
                    sid = self._writer.register_schema(*schema)
                    self._schemas[schema] = sid
            cid = self._writer.register_channel(topic, encoding, sid, metadata or {})
        except OSError as exc:
            raise EpisodeWriteError(self.tmp_path, exc) from exc
        self._channels[cache_key] = cid
        return cid

    def add(
        self, channel_id: int, log_time: int, data: bytes | memoryview, publish_time: int, sequence: int
    ) -> None:
        try:
            # mcap's sequence field is uint32; biact seq is uint64, so wrap (inspect compares modulo 2**32).
            self._writer.add_message(channel_id, log_time, data, publish_time, sequence & 0xFFFFFFFF)
        except OSError as exc:
            raise EpisodeWriteError(self.tmp_path, exc) from exc
        self.messages += 1
        self._dirty = True

    def add_parts(
        self, channel_id: int, log_time: int, parts: tuple[bytes | memoryview, ...], publish_time: int,
        sequence: int
    ) -> None:
        """One message whose payload is `parts` back to back (a frame's framing around its JPEG), copied once
        into the chunk instead of joined first."""
        try:
            self._writer.add_message_parts(channel_id, log_time, parts, publish_time, sequence & 0xFFFFFFFF)
        except OSError as exc:
            raise EpisodeWriteError(self.tmp_path, exc) from exc
        self.messages += 1
        self._dirty = True

    def metadata(self, name: str, data: dict[str, str]) -> None:
        try:
            self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})
        except OSError as exc:
            raise EpisodeWriteError(self.tmp_path, exc) from exc

    def attachment(self, name: str, media_type: str, data: bytes, t_ns: int) -> None:
        try:
            self._writer.add_attachment(
                create_time=t_ns, log_time=t_ns, name=name, media_type=media_type, data=data
            )
        except OSError as exc:
            raise EpisodeWriteError(self.tmp_path, exc) from exc

    def maybe_flush(self, now: float | None = None) -> bool:
        """Close the open chunk if it is older than flush_interval_s. Returns whether it flushed."""
        now = time.monotonic() if now is None else now
        if not self._dirty or now - self._last_flush < self.options.flush_interval_s:
            return False
        self.flush(now)
        return True

    def flush(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        try:
            self._writer.flush()
            if self.options.fsync_interval_s > 0 and now - self._last_fsync >= self.options.fsync_interval_s:
                self._sink.fsync()
                self._last_fsync = now
        except OSError as exc:
            raise EpisodeWriteError(self.tmp_path, exc) from exc
        self._dirty = False
        self._last_flush = now
        self.chunks_flushed += 1

    def finish(self) -> Path:
        """Write the summary and footer, fsync, and rename to the final name. Returns the final path."""
        try:
            self._writer.finish()
            self._writer.release()
            self._sink.fsync()
            self._sink.close()
            os.replace(self.tmp_path, self.final_path)
            _fsync_dir(self.final_path.parent)
        except OSError as exc:
            self._sink.close()
            raise EpisodeWriteError(self.tmp_path, exc) from exc
        return self.final_path

    def abandon(self, *, delete: bool) -> None:
        """Stop writing without a summary: after a write error (keep the readable .tmp) or a discard
        (delete)."""
        self._sink.close()
        self._writer.release()
        if delete:
            with contextlib.suppress(FileNotFoundError):
                self.tmp_path.unlink()


def _fsync_dir(path: Path) -> None:
    """fsync a directory so a rename in it survives power loss; quietly skipped where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
