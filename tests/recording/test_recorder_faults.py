"""Episodes that say what happened to them, against real processes over Zenoh (issue 12, findings 4 to 7):

4. an arm driver killed and restarted mid-episode: the open file ends `interrupted` and the episode goes on in
   a continuation file; no file has the tick going back inside it and no entry says `ok`;
5. a recorder killed mid-episode: the restarted recorder finalizes the orphaned `.tmp` (status `recovered`,
   the time lost stated) and resumes the still-running episode as a continuation, which the stop ends;
6./7. a camera killed and restarted mid-episode: `biact inspect` and the index report one restart with the
   real time without frames and about the frames that time held, not the frames sent before the kill.

The test process's Zenoh session listens; the recorder, the driver and the camera connect to it, so each can
be killed and started again without the others losing the network.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from common import keys
from common.messages import EpisodeEvent
from common.transport import TransportConfig, TypedPublisher, alive_now, open_session, query_status
from services.recorder.inspect import inspect_file
from services.recorder.recorder import read_index
from tests.arm_driver.conftest import driver_toml

REPO = Path(__file__).resolve().parents[2]


class Procs:
    """Processes started by a test, each with its log file; all killed at the end."""

    def __init__(self, tmp: Path) -> None:
        self.tmp, self.procs = tmp, []

    def start(self, name: str, *argv: str) -> subprocess.Popen:
        log = open(self.tmp / f"{name}-{len(self.procs)}.log", "w")  # noqa: SIM115 - closed by the OS
        p = subprocess.Popen([sys.executable, *argv], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
        p.log_path = log.name  # type: ignore[attr-defined]
        self.procs.append(p)
        return p

    def recorder(self, endpoint: str, out: Path, rig: str) -> subprocess.Popen:
        return self.start("recorder", "-m", "services.recorder.main", "--out", str(out), "--rig", rig,
                          "--connect", endpoint)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)


@pytest.fixture
def net(tmp_path, free_port):  # noqa: ANN001, ANN201
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(TransportConfig(listen=[endpoint]))
    procs = Procs(tmp_path)
    yield session, endpoint, procs
    procs.close()
    session.close()


def _status(session, rig: str, service: str = "recorder"):  # noqa: ANN001, ANN202
    st = query_status(session, keys.status(rig, service), 1.0)
    return st[0] if st else None


def _wait_status(session, rig, pred, wait_for, timeout=20.0):  # noqa: ANN001, ANN202
    def ok():  # noqa: ANN202
        st = _status(session, rig)
        return st if st is not None and pred(st) else None

    st = wait_for(ok, timeout)
    assert st is not None, f"recorder status never matched (last: {_status(session, rig)})"
    return st


def _event(pub: TypedPublisher, rig: str, event: str, episode: str, **meta) -> None:  # noqa: ANN003
    pub.put(EpisodeEvent(t_ns=time.time_ns(), rig=rig, event=event, episode=episode, task="t", meta=meta))


def test_a_restarted_arm_driver_ends_the_episode_interrupted_and_it_continues(net, tmp_path, wait_for):  # noqa: ANN001
    session, endpoint, procs = net
    rig, out = "omx", tmp_path / "episodes"
    cfg = driver_toml(tmp_path / "deploy.toml")
    driver_argv = ("-m", "biact", "arm-driver", "--config", str(cfg), "--rig", rig, "--connect", endpoint)
    procs.recorder(endpoint, out, rig)
    driver = procs.start("driver", *driver_argv)
    assert wait_for(lambda: alive_now(session, keys.alive(rig, "recorder"), 0.5), 30.0)
    assert wait_for(lambda: alive_now(session, keys.alive(rig, "arm_driver"), 0.5), 60.0)
    ev = TypedPublisher(session, keys.episode(rig))
    assert wait_for(lambda: ev.matching)
    _event(ev, rig, "start", "run1", seed=1)
    _wait_status(session, rig, lambda s: s.state == "recording run1" and s.counters["written"] > 100,
                 wait_for)
    time.sleep(1.0)
    os.kill(driver.pid, signal.SIGKILL)  # no goodbye: the next blocks come from a new run, from tick 0
    driver.wait(10)
    procs.start("driver", *driver_argv)
    st = _wait_status(session, rig, lambda s: s.counters["driver_restarts"] >= 1, wait_for, 60.0)
    _wait_status(session, rig, lambda s: s.state == "recording run1-part2", wait_for)
    time.sleep(1.0)
    _event(ev, rig, "stop", "run1")
    st = _wait_status(session, rig, lambda s: s.counters["episodes_finished"] == 2, wait_for)
    assert st.counters["driver_restarts"] == 1 and st.counters.get("episodes_ok", 0) == 0

    first, second = read_index(out)
    assert (first["episode"], first["status"], first["continued_in"]) == ("run1", "interrupted",
                                                                          "run1-part2.mcap")
    assert "arm driver restarted" in first["reason"] and "first_tick went back" in first["reason"]
    assert (second["episode"], second["status"], second["continues"]) == ("run1-part2", "continuation",
                                                                          "run1.mcap")
    assert second["gap_s"] > 0.0 and second["part"] == 2
    for entry in (first, second):
        rep = inspect_file(out / entry["file"])
        # each file is whole in itself: its ticks never go back
        assert rep.clean, rep.problems
        assert rep.channels[keys.state(rig, "main")].ticks > 500
    meta = inspect_file(out / "run1-part2.mcap").metadata["episode"]
    assert (meta["continues"], meta["requested_name"], meta["seed"]) == ("run1.mcap", "run1", "1")


STATE_PUB = textwrap.dedent("""
    import sys, time
    from common.transport import TransportConfig, TypedPublisher, open_session
    from common import keys
    from tests.recording.conftest import make_block
    s = open_session(TransportConfig(connect=[sys.argv[1]]))
    pub = TypedPublisher(s, keys.state("r1", "left"))
    tick, nxt = 0, time.monotonic()
    while True:
        pub.put(make_block("r1", "left", 0, tick))
        tick += 10
        nxt += 0.01
        time.sleep(max(0.0, nxt - time.monotonic()))
