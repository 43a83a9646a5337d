"""The two-host deployment end to end and the fault matrix over it (`biact faults`, issue 15), run as CI runs
it: in two network namespaces where this machine can make them, else both hosts on loopback (the netns case
then skips and says why, and the rows that need a link of their own report themselves skipped).

Minutes long: marked `long`, so `make test` leaves it out and `make test-long` (CI) runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.netns import NetnsUnavailable, check_available

REPO = Path(__file__).resolve().parents[2]


def _netns_reason() -> str | None:
    try:
        check_available()
    except NetnsUnavailable as exc:
        return str(exc)
    return None


WHY_NOT = _netns_reason()


def run_matrix(tmp_path: Path, where: str) -> list[dict]:
    out, js = tmp_path / "faults", tmp_path / "faults.json"
    r = subprocess.run([sys.executable, "-m", "biact", "faults", "--where", where, "--out", str(out),
                        "--json", str(js)], cwd=REPO, capture_output=True, text=True, timeout=1800)
    print(r.stdout[-6000:])  # the table, in the test's output
    assert js.is_file(), r.stdout[-3000:] + r.stderr[-3000:]
    rows = json.loads(js.read_text())["rows"]
    failed = [f"{x['service']} / {x['fault']}: {x['measured']}" for x in rows if x["ok"] is False]
    assert not failed, "\n".join(failed) + "\n" + (out / "services.log").read_text()[-4000:]
    assert r.returncode == 0
    return rows


@pytest.mark.long
@pytest.mark.skipif(WHY_NOT is not None, reason=f"no network namespaces ({WHY_NOT}): the loopback case runs")
def test_fault_matrix_two_namespaces(tmp_path: Path) -> None:
    rows = run_matrix(tmp_path, "netns")
    assert all(x["ok"] is True for x in rows)  # nothing skipped: every row has its link here
    assert len(rows) >= 12


@pytest.mark.long
@pytest.mark.skipif(WHY_NOT is None, reason="network namespaces work here: the two-namespace case runs")
def test_fault_matrix_loopback(tmp_path: Path) -> None:
    rows = run_matrix(tmp_path, "loopback")
    skipped = [x for x in rows if x["ok"] is None]
    assert {x["service"] for x in skipped} <= {"link"}  # only the rows that need a link of their own
