"""A lockstep world follows the policy server's liveliness (issue 12, finding 3), on the real loopback
deployment (`biact up`: router, sim arm driver, sim cameras, policy server, each its own process): when the
server is killed the world does not wait for it (the arm holds on the chunk watchdog, counted), and when the
launcher has restarted it the world asks again at once instead of after `lockstep_wait_s`."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from biact.demo import RIG, LiveDeployment, RigClient, write_deployment
from common import keys
from common.messages import EpisodeEvent
from common.transport import alive_now
from tests.conftest import service_status
from tests.conftest import wait_until as _wait

pytestmark = pytest.mark.slow


def _server_pids(*marks: Path) -> list[int]:
    """PIDs of this deployment's policy server (`biact serve ...` naming the deployment or the checkpoint)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"serve" in argv and any(str(m).encode() in argv for m in marks):
            pids.append(int(entry))
    return pids


def _counters(client: RigClient) -> dict[str, float]:
    return service_status(client, RIG, "arm_driver")


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A tiny checkpoint seeing the sim rig's two cameras at 64x36 (synthetic data: only the plumbing
    matters here, not the quality of the plans)."""
    from policy_server.synthetic import make_episodes
    from policy_server.train import TrainConfig, train

    eps = make_episodes(3, steps=50, cameras=("overhead", "gripper"), image_size=(36, 64))
    out = tmp_path_factory.mktemp("ckpt") / "tiny"
    return train(TrainConfig(data=eps, out=out, preset="tiny", steps=10, image_size=(36, 64), progress=False,
                             val_fraction=0.34, overrides={"chunk_size": 20}))


def test_a_killed_server_never_stops_the_world_and_a_restarted_one_is_asked_at_once(  # noqa: ANN201
    tmp_path, ckpt, free_port  # noqa: ANN001
):
    port = free_port()
    config = write_deployment(tmp_path / "d.toml", port=port, recorder_dir=None, checkpoint=ckpt,
                              pace="lockstep", operator="none", camera_fps=50, camera_size=(36, 64))
    with LiveDeployment(config, tmp_path / "services.log") as live:
        client = RigClient(f"tcp/127.0.0.1:{port}")
        try:
            client.wait_alive(["arm_driver", "camera", "policy"], live, timeout_s=180)
            client.events.put(EpisodeEvent(rig=RIG, event="start", episode="e1", task="pick_place",
                                           meta={"seed": 1, "mode": "autonomous"}))
            _wait(lambda: _counters(client).get("main.chunks_adopted", 0) > 3, 60, "chunks flowing")
            (pid,) = _server_pids(config, ckpt)
            os.kill(pid, signal.SIGKILL)
            _wait(lambda: not alive_now(client.session, keys.alive(RIG, "policy")), 10, "the token to go")
            t_sim, t_wall = client.sim_time_s(), time.monotonic()
            # the world runs on without its server (before: paused until lockstep_wait_s, 30 s)
            _wait(lambda: client.sim_time_s() > t_sim + 1.0, 10, "sim time to advance with no server")
            assert time.monotonic() - t_wall < 10
            c = _counters(client)
            assert c.get("sim.lockstep_server_gone", 0) + c.get("sim.lockstep_no_server", 0) >= 1, c
            assert c.get("main.watchdog_holds", 0) >= 1, c  # the arm held on the chunk watchdog
            adopted = c.get("main.chunks_adopted", 0)
            # the launcher restarts the server; once it is alive the world asks it at the next block
            _wait(lambda: alive_now(client.session, keys.alive(RIG, "policy")), 120, "the restarted server")
            t_back = time.monotonic()
            _wait(lambda: _counters(client).get("main.chunks_adopted", 0) > adopted, 15,
                  "chunks from the restarted server")
            assert time.monotonic() - t_back < 15  # not lockstep_wait_s later
            assert _counters(client).get("sim.lockstep_timeouts", 0) == 0
        finally:
            client.close()
