"""The recording stages' retry rule (biact.experiments.unimanual.record.takes_until_kept), shared by the
unimanual and bimanual experiments: seeds in order, the ledger's tried seeds skipped, every take written to
the ledger as it ends, and a scripted operator that keeps too few takes stops the run with a clear error."""

from __future__ import annotations

from pathlib import Path

import pytest
from tqdm import tqdm

from biact.experiments.unimanual.protocol import Ledger
from biact.experiments.unimanual.record import takes_until_kept
from common.errors import BiactError


def _take(kept_seeds: set[int], taken: list[int]):
    def take(seed: int) -> dict:
        taken.append(seed)
        return {"episode": f"obj_seed{seed:04d}", "seed": seed, "kept": seed in kept_seeds, "sim_s": 7.0,
                "wall_s": 8.0, "failure": "" if seed in kept_seeds else "dropped"}
    return take


def test_takes_skip_tried_seeds_and_stop_when_enough_are_kept(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "demos.jsonl")
    taken: list[int] = []
    with tqdm(total=2, disable=True) as bar:
        kept = takes_until_kept("obj", 2, 1, {0, 1}, _take({2, 4, 5}, taken), max_seeds=9, ledger=ledger,
                                bar=bar, say=lambda _: None, log_path=tmp_path / "services.log")
    assert taken == [2, 3, 4]  # 0 and 1 were tried by an earlier run; 5 is not needed
    assert [r["seed"] for r in kept] == [2, 4]
    assert [(r["seed"], r["kept"]) for r in ledger.read()] == [(2, True), (3, False), (4, True)]


def test_a_broken_operator_stops_with_the_count_and_the_log(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "demos.jsonl")
    taken: list[int] = []
    with tqdm(total=3, disable=True) as bar, pytest.raises(BiactError) as err:
        takes_until_kept("softball", 3, 0, set(), _take({1}, taken), max_seeds=4, ledger=ledger, bar=bar,
                         say=lambda _: None, log_path=tmp_path / "services.log")
    assert "softball: only 1 of 3 scripted demonstrations succeeded in 4 seeds" in str(err.value)
    assert str(tmp_path / "services.log") in str(err.value)
    assert taken == [0, 1, 2, 3] and len(ledger.read()) == 4  # every take on the ledger: a resume skips them


def test_nothing_needed_takes_nothing(tmp_path: Path) -> None:
    taken: list[int] = []
    with tqdm(total=0, disable=True) as bar:
        assert takes_until_kept("obj", 0, 25, set(), _take(set(), taken), max_seeds=3,
                                ledger=Ledger(tmp_path / "d.jsonl"), bar=bar, say=lambda _: None,
                                log_path=tmp_path / "s.log") == []
    assert taken == []
