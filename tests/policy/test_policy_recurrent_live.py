"""The recurrent lstm served through the real deployment (`biact up`: router, sim arm driver in lockstep, the
sim cameras and the policy server, each its own process): the lockstep world asks for a chunk every 10 ms,
the server steps the rig's hidden state once per chunk and starts it afresh at each episode start, and a
deployment whose rig table would step it at another rate is refused with the field to change."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from biact.demo import RIG, LiveDeployment, RigClient, write_deployment
from common.errors import ConfigError
from common.messages import Command, EpisodeEvent
from tests.conftest import service_status
from tests.conftest import wait_until as _wait

pytestmark = pytest.mark.slow


def _status(client: RigClient, service: str) -> dict[str, float]:
    return service_status(client, RIG, service)


@pytest.fixture(scope="module")
def lstm_ckpt(tmp_path_factory) -> Path:
    """A tiny lstm seeing the sim rig's two cameras at 64x36 (synthetic data: the plumbing is tested)."""
    from policy_server.synthetic import make_episodes
    from policy_server.train import TrainConfig, train

    eps = make_episodes(3, steps=50, cameras=("overhead", "gripper"), image_size=(36, 64))
    out = tmp_path_factory.mktemp("ckpt") / "lstm"
    return train(TrainConfig(data=eps, out=out, variant="lstm", preset="tiny", steps=4, image_size=(36, 64),
                             progress=False, val_fraction=0.34, overrides={"seq_len": 16, "batch_size": 2}))


def _deployment(path: Path, port: int, ckpt: Path, replan_s: float) -> Path:
    write_deployment(path, port=port, recorder_dir=None, checkpoint=ckpt, pace="lockstep", operator="none",
                     camera_fps=50, camera_size=(36, 64))
    text = path.read_text()
    # the rig's chunk table is what both the lockstep world and the server read
    text = re.sub(r"blend_s = .*\nensemble_m = .*\n",
                  f"blend_s = 0.0\nensemble_m = -1.0\nreplan_s = {replan_s}\n", text)
    path.write_text(text)
    return path


def test_a_deployment_that_would_step_the_lstm_at_another_rate_is_refused(tmp_path, lstm_ckpt, free_port):
    import tomllib

    from policy_server.checkpoint import read_config
    from policy_server.server import from_deployment

    cfg = _deployment(tmp_path / "d.toml", free_port(), lstm_ckpt, 0.1)
    serve = from_deployment(tomllib.loads(cfg.read_text()), str(cfg))
    with pytest.raises(ConfigError, match=r"rigs\.omx\.chunks.*replan_s"):
        serve.schedule_for(read_config(lstm_ckpt))


def test_lstm_served_live_steps_every_10_ms_and_resets_per_episode(tmp_path, lstm_ckpt, free_port):
    port = free_port()
    config = _deployment(tmp_path / "d.toml", port, lstm_ckpt, 0.01)
    with LiveDeployment(config, tmp_path / "services.log") as live:
        client = RigClient(f"tcp/127.0.0.1:{port}")
        try:
            client.wait_alive(["arm_driver", "camera", "policy"], live, timeout_s=180)
            client.events.put(EpisodeEvent(rig=RIG, event="start", episode="e1", task="pick_place",
                                           meta={"seed": 1, "mode": "hold"}))
            time.sleep(1.0)
            client.commands.put(Command(rig=RIG, mode="autonomous", reason="test"))
            _wait(lambda: _status(client, "arm_driver").get("main.chunks_adopted", 0) > 60, 120,
                  "chunks flowing")
            pol = _status(client, "policy")
            drv = _status(client, "arm_driver")
            assert pol["replan_s"] == pytest.approx(0.01) and pol["chunk_size"] == 5
            # its first step resets the state, and so do the start event and the switch to autonomous; when
            # they all come before the server's first step (a busy host), they are one reset, rightly
            assert pol["recurrent_resets"] >= 1
            assert drv.get("main.watchdog_holds", 0) == 0
            resets = pol["recurrent_resets"]
            client.events.put(EpisodeEvent(rig=RIG, event="start", episode="e2", task="pick_place",
                                           meta={"seed": 2, "mode": "autonomous"}))
            _wait(lambda: _status(client, "policy").get("recurrent_resets", 0) > resets, 60,
                  "the next episode's reset")
            before = _status(client, "policy")["inferences"]
            _wait(lambda: _status(client, "policy")["inferences"] > before + 50, 60, "steps after the reset")
            live.check()
        finally:
            client.close()
