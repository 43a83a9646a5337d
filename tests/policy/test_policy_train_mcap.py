"""`biact train --data DIR` on real MCAP files: written by the real recorder (in-process, no Zenoh), read back
by policy_server.dataset (100 Hz, DABI, JPEG frames matched by time), trained, loaded by PolicyRunner."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np

from common import keys
from common.messages import ArmSignals, CameraFrame, EpisodeEvent, JointStateBlock, encode
from policy_server.runner import PolicyRunner
from policy_server.synthetic import make_episode
from policy_server.train import add_arguments, default_cache_dir, run
from services.recorder.config import RecorderConfig
from services.recorder.recorder import Recorder

RIG = "omx"
T0 = 1_000_000_000


def _record(rec: Recorder, name: str, index: int) -> None:
    """One synthetic episode (100 Hz) as the arm driver and camera service would publish it: 1 kHz state
    blocks (each 100 Hz value held for its 10 ms) and JPEG frames at 100 Hz."""
    ep = make_episode(index, steps=40, image_size=(36, 64))
    joints = [j.split("/", 1)[1] for j in ep.joints]
    rec.offer(
        keys.episode(RIG), encode(EpisodeEvent(t_ns=T0, rig=RIG, event="start", episode=name, task="t"))
    )
    for i in range(len(ep.t_ns)):
        t = T0 + i * 10_000_000

        def sig(x, i=i):
            return ArmSignals(
                pos=np.tile(x[i, 0], (10, 1)).astype(np.float64),
                vel=np.tile(x[i, 1], (10, 1)).astype(np.float64),
                tau=np.tile(x[i, 2], (10, 1)).astype(np.float64),
                i_cmd=np.zeros((10, 5)),
                i_meas=np.zeros((10, 5)),
            )

        for cam in ("top", "wrist"):
            bgr = cv2.cvtColor(ep.images[cam][i], cv2.COLOR_RGB2BGR)
            rec.offer(
                keys.camera(RIG, cam),
                encode(
                    CameraFrame(
                        seq=i,
                        t_ns=t,
                        rig=RIG,
                        camera=cam,
                        encoding="jpeg",
                        width=64,
                        height=36,
                        data=cv2.imencode(".jpg", bgr)[1].tobytes(),
                    )
                ),
            )
        rec.offer(
            keys.state(RIG, "main"),
            encode(
                JointStateBlock(
                    seq=i,
                    t_ns=t,
                    rig=RIG,
                    arm="main",
                    joints=joints,
                    first_tick=i * 10,
                    n=10,
                    dt_ns=1_000_000,
                    mode="teleop",
                    leader=sig(ep.leader),
                    follower=sig(ep.follower),
                )
            ),
        )
    rec.offer(
        keys.episode(RIG),
        encode(EpisodeEvent(t_ns=T0 + 400_000_000, rig=RIG, event="stop", episode=name, task="t")),
    )


def test_train_cli_on_recorded_mcap(tmp_path):
    data = tmp_path / "episodes"
    rec = Recorder(RecorderConfig(rig=RIG, camera_storage="msgpack", stop_linger_s=0.0), data)
    rec.start()
    for i in range(2):
        _record(rec, f"ep{i:03d}", i)
    rec.close()
    assert sorted(p.name for p in data.glob("*.mcap")) == ["ep000.mcap", "ep001.mcap"], rec.faults

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "ckpt"
    args = parser.parse_args(
        [
            "--data",
            str(data),
            "--out",
            str(out),
            "--variant",
            "biact-noforce",
            "--steps",
            "4",
            "--image-size",
            "32x56",
            "--chunk-size",
            "5",
            "--val-fraction",
            "0.5",
            "--cache-dir",
            str(tmp_path / "cache"),
        ]
    )
    assert run(args) == 0
    # the decoded episodes are cached, one file per recording, and a second run reads them back untouched
    cached = sorted((tmp_path / "cache").glob("*.npz"))
    assert len(cached) == 2
    stamps = [c.stat().st_mtime_ns for c in cached]
    assert run(args) == 0
    assert [c.stat().st_mtime_ns for c in sorted((tmp_path / "cache").glob("*.npz"))] == stamps
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["variant"] == "biact-noforce" and cfg["fields"] == ["pos"] and cfg["exec_mode"] == "autonomous"
    assert cfg["robot"]["cameras"] == ["top", "wrist"] and cfg["robot"]["state_dim"] == 5
    # all 10 DABI phases of one file on one side of the split
    tr, va = cfg["training"]["train_episodes"], cfg["training"]["val_episodes"]
    assert len(tr) == 10 and len(va) == 10
    runner = PolicyRunner(out)
    assert runner.joints == {"main": ["j1", "j2", "j3", "j4", "gripper"]}


def test_default_episode_cache_location(monkeypatch, tmp_path):
    monkeypatch.setenv("BIACT_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("BIACT_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "biact" / "episodes"
