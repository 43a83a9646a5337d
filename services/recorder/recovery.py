"""Finalizing what a killed recorder left behind, as `ros2 bag reindex` does for rosbag2.

A recorder killed mid-episode leaves `<name>.mcap.tmp`: every chunk it flushed is readable (episode_file.py),
but the file has no summary, no `episode_end` record and no index entry, so nothing downstream sees it as an
episode. On start the recorder calls `recover_orphans()`: each orphan is copied record by record (front to
back: StreamReader, which stops cleanly at a truncated last record) into a finished `<name>.mcap` with an
`episode_end` record of status `recovered`, and gets its index entry, which states what the file holds and
how long ago its last message was received (the upper bound of the time lost; a continuation, if the
recorder resumes the episode, states the exact gap).

Crash safety of the recovery itself: the orphan is first renamed to `<name>.mcap.orphan`, and deleted only
after the finished copy is renamed into place and fsynced; a recovery cut short leaves the `.orphan`, which
the next start recovers again (a half-written `.tmp` of the copy next to it is discarded).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from .episode_file import TMP_SUFFIX, EpisodeFile, EpisodeWriteError, FileOptions

log = logging.getLogger("biact.recorder")

ORPHAN_SUFFIX = ".mcap.orphan"


@dataclass
class Recovered:
    """One orphan, finalized."""

    name: str  # the episode's file stem
    path: Path  # the finished .mcap
    episode_meta: dict[str, str]  # the orphan's `episode` metadata record (name, task, rig, start meta)
    messages: int
    counts: dict[str, int] = field(default_factory=dict)  # messages per topic (biact keys only)
    first_recv_ns: int | None = None
    last_recv_ns: int | None = None
    read_error: str | None = None  # why reading stopped (the truncated tail), None if it ended cleanly


def _stem(path: Path) -> str:
    for suffix in (TMP_SUFFIX, ORPHAN_SUFFIX):
        if path.name.endswith(suffix):
            return path.name[: -len(suffix)]
    raise ValueError(f"{path} is not an orphaned episode file")


def find_orphans(out_dir: Path) -> list[Path]:
    """The orphans in out_dir, oldest first: `.orphan` files of a cut-short recovery, then `.tmp` files (a
    `.tmp` next to an `.orphan` of the same name is that recovery's half-written copy and is removed)."""
    out_dir = Path(out_dir)
    orphans = sorted(out_dir.glob(f"*{ORPHAN_SUFFIX}"), key=lambda p: p.stat().st_mtime)
    stems = {_stem(p) for p in orphans}
    for tmp in sorted(out_dir.glob(f"*{TMP_SUFFIX}"), key=lambda p: p.stat().st_mtime):
        stem = _stem(tmp)
        if stem in stems or stem.split("-recovered")[0] in stems:
            with contextlib.suppress(OSError):
                tmp.unlink()
            continue
        orphans.append(tmp)
    return orphans


def _final_path(out_dir: Path, stem: str) -> Path:
    path, i = out_dir / f"{stem}.mcap", 1
    while path.exists():
        path, i = out_dir / f"{stem}-recovered{'' if i == 1 else i}.mcap", i + 1
    return path


def finalize_orphan(path: Path, options: FileOptions, *, now_ns: int | None = None) -> Recovered:
    """Copy one orphan into a finished file with status `recovered`; the orphan is removed after. Raises
    EpisodeWriteError (the orphan is kept) if the copy cannot be written."""
    path = Path(path)
    out_dir, stem = path.parent, _stem(path)
    src = path
    if path.name.endswith(TMP_SUFFIX):
        src = out_dir / f"{stem}{ORPHAN_SUFFIX}"
        os.replace(path, src)
    final = _final_path(out_dir, stem)
    dst = EpisodeFile(final, options)
    rec = Recovered(name=final.stem, path=final, episode_meta={}, messages=0)
    schemas: dict[int, tuple[str, str, bytes]] = {}
    channels: dict[int, int] = {}
    topics: dict[int, str] = {}
    try:
        with open(src, "rb") as fh:
            reader = StreamReader(fh, record_size_limit=1 << 31)
            try:
                for r in reader.records:
                    if isinstance(r, Message):
                        cid = channels.get(r.channel_id)
                        if cid is None:
                            raise ValueError(f"message on unknown channel {r.channel_id}")
                        dst.add(cid, r.log_time, r.data, r.publish_time, r.sequence)
                        rec.messages += 1
                        topic = topics[r.channel_id]
                        if topic.startswith("biact/"):
                            rec.counts[topic] = rec.counts.get(topic, 0) + 1
                            rec.first_recv_ns = r.log_time if rec.first_recv_ns is None else rec.first_recv_ns
                            rec.last_recv_ns = r.log_time
                        if rec.messages % 4096 == 0:
                            dst.maybe_flush()
                    elif isinstance(r, Schema):
                        schemas[r.id] = (r.name, r.encoding, r.data)
                    elif isinstance(r, Channel):
                        channels[r.id] = dst.channel(r.topic, r.message_encoding, schemas.get(r.schema_id),
                                                     dict(r.metadata))
                        topics[r.id] = r.topic
                    elif isinstance(r, Metadata):
                        if r.name == "episode":
                            rec.episode_meta = dict(r.metadata)
                        if r.name != "episode_end":  # ours is written below
                            dst.metadata(r.name, dict(r.metadata))
                    elif isinstance(r, Attachment):
                        dst.attachment(r.name, r.media_type, r.data, r.log_time)
                    elif isinstance(r, Footer | Header):
                        continue
            except EpisodeWriteError:
                raise
            except Exception as exc:  # noqa: BLE001 - a truncated or corrupt tail: keep what came before it
                kind = type(exc).__name__
                rec.read_error = "file ends mid-record" if kind == "EndOfFile" else f"{kind}: {exc}"[:200]
        now = time.time_ns() if now_ns is None else now_ns
        dst.metadata("episode_end", {k: str(v) for k, v in end_summary(rec, now).items()}
                     | {"counts": json.dumps(rec.counts, sort_keys=True)})
        dst.finish()
    except BaseException:
        dst.abandon(delete=True)
        raise
    with contextlib.suppress(OSError):
        src.unlink()
    log.warning("recovered orphaned episode %s -> %s: %d messages%s", stem, final.name, rec.messages,
                f" ({rec.read_error})" if rec.read_error else "")
    return rec


def end_summary(rec: Recovered, now_ns: int) -> dict[str, Any]:
    """The `episode_end` record and index entry fields of a recovered episode."""
    start = rec.episode_meta.get("start_recv_ns")
    start_ns = int(start) if start and start.lstrip("-").isdigit() else rec.first_recv_ns
    last = rec.last_recv_ns
    return {
        "episode": rec.name,
        "status": "recovered",
        "requested_name": rec.episode_meta.get("requested_name", ""),
        "task": rec.episode_meta.get("task", ""),
        "messages": rec.messages,
        "duration_s": round((last - start_ns) / 1e9, 3) if last is not None and start_ns is not None else 0.0,
        "end_recv_ns": last if last is not None else 0,
        # how long ago the last message was received when the orphan was recovered: nothing after it is in
        # this file, so at most this much of the episode is lost (a continuation states the exact gap)
        "lost_s": round((now_ns - last) / 1e9, 3) if last is not None else None,
        "read_error": rec.read_error or "",
    }
