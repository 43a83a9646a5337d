"""`biact replay`: a recorded sim episode published back over real Zenoh at its recorded timing. Into the
real recorder (a subprocess) it gives an episode that `biact inspect` reports clean with the same counts and
the same bytes as the source; looping and another rig name keep every stream continuous; a live rig is
refused; `--policy` scores a checkpoint open loop against the recorded leader."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common import keys
from common.episode_reader import scan
from common.errors import BiactError
from common.messages import CameraFrame, JointStateBlock
from common.recorded import recorded_message
from common.transport import TransportConfig, TypedSubscriber, declare_token, open_session
from policy_server.dataset import load_episodes
from policy_server.open_loop import score
from services.recorder.inspect import inspect_file
from services.replay.player import EpisodePlayer, ReplayOptions

REPO = Path(__file__).resolve().parents[2]


def _records(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}

    def on(ch, m) -> None:
        msg = recorded_message(ch, m)
        if msg is None:
            return
        if isinstance(msg, CameraFrame):
            item = (msg.seq, msg.t_ns, bytes(msg.data))
        elif isinstance(msg, JointStateBlock):
            item = bytes(m.data)  # as received: the bytes the arm driver sent
        else:
            item = (type(msg).__name__, msg.t_ns, getattr(msg, "event", None), getattr(msg, "meta", None))
        out.setdefault(ch.topic, []).append(item)

    scan(path, on)
    return out


def test_replay_into_the_recorder_gives_the_same_episode(sim_episode, tmp_path, free_port, wait_for):
    src = inspect_file(sim_episode)
    records = {t: c.count for t, c in src.channels.items() if t.startswith("biact/")}
    port = free_port()
    out = tmp_path / "again"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log = open(tmp_path / "recorder.log", "w")  # noqa: SIM115 - closed below
    rec = subprocess.Popen([sys.executable, "-m", "services.recorder.main", "--out", str(out), "--rig", "omx",
                            "--listen", f"tcp/127.0.0.1:{port}"], cwd=REPO, env=env, stdout=log,
                           stderr=subprocess.STDOUT)
    try:
        probe = open_session(TransportConfig.loopback(port, listen=False))
        try:
            from common.transport import alive_now

            assert wait_for(lambda: alive_now(probe, keys.alive("omx", "recorder"), 0.5), timeout=30.0)
        finally:
            probe.close()
        res = subprocess.run([sys.executable, "-m", "biact", "replay", str(sim_episode), "--speed", "4",
                              "--connect", f"tcp/127.0.0.1:{port}"], cwd=REPO, capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, res.stdout + res.stderr
        assert f"published {sum(records.values())} messages on {len(records)} keys" in res.stdout, res.stdout
        done = out / sim_episode.name
        assert wait_for(lambda: done.exists(), timeout=20.0), (tmp_path / "recorder.log").read_text()
    finally:
        rec.terminate()
        rec.wait(20)
        log.close()

    again = inspect_file(done)
    assert again.clean, again.problems
    assert {t: (c.count, c.ticks, c.gaps) for t, c in again.channels.items()} == {
        t: (c.count, c.ticks, c.gaps) for t, c in src.channels.items()
    }
    assert src.channels["biact/omx/arm/main/state"].count > 300 and src.clean
    meta = again.metadata["episode"]
    assert meta["object"] == "foam_ball" and meta["task"] == "pick_place"
    a, b = _records(sim_episode), _records(done)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)  # state bytes, frames, events: identical
    # The recorded timing came back at 4x: the state stream spans a quarter of its recorded span (a late
    # message goes out at once, so a VM freeze shortens gaps but not the span; unpaced it takes far less).
    def span_s(path: Path) -> float:
        t: list[int] = []
        scan(path, lambda ch, m: t.append(m.log_time) if ch.topic == "biact/omx/arm/main/state" else None)
        return (t[-1] - t[0]) / 1e9

    recorded = span_s(sim_episode)
    assert 0.8 * recorded / 4 < span_s(done) < 1.5 * recorded / 4


def test_loop_under_another_rig_keeps_every_stream_continuous(sim_episode, zenoh_pair, wait_for):
    a, b = zenoh_pair
    state = TypedSubscriber(a, keys.state("again", "main"), JointStateBlock, queue_size=10_000)
    frames = TypedSubscriber(a, keys.camera("again", "overhead"), CameraFrame, queue_size=10_000)
    stop = threading.Event()
    player = EpisodePlayer(b, sim_episode, ReplayOptions(speed=0, loop=True, rig="again", wait_s=0.5))
    timer = threading.Timer(3.5, stop.set)
    timer.start()
    report = player.run(stop)
    timer.cancel()
    assert report.loops >= 2, report
    wait_for(lambda: state.counters["received"] >= report.published["biact/again/arm/main/state"], timeout=10)
    blocks = [m for m, _ in state.drain()]
    n_src = inspect_file(sim_episode).channels["biact/omx/arm/main/state"].count
    assert len(blocks) > n_src and {m.rig for m in blocks} == {"again"}
    # Each block starts where the previous one ended, across the loop too (the last block is short).
    for x, y in zip(blocks, blocks[1:], strict=False):
        assert y.first_tick == x.first_tick + x.n and y.t_ns == x.t_ns + x.n * x.dt_ns and y.seq == x.seq + 1
    fr = [m for m, _ in frames.drain()]
    assert np.all(np.diff([m.seq for m in fr]) == 1) and np.all(np.diff([m.t_ns for m in fr]) >= 0)
    n_frames = inspect_file(sim_episode).channels["biact/omx/camera/overhead"].count
    assert len(fr) > n_frames and fr[n_frames].data == fr[0].data  # the second pass shows the same images
    assert fr[n_frames].t_ns > fr[n_frames - 1].t_ns  # ... later in time, not back at the start


def test_a_live_rig_is_refused(sim_episode, zenoh_pair):
    a, b = zenoh_pair
    with declare_token(a, keys.alive("omx", "arm_driver")):
        time.sleep(0.3)
        with pytest.raises(BiactError, match="rig omx is live.*arm_driver.*--rig"):
            EpisodePlayer(b, sim_episode, ReplayOptions(speed=0, wait_s=0)).run()
    with pytest.raises(ValueError, match="kinds"):
        ReplayOptions(kinds=["status"])


def test_open_loop_score_is_exact_for_known_predictions(sim_episode):
    (ep,) = load_episodes([sim_episode], cameras=[], dabi=False)
    k = 10

    def truth(i: int, offset: float = 0.0) -> np.ndarray:
        out = np.zeros((k, 3, len(ep.joints)), dtype=np.float32)
        m = min(k, len(ep) - 1 - i)
        out[:m] = ep.leader[i + 1 : i + 1 + m]
        out[:, 0] += offset
        return out

    perfect = score(ep, truth, k=k, fields=["pos", "vel", "tau"], stride=10)
    assert perfect.rmse == {"pos": 0.0, "vel": 0.0, "tau": 0.0}
    assert perfect.chunks == len(range(0, len(ep) - 1, 10))
    off = score(ep, lambda i: truth(i, 0.1), k=k, fields=["pos", "tau"], stride=7)
    assert off.rmse["pos"] == pytest.approx(0.1, rel=1e-5) and off.rmse["tau"] == 0.0
    assert all(v == pytest.approx(0.1, rel=1e-5) for v in off.rmse_joint["pos"].values())
    assert off.rmse_step["pos"][k - 1] == pytest.approx(0.1, rel=1e-5) and "vel" not in off.rmse


def test_policy_open_loop_check_through_the_cli(sim_episode, tmp_path):
    import torch

    from policy_server.train import TrainConfig, train

    torch.set_num_threads(1)
    eps = load_episodes([sim_episode], image_size=(32, 56))
    ckpt = train(TrainConfig(data=eps, out=tmp_path / "ckpt", variant="biact", preset="tiny", steps=3,
                             image_size=(32, 56), progress=False, val_fraction=0.0,
                             overrides={"chunk_size": 10}))
    res = subprocess.run([sys.executable, "-m", "biact", "replay", str(sim_episode), "--policy", str(ckpt),
                          "--stride", "50", "--json", str(tmp_path / "ol.json"), "--plot",
                          str(tmp_path / "ol.png")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    doc = json.loads((tmp_path / "ol.json").read_text())
    assert doc["k"] == 10 and doc["chunks"] == len(range(0, len(eps[0]) - 1, 50))
    assert doc["fields"] == ["pos", "vel", "tau"]
    assert all(np.isfinite(v) and v > 0 for v in doc["rmse"].values())
    assert "RMSE per joint" in res.stdout and (tmp_path / "ol.png").stat().st_size > 10_000
