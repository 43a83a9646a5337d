"""Serving a recurrent policy: one hidden state per rig, and the one rule for when it starts afresh. The
policy server and the in-process evaluator (biact eval) both apply it, so what eval measures is what is
served.

A recurrent model (policy_server.modeling_lstm) was trained on episodes whose hidden state starts from zeros
at the first step. Served, its state must start from zeros where the policy's episode starts, and nowhere
else. `EpisodeBoundaries` watches one rig and says when:

- an EpisodeEvent "start" on biact/<rig>/episode: a new episode (its world was reset);
- a Command into a chunk mode (autonomous, replay) on biact/<rig>/cmd: the policy takes over now. The driver
  resets its chunk executor at that moment too; before it the server may have been answering a rig that
  held or was teleoperated, whose steps are not the policy's episode;
- the rig's clock going back (a restarted sim driver) or jumping ahead by more than `gap_s` between two
  steps (the server was away, or the world was paused for a long time outside a chunk mode): the memory
  describes a past that no longer joins on.

Steps the server skips (it answered late and the rig's clock moved on by more than one step) are counted:
the model then advances once for several steps, which a lockstep world never makes it do.
"""

from __future__ import annotations

from typing import Any

from common.chunk_schedule import CHUNK_MODES
from common.timing import ROW_NS

RESET_GAP_S = 1.0


class EpisodeBoundaries:
    """One rig's episode boundaries for a recurrent policy (see the module docstring). The note_* methods may
    be called from any thread (they set one attribute); before_step from the inference thread only."""

    def __init__(self, step_ns: int = ROW_NS, gap_s: float = RESET_GAP_S) -> None:
        self.step_ns = int(step_ns)
        self.gap_ns = int(gap_s * 1e9)
        self._pending: str | None = "first step"
        self._last_t: int | None = None
        self.last_reason = ""
        self.counters = {"recurrent_resets": 0, "recurrent_skipped_steps": 0}

    def note_event(self, ev: Any) -> None:
        """An EpisodeEvent seen on the rig's episode key."""
        if getattr(ev, "event", "") == "start":
            self._pending = f"episode {ev.episode or '?'} started"

    def note_command(self, cmd: Any) -> None:
        """A Command seen on the rig's command key."""
        if getattr(cmd, "mode", "") in CHUNK_MODES:
            self._pending = f"the rig entered {cmd.mode}"

    def note(self, msg: Any) -> None:
        """Whatever an operator console sent (an EpisodeEvent or a Command)."""
        if hasattr(msg, "event"):
            self.note_event(msg)
        else:
            self.note_command(msg)

    def before_step(self, t_ns: int) -> str | None:
        """Call before stepping the model on the observation at t_ns: the reason its state must start from
        zeros now, or None to carry it on."""
        reason, self._pending = self._pending, None
        last = self._last_t
        if reason is None and last is not None:
            if t_ns < last:
                reason = f"the rig clock went back ({(last - t_ns) / 1e9:.3f} s)"
            elif t_ns - last > self.gap_ns:
                reason = f"the rig clock jumped {(t_ns - last) / 1e9:.3f} s"
            elif t_ns - last > self.step_ns * 3 // 2:
                self.counters["recurrent_skipped_steps"] += round((t_ns - last) / self.step_ns) - 1
        self._last_t = t_ns
        if reason is not None:
            self.counters["recurrent_resets"] += 1
            self.last_reason = reason
        return reason
