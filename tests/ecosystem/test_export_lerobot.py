"""`biact export lerobot`: a real recorded sim episode exported to LeRobot's v3.0 format, read back with
pyarrow and PyAV (not with our writer's code) and compared with the MCAP source; loaded with LeRobotDataset
when the lerobot package is importable (README: installed beside biact with --no-deps)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from common.episode_reader import scan
from common.messages import CameraFrame, JointStateBlock
from common.recorded import recorded_message
from policy_server.dataset import load_episodes
from policy_server.dataset.lerobot_export import ExportOptions, export_lerobot

REPO = Path(__file__).resolve().parents[2]
CAMS = ("gripper", "overhead")


Ticks = dict[int, tuple[np.ndarray, np.ndarray, int]]


def _source(path: Path) -> tuple[Ticks, dict[str, list[CameraFrame]]]:
    """Straight from the MCAP: tick -> (follower [3, J], leader [3, J], t_ns) and every camera's frames."""
    ticks: Ticks = {}
    frames: dict[str, list[CameraFrame]] = {}

    def on_message(ch, msg) -> None:
        m = recorded_message(ch, msg)
        if isinstance(m, JointStateBlock):
            for i in range(m.n):
                side = [np.stack([s.pos[i], s.vel[i], s.tau[i]]) for s in (m.follower, m.leader)]
                ticks[m.first_tick + i] = (side[0], side[1], m.t_ns + i * m.dt_ns)
        elif isinstance(m, CameraFrame):
            frames.setdefault(m.camera, []).append(m)

    scan(path, on_message)
    for f in frames.values():
        f.sort(key=lambda m: m.t_ns)
    return ticks, frames


def _rgb(frame: CameraFrame) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _video(root: Path, cam: str) -> Path:
    return root / "videos" / f"observation.images.{cam}" / "chunk-000" / "file-000.mp4"


def _video_frames(path: Path) -> tuple[list[np.ndarray], list[float]]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        out = [(f.to_ndarray(format="rgb24"), float(f.pts * f.time_base)) for f in c.decode(s)]
    return [o[0] for o in out], [o[1] for o in out]


