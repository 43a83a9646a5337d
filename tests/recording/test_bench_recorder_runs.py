"""`biact bench recorder` runs end to end at a tiny size and prints its tables (figures are not asserted)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def test_bench_recorder_prints_its_tables(tmp_path):
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "biact",
            "bench",
            "recorder",
            "--duration",
            "1",
            "--max-multiplier",
            "1",
            "--out",
            str(tmp_path / "scratch"),
        ],
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    out = res.stdout
    assert "bare mcap.Writer.add_message" in out and "recorder, frames stored once (default)" in out
    assert "recorder, older layout: msgpack + Foxglove copy" in out
    assert "End to end over Zenoh" in out and "[foxglove] paper load for 1 s: no loss" in out
    assert not (tmp_path / "scratch").exists()  # scratch files are removed
