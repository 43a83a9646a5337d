"""What the long experiments (`biact experiment unimanual`, `biact experiment bimanual`) share to tell a
person what they did: the human log of every run (DIR/experiment.log) and the wall time per stage summed over
runs (DIR/timings.json), since either experiment may be run in parts."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any


def read_json(path: Path) -> dict[str, Any]:
    """A JSON object from `path`, {} when it is missing or torn."""
    try:
        body = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
    return body if isinstance(body, dict) else {}


class RunLog:
    """Prints and appends to DIR/experiment.log (with a time stamp): the run a person can follow."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)

    def __call__(self, text: str) -> None:
        print(text, flush=True)
        self.quiet(text)

    def quiet(self, text: str) -> None:
        """To the log file only (one line per trial: the terminal has the progress bar)."""
        with open(self.path, "a") as f:
            f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  {text}\n")


class Timings:
    """Wall seconds per stage, summed over every run of the experiment (it may be run in parts)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = read_json(path)

    def add(self, stage: str, seconds: float) -> None:
        from biact.experiments.unimanual.protocol import write_json

        self.data[stage] = self.data.get(stage, 0.0) + seconds
        write_json(self.path, self.data)

    def get(self, stage: str) -> float:
        return float(self.data.get(stage, 0.0))

    def all(self) -> dict[str, float]:
        return {**self.data, "total": sum(self.data.values())}
