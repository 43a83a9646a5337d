"""`biact inspect EPISODE.mcap`: what is in an episode and whether it is whole.

Per channel: message count, rate, time span and gaps. A gap is a missing 1 kHz tick in the state blocks
(first_tick of each block must follow the previous block's first_tick + n) or a missing sequence number in a
camera stream. A tick or sequence number that goes back is a restart of the publisher (a new arm-driver or
camera process starts again from 0): it is reported as a restart with the real time without data (from the
recorder's receive times) and the number of samples that time held, not as the distance between the
counters. A message that does not belong on its channel's key (common.keys.misplaced: another schema,
rig, arm or camera, e.g. a Clock in a chunk channel) is counted as foreign. Also prints the metadata. Works
on an unfinished `.mcap.tmp` (front-to-back reader).

Exit status: 0 when the file is finished and has no gaps, no invalid and no foreign messages; 1 otherwise
(gap, invalid or foreign message, unfinished or truncated file); 2 for a file that is not an MCAP at all.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common import keys
from common.entry import standalone_main
from common.episode_reader import scan
from common.errors import BiactError, MessageError
from common.messages import CameraFrame, JointStateBlock
from common.recorded import is_record_channel, record_schema, recorded_message


@dataclass
class ChannelReport:
    topic: str
    encoding: str
    schema: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    invalid: int = 0
    foreign: int = 0  # valid messages that do not belong on this topic's key
    first_foreign: str = ""
    gaps: int = 0  # number of discontinuities
    missing: int = 0  # ticks or frames missing in total
    first_gap: str = ""
    restarts: int = 0  # the publisher started again (its tick or seq went back)
    lost_s: float = 0.0  # time without data across those restarts (receive times)
    ticks: int = 0  # 1 kHz samples (state channels)
    _next_tick: int | None = None
    _next_seq: int | None = None
    _last_log_ns: int | None = None
    _period_ns: float = 0.0  # moving average of the receive interval of consecutive messages

    def restart(self, what: str, gap_ns: int, per_message: int) -> None:
        """A restart after gap_ns without data: count it and estimate what that time held."""
        self.restarts += 1
        self.lost_s += gap_ns / 1e9
        lost = max(0, round(gap_ns / self._period_ns) - 1) * per_message if self._period_ns > 0 else 0
        self.missing += lost
        if not self.first_gap:
            self.first_gap = f"{what} after {gap_ns / 1e9:.3f} s without data (about {lost} missing)"

    def interval(self, log_ns: int, consecutive: bool) -> None:
        if consecutive and self._last_log_ns is not None and log_ns > self._last_log_ns:
            dt = log_ns - self._last_log_ns
            self._period_ns = dt if self._period_ns <= 0 else self._period_ns + 0.05 * (dt - self._period_ns)
        self._last_log_ns = log_ns

    @property
    def span_s(self) -> float:
        if self.first_ns is None or self.last_ns is None:
            return 0.0
        return (self.last_ns - self.first_ns) / 1e9

    @property
    def rate_hz(self) -> float:
        return (self.count - 1) / self.span_s if self.count > 1 and self.span_s > 0 else 0.0

    def gap(self, what: str, n: int) -> None:
        self.gaps += 1
        self.missing += n
        if not self.first_gap:
            self.first_gap = what

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")} | {
            "span_s": round(self.span_s, 3),
            "rate_hz": round(self.rate_hz, 2),
        }


@dataclass
class Report:
    path: str
    complete: bool
    error: str | None
    channels: dict[str, ChannelReport] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[str] = field(default_factory=list)

    @property
    def problems(self) -> list[str]:
        out = []
        if not self.complete:
            out.append(f"unfinished file: {self.error}")
        for c in self.channels.values():
            if c.gaps or c.restarts:
                restarts = f"{c.restarts} restart(s) of the publisher ({c.lost_s:.3f} s without data), " if (
                    c.restarts) else ""
                out.append(f"{c.topic}: {restarts}{c.gaps} gap(s), {c.missing} missing, first {c.first_gap}")
            if c.invalid:
                out.append(f"{c.topic}: {c.invalid} invalid message(s)")
            if c.foreign:
                out.append(f"{c.topic}: {c.foreign} message(s) that do not belong on this key, first "
                           f"{c.first_foreign}")
        return out

    @property
    def clean(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "complete": self.complete,
            "error": self.error,
            "clean": self.clean,
            "problems": self.problems,
            "channels": {t: c.as_dict() for t, c in self.channels.items()},
            "metadata": self.metadata,
            "attachments": self.attachments,
        }


def inspect_file(path: Path | str) -> Report:
    # Keyed by topic: a camera whose frame size changed has two channels of one topic, one stream.
    chans: dict[str, ChannelReport] = {}

    def on_message(ch, msg) -> None:
        rep = chans.get(ch.topic)
        if rep is None:
            schema = record_schema(ch) or ch.metadata.get("schema", "")
            rep = chans[ch.topic] = ChannelReport(ch.topic, ch.message_encoding, schema)
        rep.count += 1
        t = msg.publish_time
        rep.first_ns = t if rep.first_ns is None else min(rep.first_ns, t)
        rep.last_ns = t if rep.last_ns is None else max(rep.last_ns, t)
        if not is_record_channel(ch):
            return
        try:
            m = recorded_message(ch, msg)
        except MessageError:
            rep.invalid += 1
            return
        reason = keys.misplaced(ch.topic, m)
        if reason is not None:
            rep.foreign += 1
            if not rep.first_foreign:
                rep.first_foreign = f"{m.SCHEMA} of rig {m.rig!r} ({reason})"
            return
        log_ns = msg.log_time
        if isinstance(m, JointStateBlock):
            rep.ticks += m.n
            nxt = rep._next_tick
            if nxt is not None and m.first_tick > nxt:
                rep.gap(f"ticks {nxt}..{m.first_tick - 1}", m.first_tick - nxt)
            elif nxt is not None and m.first_tick < nxt:
                rep.restart(f"tick went back from {nxt - m.n} to {m.first_tick} (arm driver restarted)",
                            log_ns - (rep._last_log_ns or log_ns), m.n)
            rep.interval(log_ns, nxt == m.first_tick)
            rep._next_tick = m.first_tick + m.n
        elif isinstance(m, CameraFrame):
            seq = m.seq & 0xFFFFFFFF  # a stored-once frame keeps seq as MCAP's uint32 sequence
            nxt = rep._next_seq
            if nxt is not None and seq != nxt:
                diff = (seq - nxt) % (1 << 32)
                diff = diff if diff < 1 << 31 else diff - (1 << 32)
                if diff > 0:
                    rep.gap(f"frames {nxt}..{seq - 1}", diff)
                else:
                    rep.restart(f"seq went back from {nxt - 1} to {seq} (camera restarted)",
                                log_ns - (rep._last_log_ns or log_ns), 1)
            rep.interval(log_ns, nxt == seq)
            rep._next_seq = (seq + 1) & 0xFFFFFFFF

    try:
        res = scan(path, on_message)
    except OSError as exc:
        raise BiactError(f"cannot read {path}: {exc}") from exc
    if res.header is None:
        raise BiactError(f"{path} is not an MCAP file ({res.error})")
    rep = Report(str(path), res.complete, res.error, metadata=res.metadata, attachments=res.attachments)
    rep.channels = dict(sorted(chans.items()))
    return rep


def format_report(rep: Report) -> str:
    lines = [f"{rep.path}: {'finished' if rep.complete else 'UNFINISHED (' + str(rep.error) + ')'}"]
    hdr = (f"{'topic':<44} {'encoding':<9} {'count':>7} {'rate Hz':>8} {'span s':>8} {'ticks':>8} {'gaps':>5}"
           f" {'restarts':>8} {'foreign':>7}")
    lines += [hdr, "-" * len(hdr)]
    for c in rep.channels.values():
        lines.append(
            f"{c.topic:<44} {c.encoding:<9} {c.count:>7} {c.rate_hz:>8.1f} {c.span_s:>8.2f} "
            f"{c.ticks or '':>8} {c.gaps:>5} {c.restarts or '':>8} {c.foreign or '':>7}"
        )
    for name, md in rep.metadata.items():
        lines.append(f"metadata {name}:")
        for k, v in md.items():
            text = v if len(v) <= 100 else v[:97].replace("\n", " ") + "..."
            lines.append(f"  {k} = {text}")
    if rep.attachments:
        lines.append("attachments: " + ", ".join(rep.attachments))
    lines.append("clean" if rep.clean else "PROBLEMS:\n  " + "\n  ".join(rep.problems))
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "files", nargs="+", type=Path, metavar="EPISODE.mcap", help="episode file(s), .mcap.tmp too"
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    status = 0
    for path in args.files:
        if not path.exists():
            raise BiactError(f"{path}: no such file")
        rep = inspect_file(path)
        print(json.dumps(rep.as_dict(), indent=1) if args.json else format_report(rep))
        if not rep.clean:
            status = 1
    return status


def main(argv: list[str] | None = None) -> int:
    return standalone_main("biact inspect", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
