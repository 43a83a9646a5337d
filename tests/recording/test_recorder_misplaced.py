"""The recorder (a real process, over Zenoh) accepts a message only where it belongs (issue 12, findings 2
and 7): episode events on the command, camera or chunk keys, or naming another rig, neither start nor stop an
episode; Clocks on chunk and camera keys and Commands on the episode key are not recorded; all of it is
counted in status, and a flood of it writes about one log line per key per second. `biact inspect` flags a
channel that holds a foreign message."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from common import keys
from common.messages import ActionChunk, Clock, Command, EpisodeEvent
from common.transport import TransportConfig, TypedPublisher, alive_now, open_session, query_status
from services.recorder.episode_file import EpisodeFile, FileOptions
from services.recorder.inspect import inspect_file
from services.recorder.recorder import read_index

REPO = Path(__file__).resolve().parents[2]
RIG = "r1"
FLOOD_S, FLOOD_HZ = 3.0, 100


def _state(session, wait_for):  # noqa: ANN001, ANN202
    replies = []

    def ok() -> bool:
        replies[:] = query_status(session, keys.status(RIG, "recorder"), 1.0)
        return bool(replies)

    assert wait_for(ok, 10.0)
    return replies[0]


def test_events_and_messages_off_their_keys_are_dropped_and_counted(
    tmp_path, free_port, wait_for, recorder_proc, state_publisher
):  # noqa: ANN001
    port = free_port()
    out = tmp_path / "episodes"
    proc = recorder_proc(port, out)
    session = open_session(TransportConfig.loopback(port, listen=False))
    try:
        assert wait_for(lambda: alive_now(session, keys.alive(RIG, "recorder"), 0.5), timeout=20.0)
        k_ep, k_cmd = keys.episode(RIG), keys.cmd(RIG)
        k_cam, k_chunk = keys.camera(RIG, "overhead"), keys.chunk(RIG, "left")
        pubs = {k: TypedPublisher(session, k) for k in (k_ep, k_cmd, k_cam, k_chunk)}
        assert wait_for(lambda: all(p.matching for p in pubs.values()))

        def ev(event: str, rig: str = RIG) -> EpisodeEvent:
            return EpisodeEvent(t_ns=time.time_ns(), rig=rig, event=event, episode="good", task="t")

        # a start on the command key starts nothing
        pubs[k_cmd].put(ev("start"))
        time.sleep(1.0)
        assert _state(session, wait_for).state == "idle"
        pubs[k_ep].put(ev("start"))
        assert wait_for(lambda: _state(session, wait_for).state == "recording good", 10.0)
        state = state_publisher(session, RIG, ("left",))
        assert wait_for(lambda: state.pubs[0].matching)
        state.start()
        # FLOOD_S seconds of hostile but valid messages, FLOOD_HZ per key
        hostile = [
            (k_cmd, ev("stop")), (k_cam, ev("stop")), (k_chunk, ev("stop")),  # stops on foreign keys
            (k_ep, ev("stop", rig="r2")),  # another rig's stop on our episode key
            (k_chunk, Clock(rig=RIG, tick=1)), (k_cam, Clock(rig=RIG, tick=1)),  # clocks in data channels
            (k_ep, Command(rig=RIG, mode="teleop")),  # a command in the episode channel
        ]
        sent = 0
        t_end = time.monotonic() + FLOOD_S
        while time.monotonic() < t_end:
            for key, msg in hostile:
                pubs[key].put(msg)
                sent += 1
            time.sleep(1.0 / FLOOD_HZ)
        time.sleep(0.5)
        st = _state(session, wait_for)
        assert st.state == "recording good", "a stop off its key (or of another rig) ended the episode"
        pubs[k_ep].put(ev("stop"))
        assert wait_for(lambda: _state(session, wait_for).counters["episodes_ok"] == 1, 10.0)
        state.stop()
        c = _state(session, wait_for).counters
    finally:
        session.close()
        proc.terminate()
        proc.wait(10)

    assert c["misplaced"] == sent + 1, c  # + the start on the command key
    assert c["misplaced.wrong_schema"] == sent + 1 - sent // len(hostile)
    assert c["misplaced.wrong_rig"] == sent // len(hostile)
    assert c["invalid"] == 0 and c["events_ignored"] == 0
    index = read_index(out)
    assert [(e["episode"], e["status"]) for e in index] == [("good", "ok")]
    rep = inspect_file(out / "good.mcap")
    assert rep.clean, rep.problems
    biact = [t for t in rep.channels if t.startswith("biact/")]
    assert sorted(biact) == sorted([keys.state(RIG, "left"), k_ep])  # no chunk, camera or cmd channel
    assert rep.channels[k_ep].count == 2 and rep.channels[k_ep].schema == "biact.EpisodeEvent"
    # finding 7: about one line per key per second, not one per message
    log_text = Path(proc.log_path).read_text()  # type: ignore[attr-defined]
    lines = [ln for ln in log_text.splitlines() if "does not belong here" in ln]
    assert 4 <= len(lines) <= 4 * (FLOOD_S + 2), f"{len(lines)} lines for {sent} bad messages"
    assert c["log_lines_held_back"] >= sent - len(lines)


def test_inspect_flags_a_channel_that_holds_a_foreign_schema(tmp_path) -> None:  # noqa: ANN001
    """What the recorder wrote before: a Clock in a chunk channel and a Command in the episode channel."""
    import numpy as np

    from common.messages import encode

    path = tmp_path / "old.mcap"
    f = EpisodeFile(path, FileOptions())
    k_chunk, k_ep = keys.chunk(RIG, "left"), keys.episode(RIG)
    chunk = ActionChunk(rig=RIG, arm="left", joints=["a"], model="m", obs_t_ns=0, t0_ns=0,
                        ref=np.zeros((2, 3, 1)))
    c1 = f.channel(k_chunk, "msgpack", None, {"schema": "biact.ActionChunk"})
    c2 = f.channel(k_ep, "msgpack", None, {"schema": "biact.EpisodeEvent"})
    f.add(c1, 1, encode(chunk), 1, 0)
    f.add(c1, 2, encode(Clock(rig=RIG, tick=5)), 2, 1)
    f.add(c2, 3, encode(EpisodeEvent(rig=RIG, event="start", episode="x")), 3, 0)
    f.add(c2, 4, encode(Command(rig=RIG, mode="hold")), 4, 1)
    f.add(c2, 5, encode(EpisodeEvent(rig="r2", event="stop", episode="x")), 5, 2)
    f.finish()
    rep = inspect_file(path)
    assert rep.channels[k_chunk].foreign == 1 and rep.channels[k_ep].foreign == 2
    assert "biact.Clock" in rep.channels[k_chunk].first_foreign
    assert not rep.clean and any(k_chunk in p and "do not belong" in p for p in rep.problems)
    cli = subprocess.run([sys.executable, "-m", "biact", "inspect", str(path)], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert cli.returncode == 1 and "do not belong on this key" in cli.stdout, cli.stdout + cli.stderr
