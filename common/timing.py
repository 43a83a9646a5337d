"""The system's time grid, defined once (DESIGN.md §1, §4): the bilateral loop ticks at 1 kHz and data (state
blocks, chunk rows, the policy's steps) runs at 100 Hz. Everything that converts ticks to time or counts rows
imports these names instead of writing the numbers again."""

from __future__ import annotations

TICK_NS = 1_000_000  # one tick of the 1 kHz bilateral loop
TICK_S = TICK_NS * 1e-9
TICK_HZ = 1e9 / TICK_NS
ROW_NS = 10_000_000  # one row of an action chunk, one step of the policy, one recorded data sample: 100 Hz
TICKS_PER_ROW = ROW_NS // TICK_NS
ROW_S = ROW_NS * 1e-9
