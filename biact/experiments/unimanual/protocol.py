"""The honest protocol, the same for every variant, and the ledgers that make every stage resumable.

Seeds (disjoint by construction; the sim's start state is a function of the seed alone):
- demonstrations: seeds 0, 1, 2 ... per training object, as many as it takes to keep `demos_per_object`
  successful ones (a failed scripted demonstration is discarded, as a person would);
- validation: seeds val_seed0 ... val_seed0 + val_trials - 1 on the TRAINED objects only, with the first
  training seed's checkpoints: the only episodes any setting is chosen on;
- test: training seed k is evaluated on seeds test_seed0 + k*trials ... + trials - 1 on every object, the
  same seeds for every variant (a paired comparison), a different start state for every trial of a cell.

A cell's success rate comes with its 95 % Wilson score interval (Wilson 1927), which stays inside [0, 1]
and is honest at 0/n and n/n where the normal approximation is not.

Ledgers are JSON lines, one record per finished unit of work (a demonstration, a trial), appended and
flushed as it finishes. A run that is stopped (Ctrl-C, a crash, a full disk) loses at most the unit in
progress: on restart every stage reads its ledger and does only what is missing. A torn last line (a crash
mid-write) is ignored.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95 % Wilson score interval (lo, hi) of k successes in n trials; (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def validation_seeds(preset: Any) -> list[int]:
    return [preset.val_seed0 + i for i in range(preset.val_trials)]


def trial_seeds(preset: Any, train_seed: int) -> list[int]:
    first = preset.test_seed0 + train_seed * preset.trials
    return [first + i for i in range(preset.trials)]


def trial_key(rec: dict[str, Any]) -> tuple:
    return (rec["stage"], rec["variant"], int(rec["train_seed"]), rec["object"], int(rec["seed"]),
            rec.get("execution_id", ""))


class Ledger:
    """An append-only JSON-lines file of finished records."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def read(self) -> list[dict[str, Any]]:
        if not self.path.is_file():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line: the unit it described runs again
            if isinstance(rec, dict):
                out.append(rec)
        return out

    def append(self, rec: dict[str, Any]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        line = json.dumps(_clean(rec), allow_nan=False, separators=(",", ":"))
        with open(self.path, "a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self.read())


def _clean(v: Any) -> Any:
    """JSON has no NaN or numpy scalars."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if hasattr(v, "item") and callable(v.item):  # numpy scalar
        return _clean(v.item())
    return v


def done_keys(records: Iterable[dict[str, Any]]) -> set[tuple]:
    return {trial_key(r) for r in records if "stage" in r}


def write_json(path: Path, body: Any) -> None:
    """Atomically (a crash leaves the old file or the new one, never half of one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_clean(body), indent=1, allow_nan=False))
    tmp.replace(path)
