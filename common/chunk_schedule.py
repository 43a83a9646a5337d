"""When a rig needs a new action chunk: the one rule that the policy server, the lockstep world and the
in-process evaluator all apply (DESIGN.md §5 "Chunk execution", §7 "Time").

Everything is counted on the RIG's clock (the time of its newest state sample), never on a wall clock, so the
answer is the same on a fast GPU, a slow CPU and in lockstep. A chunk is due when

    * none has been planned yet, or
    * `replan_s` of rig time has passed since the observation the last chunk answered, or
    * fewer than `threshold * k` rows of the last chunk are left (a chunk of k rows, one per `dt_ns`, whose
      row 0 applies at t0).

`replan_s` is how often a policy re-plans in steady state (ACT's temporal ensembling wants overlapping plans,
one every few rows); `threshold` is the safety net for a chunk that is shorter than the re-plan period. The
policy server asks `due()` of each rig; a lockstep world pauses at exactly the observation times at which the
same rule says due (on a state-block boundary), and waits for the chunk that answers it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from common.errors import ConfigError

# The arm-driver modes whose leader reference comes from chunks: the modes a policy drives, in which a
# lockstep world waits for chunks and a recurrent policy's memory starts afresh when a rig enters one.
CHUNK_MODES = ("autonomous", "replay")


class Planned(Protocol):
    """What the rule needs to know of the newest chunk: the observation it answered and its time table."""

    @property
    def obs_t_ns(self) -> int: ...

    @property
    def t0_ns(self) -> int: ...

    @property
    def k(self) -> int: ...

    @property
    def dt_ns(self) -> int: ...


@dataclass(frozen=True, slots=True)
class ChunkSchedule:
    replan_s: float = 0.1
    threshold: float = 0.5

    def __post_init__(self) -> None:
        if not self.replan_s > 0:
            raise ValueError(f"replan_s={self.replan_s}: must be > 0")
        if not 0.0 < self.threshold <= 1.0:
            raise ValueError(f"threshold={self.threshold}: must be in (0, 1]")

    @property
    def replan_ns(self) -> int:
        return round(self.replan_s * 1e9)

    def rows_left(self, now_ns: int, t0_ns: int, k: int, dt_ns: int) -> float:
        """Rows of a k-row chunk starting at t0 that still lie ahead of now."""
        return k - (now_ns - t0_ns) / dt_ns

    def due(self, now_ns: int, last: Planned | None, *, stalled: bool = False) -> bool:
        """Whether the rig, whose newest state sample is at now_ns, needs a chunk; `last` is the newest chunk
        planned for it (None: none yet). `stalled`: the rig's clock has stopped while its newest observation
        is unanswered (a lockstep world that waits for a chunk the rule did not foresee: it entered a chunk
        mode afresh, or its server restarted). Only a policy server can see that; it answers once."""
        if last is None or stalled:
            return True
        if now_ns - last.obs_t_ns >= self.replan_ns:
            return True
        return self.rows_left(now_ns, last.t0_ns, last.k, last.dt_ns) < self.threshold * last.k


@dataclass(frozen=True, slots=True)
class PlannedChunk:
    """A chunk's time table, for a planner that keeps no chunk object (the policy server)."""

    obs_t_ns: int
    t0_ns: int
    k: int
    dt_ns: int


def parse_schedule(table: dict, file: str, where: str) -> ChunkSchedule:
    """`replan_s` and `threshold` of a [rigs.<rig>.chunks] table; errors name the file and the field."""
    out = {}
    defaults = ChunkSchedule()
    for key, lo, hi in (("replan_s", 0.001, 60.0), ("threshold", 0.01, 1.0)):
        v = table.get(key, getattr(defaults, key))
        if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
            raise ConfigError(file, f"{where}.{key}", f"got {v!r}", f"a number in {lo} .. {hi}")
        out[key] = float(v)
    return ChunkSchedule(**out)