@pytest.fixture(scope="module")
def exported(sim_episode, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    return export_lerobot([sim_episode], out, ExportOptions(fps=100), progress=False)


def test_export_reads_back_equal_to_the_mcap(exported, sim_episode):
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 100 and info["total_episodes"] == 1
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    joints = ["main/j1", "main/j2", "main/j3", "main/j4", "main/gripper"]
    assert feats["observation.state"]["names"][:6] == [*[f"{j}.pos" for j in joints], "main/j1.vel"]
    assert feats["action"]["shape"] == [15] and feats["observation.state"]["dtype"] == "float32"
    for cam in CAMS:
        f = feats[f"observation.images.{cam}"]
        assert f["dtype"] == "video" and f["shape"] == [36, 64, 3]
        assert f["info"]["video.codec"] == "av1" and f["info"]["video.pix_fmt"] == "yuv420p"
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[k]["shape"] == [1]

    data = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    n = len(data["index"])
    assert n == info["total_frames"] and data["index"] == list(range(n))
    assert data["frame_index"] == list(range(n))
    np.testing.assert_allclose(data["timestamp"], np.arange(n) / 100, atol=1e-6)
    first_tick = json.loads((exported / "meta" / "biact.json").read_text())["episodes"][0]["first_tick"]
    assert first_tick % 10 == 0  # the rig's 100 Hz grid (DABI phase 0)

    ticks, frames = _source(sim_episode)
    state, action = np.array(data["observation.state"]), np.array(data["action"])
    for k in range(n):
        fol, lead, _ = ticks[first_tick + 10 * k]
        np.testing.assert_array_equal(state[k], fol.reshape(-1).astype(np.float32))
        np.testing.assert_array_equal(action[k], lead.reshape(-1).astype(np.float32))
    # Every tick on the grid from the first sample with a frame of every camera to the end is there.
    first_frame_ns = max(frames[c][0].t_ns for c in CAMS)
    assert first_tick == min(t for t, v in ticks.items() if t % 10 == 0 and v[2] >= first_frame_ns)
    assert first_tick + 10 * (n - 1) == max(t for t in ticks if t % 10 == 0)

    tasks = pq.read_table(exported / "meta" / "tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0], "__index_level_0__": ["pick_place: foam_ball"]}
    assert set(data["task_index"]) == {0}

    ep = pq.read_table(exported / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()[0]
    assert ep["length"] == n and ep["dataset_from_index"] == 0 and ep["dataset_to_index"] == n
    assert ep["tasks"] == ["pick_place: foam_ball"]

    # Videos: one frame per row at pts k/fps, and each is the source frame matched by time (lossy codec).
    for cam in CAMS:
        assert ep[f"videos/observation.images.{cam}/from_timestamp"] == 0.0
        assert ep[f"videos/observation.images.{cam}/to_timestamp"] == pytest.approx(n / 100)
        video, pts = _video_frames(_video(exported, cam))
        assert len(video) == n
        np.testing.assert_allclose(pts, np.arange(n) / 100, atol=1e-9)
        ft = np.array([f.t_ns for f in frames[cam]])
        for k in range(0, n, 37):
            t_ns = ticks[first_tick + 10 * k][2]
            want = int(np.searchsorted(ft, t_ns, side="right") - 1)
            err = np.abs(video[k].astype(int) - _rgb(frames[cam][want]).astype(int)).mean()
            far = _rgb(frames[cam][(want + 90) % len(ft)])  # 3.6 s away: the arm has moved
            other = np.abs(video[k].astype(int) - far.astype(int)).mean()
            assert err < 6.0 and err < other, (cam, k, err, other)

    stats = json.loads((exported / "meta" / "stats.json").read_text())
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["action"]["q50"], np.quantile(action.astype(np.float64), 0.5, axis=0),
                               rtol=1e-5, atol=1e-6)
    assert stats["observation.state"]["count"] == [n]
    img = stats["observation.images.overhead"]
    assert np.array(img["mean"]).shape == (3, 1, 1) and 0.0 < np.array(img["mean"]).min() < 1.0


def test_export_matches_the_training_dataset(exported, sim_episode):
    """The export's rows are the training dataset's samples (same grid, same first sample, same frames)."""
    (ep,) = load_episodes([sim_episode], image_size=(36, 64), dabi=False)
    data = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert len(data["index"]) == len(ep)
    np.testing.assert_array_equal(np.array(data["observation.state"]), ep.follower.reshape(len(ep), -1))
    np.testing.assert_array_equal(np.array(data["action"]), ep.leader.reshape(len(ep), -1))


def test_dabi_export_with_h264_through_the_cli(sim_episode, tmp_path):
    out = tmp_path / "dabi"
    res = subprocess.run(
        [sys.executable, "-m", "biact", "export", "lerobot", str(sim_episode), "--out", str(out),
         "--fps", "50", "--dabi", "--vcodec", "h264", "--cameras", "overhead", "--task", "pick up the ball"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "20 episode(s)" in res.stdout
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["fps"] == 50 and info["total_episodes"] == 20 and info["total_tasks"] == 1
    assert "observation.images.gripper" not in info["features"]
    assert info["features"]["observation.images.overhead"]["info"]["video.codec"] == "h264"
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["source/phase"] for e in eps] == list(range(20))
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    ticks, _ = _source(sim_episode)
    video, pts = _video_frames(_video(out, "overhead"))
    assert len(video) == info["total_frames"] == len(data["index"])
    key = "videos/observation.images.overhead"
    for a, b in zip(eps, eps[1:], strict=False):  # episodes follow each other in the one file
        assert b["dataset_from_index"] == a["dataset_to_index"]
        assert b[f"{key}/from_timestamp"] == pytest.approx(a[f"{key}/to_timestamp"])
    for e in eps:
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        assert set(data["episode_index"][lo:hi]) == {e["episode_index"]} and data["frame_index"][lo] == 0
        assert pts[lo] == pytest.approx(e[f"{key}/from_timestamp"])
        tick = e["source/first_tick"]
        assert tick % 20 == e["source/phase"]
        fol, _, _ = ticks[tick + 20 * (hi - lo - 1)]  # the episode's last row: 20 ticks apart at 50 fps
        np.testing.assert_array_equal(data["observation.state"][hi - 1], fol.reshape(-1).astype(np.float32))


def test_export_errors_name_the_episode_and_what_is_missing(sim_episode, tmp_path):
    from common.errors import BiactError

    with pytest.raises(BiactError, match=rf"{sim_episode.name}.*camera\(s\) wrist not in the file"):
        export_lerobot([sim_episode], tmp_path / "a", ExportOptions(cameras=["wrist"]), progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "a.partial").exists()
    with pytest.raises(ValueError, match="fps: 30"):
        ExportOptions(fps=30)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "x").write_text("keep me")
    with pytest.raises(BiactError, match="not an empty folder"):
        export_lerobot([sim_episode], tmp_path / "b", ExportOptions(), progress=False)
    assert (tmp_path / "b" / "x").read_text() == "keep me"
    res = subprocess.run([sys.executable, "-m", "biact", "export", "lerobot", str(tmp_path / "nope.mcap"),
                          "--out", str(tmp_path / "c")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "nope.mcap: no such file" in res.stderr


def test_lerobot_loads_the_export(exported):
    """LeRobot's own loader, when installed (see README, "LeRobot"); skipped where it cannot import."""
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except Exception as exc:  # noqa: BLE001 - ImportError, or a torchvision that does not load
        pytest.skip(f"lerobot not importable here: {type(exc).__name__}: {exc}")
    ds = LeRobotDataset("biact/export-test", root=exported, video_backend="pyav")
    data = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert len(ds) == len(data["index"]) and ds.fps == 100
    k = 123
    item = ds[k]
    np.testing.assert_array_equal(item["observation.state"].numpy(), np.array(data["observation.state"][k]))
    np.testing.assert_array_equal(item["action"].numpy(), np.array(data["action"][k]))
    assert item["task"] == "pick_place: foam_ball"
    video, _ = _video_frames(_video(exported, "overhead"))
    img = item["observation.images.overhead"].numpy()  # (3, H, W) float in [0, 1]
    assert img.shape == (3, 36, 64)
    np.testing.assert_allclose(img.transpose(1, 2, 0) * 255, video[k], atol=1.0)