""")


def test_a_killed_recorder_is_recovered_and_resumes_the_running_episode(net, tmp_path, wait_for):  # noqa: ANN001
    session, endpoint, procs = net
    rig, out = "r1", tmp_path / "episodes"
    rec = procs.recorder(endpoint, out, rig)
    procs.start("state", "-c", STATE_PUB, endpoint)  # the arm keeps publishing throughout
    assert wait_for(lambda: alive_now(session, keys.alive(rig, "recorder"), 0.5), 30.0)
    ev = TypedPublisher(session, keys.episode(rig))
    assert wait_for(lambda: ev.matching)
    _event(ev, rig, "start", "long", seed=4)
    _wait_status(session, rig, lambda s: s.state == "recording long" and s.counters["written"] > 100,
                 wait_for)
    time.sleep(1.0)
    os.kill(rec.pid, signal.SIGKILL)
    rec.wait(10)
    t_kill = time.time_ns()
    assert (out / "long.mcap.tmp").exists() and not (out / "long.mcap").exists()
    time.sleep(1.0)
    procs.recorder(endpoint, out, rig)
    st = _wait_status(session, rig, lambda s: s.state == "recording long-part2", wait_for, 30.0)
    assert st.counters["episodes_recovered"] == 1
    time.sleep(1.0)
    _event(ev, rig, "stop", "long")
    st = _wait_status(session, rig, lambda s: s.counters["episodes_finished"] == 1, wait_for)

    assert not list(out.glob("*.tmp")) and not list(out.glob("*.orphan"))
    recovered, cont = read_index(out)
    assert (recovered["episode"], recovered["status"]) == ("long", "recovered")
    assert recovered["file"] == "long.mcap"
    assert recovered["messages"] > 100 and recovered["recovered_from"] == "long.mcap.tmp"
    assert recovered["lost_s"] >= 1.0  # the recorder was down for more than a second
    rep = inspect_file(out / "long.mcap")
    assert rep.complete and rep.metadata["episode_end"]["status"] == "recovered"
    assert rep.channels[keys.state(rig, "left")].gaps == 0
    assert (cont["episode"], cont["status"], cont["continues"]) == ("long-part2", "continuation", "long.mcap")
    # the exact gap: from the last message in the recovered file to the first of the continuation
    assert 1.0 <= cont["gap_s"] <= (time.time_ns() - t_kill) / 1e9
    assert inspect_file(out / "long-part2.mcap").metadata["episode"]["seed"] == "4"


CAMERA = textwrap.dedent("""
    import sys, time
    from common import keys
    from common.messages import CameraFrame
    from common.transport import TransportConfig, TypedPublisher, open_session
    s = open_session(TransportConfig(connect=[sys.argv[1]]))
    pub = TypedPublisher(s, keys.camera("r1", "overhead"))
    while not pub.matching:
        time.sleep(0.01)
    print("up", flush=True)
    nxt = time.monotonic()
    while True:
        pub.put(CameraFrame(t_ns=time.time_ns(), rig="r1", camera="overhead", encoding="jpeg", width=4,
                            height=4, data=b"\\xff\\xd8 not a real jpeg"))
        nxt += 0.01
        time.sleep(max(0.0, nxt - time.monotonic()))
