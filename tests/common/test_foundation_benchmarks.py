"""The foundation benchmarks run end to end for a moment and print their tables. Figures are not checked:
benchmarks measure, tests do not time."""

from __future__ import annotations

from biact.cli import main


def _run(capsys, *argv: str) -> str:
    assert main(["bench", *argv]) == 0
    return capsys.readouterr().out


def test_bench_codec_prints_a_row_per_message_type(capsys):
    out = _run(capsys, "codec", "--iterations", "20", "--repeats", "1", "--idle-calls", "5")
    assert "wire bytes" in out and "encode us" in out
    assert "state block, hot loop, side by side" in out and "\npython " in out  # the pure-Python twin's row
    for name in ("JointStateBlock", "ActionChunk", "CameraFrame", "Command", "EpisodeEvent", "Clock",
                 "WorldState", "Status"):
        assert f"\n{name} " in out
    assert "state block codec overhead" in out


def test_bench_zenoh_prints_both_paths_and_the_overhead(capsys):
    out = _run(capsys, "zenoh", "--seconds", "0.3", "--rate", "100", "--rounds", "1")
    assert "raw zenoh put (same bytes)" in out and "typed (encode+put+decode)" in out
    assert "typed median - raw median" in out and "encode+decode in a hot loop" in out
    assert "in situ: subscriber decode+validate" in out
    assert "/15" in out  # received/sent column: 15 of each path at 100 puts/s for 0.3 s
    assert "python codec" in out  # the pure-Python twin runs side by side with the C path (when built)
    # one host's topologies side by side: direct peers (TLS off), through a router, and with mTLS + the ACL
    rows = [ln.split() for ln in out.splitlines() if ln.startswith(("direct ", "router "))]
    assert [r[0] for r in rows][:2] == ["direct", "router"] and all(r[-1] == "30/30" for r in rows), rows


def test_bench_loop_prints_both_loops_and_the_ratio(capsys):
    out = _run(capsys, "loop", "--seconds", "0.2", "--segment", "0.1")
    assert "RateKeeper (grid, spin 0 us)" in out and "bare sleep-until-deadline" in out
    assert "ticks > 1.5x ratio (RateKeeper / bare)" in out and "median period error" in out