""")


def test_a_restarted_camera_counts_as_a_restart_with_its_real_gap(net, tmp_path, wait_for):  # noqa: ANN001
    session, endpoint, procs = net
    rig, out = "r1", tmp_path / "episodes"
    procs.recorder(endpoint, out, rig)
    assert wait_for(lambda: alive_now(session, keys.alive(rig, "recorder"), 0.5), 30.0)
    ev = TypedPublisher(session, keys.episode(rig))
    assert wait_for(lambda: ev.matching)
    _event(ev, rig, "start", "cam")
    _wait_status(session, rig, lambda s: s.state == "recording cam", wait_for)
    cam = procs.start("camera", "-c", CAMERA, endpoint)
    _wait_status(session, rig, lambda s: s.counters["written"] > 150, wait_for)
    os.kill(cam.pid, signal.SIGKILL)
    cam.wait(10)
    time.sleep(0.7)
    procs.start("camera", "-c", CAMERA, endpoint)
    before = _status(session, rig).counters["written"]
    _wait_status(session, rig, lambda s: s.counters["written"] > before + 100, wait_for)
    _event(ev, rig, "stop", "cam")
    _wait_status(session, rig, lambda s: s.counters["episodes_finished"] == 1, wait_for)

    rep = inspect_file(out / "cam.mcap")
    ch = rep.channels[keys.camera(rig, "overhead")]
    frames_before_kill = ch.count - 100  # at least this many came from the first camera process
    assert ch.restarts == 1 and ch.gaps == 0
    # about one frame per 10 ms of the real time without frames (which includes the new process starting)
    assert ch.lost_s > 0.7 and abs(ch.missing - 100 * ch.lost_s) <= 0.15 * 100 * ch.lost_s + 3, (
        ch.missing, ch.lost_s)
    assert not rep.clean and any("restart" in p for p in rep.problems)
    assert ch.missing < frames_before_kill or ch.lost_s > 1.5  # not the counter distance of the old report
    (entry,) = read_index(out)
    assert entry["status"] == "gap"  # never "ok" for a file with frames missing
    gap = entry["gaps"][keys.camera(rig, "overhead")]
    assert gap["restarts"] == 1 and abs(gap["lost_s"] - ch.lost_s) < 0.05 and gap["missing"] == ch.missing
