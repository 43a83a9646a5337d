"""The policy server in another process, over real Zenoh on loopback (free port, scouting off): it answers a
published observation (state block + frames) with a chunk of the right shape and time stamps, matching what
the in-process PolicyRunner computes for the same observation, and it rejects and counts a mismatched one."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from common import keys
from common.messages import ActionChunk, ArmSignals, CameraFrame, JointStateBlock
from common.transport import TypedPublisher, TypedSubscriber, alive_now, open_session, query_status
from policy_server.observation import ArmObservation, Observation
from policy_server.runner import PolicyRunner

RIG = "r1"
T0 = 5_000_000_000


def _block(
    t_ns: int, joints: list[str], pos: np.ndarray, vel: np.ndarray, tau: np.ndarray
) -> JointStateBlock:
    n, j = 10, len(joints)

    def sig(p, v, t):  # the same value in every sample of the block
        return ArmSignals(
            pos=np.tile(p, (n, 1)),
            vel=np.tile(v, (n, 1)),
            tau=np.tile(t, (n, 1)),
            i_cmd=np.zeros((n, j)),
            i_meas=np.zeros((n, j)),
        )

    return JointStateBlock(
        t_ns=t_ns,
        rig=RIG,
        arm="main",
        joints=joints,
        first_tick=t_ns // 1_000_000,
        n=n,
        dt_ns=1_000_000,
        mode="autonomous",
        leader=sig(pos, vel, tau),
        follower=sig(pos, vel, tau),
    )


@pytest.fixture
def server(tiny_ckpt, zenoh_cfg_factory):
    session = open_session(zenoh_cfg_factory(listen=True))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "policy_server.server",
            "--checkpoint",
            str(tiny_ckpt),
            "--rig",
            RIG,
            "--connect",
            zenoh_cfg_factory.endpoint,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # see conftest: no spinning threads
    try:
        deadline = time.monotonic() + 60
        while not alive_now(session, keys.alive(RIG, "policy"), timeout=0.5):
            assert proc.poll() is None, f"server exited: {proc.stdout.read()}"
            assert time.monotonic() < deadline, "server never declared liveliness"
            time.sleep(0.2)
        yield session, proc
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        session.close()


def test_server_answers_observation_and_rejects_mismatch(server, tiny_ckpt, episodes):
    session, proc = server
    ep = episodes[0]
    t = 12
    f = ep.follower[t].astype(np.float64)
    joints = [j.split("/", 1)[1] for j in ep.joints]
    top = np.ascontiguousarray(ep.images["top"][t])
    wrist = np.ascontiguousarray(ep.images["wrist"][t])
    ok, png = cv2.imencode(".png", cv2.cvtColor(wrist, cv2.COLOR_RGB2BGR))
    assert ok
    chunks = TypedSubscriber(session, keys.chunk(RIG, "main"), ActionChunk)
    state_pub = TypedPublisher(session, keys.state(RIG, "main"))
    cam_pubs = {c: TypedPublisher(session, keys.camera(RIG, c)) for c in ("top", "wrist")}

    got = None
    frame_t, state_t = [], []
    for i in range(300):  # repeat until the server's subscriptions are matched and it has answered
        ts = T0 + i * 10_000_000
        ft = ts + 4_000_000  # frames at sample 4 of the block: the server must pick that sample's time
        frame_t.append(ft)
        state_t.append(ts + 9_000_000)  # the block's last sample
        cam_pubs["top"].put(
            CameraFrame(
                t_ns=ft,
                rig=RIG,
                camera="top",
                encoding="raw_rgb8",
                width=top.shape[1],
                height=top.shape[0],
                data=top.tobytes(),
            )
        )
        cam_pubs["wrist"].put(
            CameraFrame(
                t_ns=ft,
                rig=RIG,
                camera="wrist",
                encoding="png",
                width=wrist.shape[1],
                height=wrist.shape[0],
                data=png.tobytes(),
            )
        )
        state_pub.put(_block(ts, joints, f[0], f[1], f[2]))
        item = chunks.recv(timeout=0.05)
        if item is not None:
            got = item[0]
            break
    assert got is not None, f"no chunk; server output: {proc.poll()}"
    k = 10
    assert got.ref.shape == (k, 3, 5)
    assert (
        got.joints == joints and got.fields == ["pos", "vel", "tau"] and got.rig == RIG and got.arm == "main"
    )
    # The observation time is the newest frame's, or the newest state sample's when a frame has already
    # arrived that is newer than every state sample (the next iteration's frames, published before its
    # block): min(newest frame, newest state), so a frame is never matched with a state from its future.
    assert got.obs_t_ns in frame_t or (got.obs_t_ns in state_t and got.obs_t_ns + 5_000_000 in frame_t), (
        "obs_t_ns must be the observation's time"
    )
    assert got.t0_ns == got.obs_t_ns + 10_000_000 and got.dt_ns == 10_000_000
    # the same observation in-process gives the same numbers (same checkpoint, same code path)
    runner = PolicyRunner(tiny_ckpt)
    local = runner.predict(
        Observation(got.obs_t_ns, {"main": ArmObservation(f[0], f[1], f[2])}, {"top": top, "wrist": wrist})
    )
    np.testing.assert_allclose(got.ref, local.ref["main"], rtol=1e-4, atol=1e-5)
    assert got.model == runner.model_id

    # a state block with the wrong joints is rejected, counted, and explained in status
    before = query_status(session, keys.status(RIG, "policy"))[0].counters["obs_rejected"]
    bad = [*joints[:-1], "extra"]
    for i in range(3):
        state_pub.put(_block(T0 + (400 + i) * 10_000_000, bad, f[0], f[1], f[2]))
    deadline = time.monotonic() + 10
    while True:
        st = query_status(session, keys.status(RIG, "policy"))[0]
        if st.counters["obs_rejected"] >= before + 3 or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert st.counters["obs_rejected"] == before + 3
    assert any("extra" in fault and "joints" in fault for fault in st.faults), st.faults
    assert st.counters["inferences"] >= 1 and st.state in ("ready", "serving")
    # the status names the inference engine that runs (the fastest installed one on this CPU)
    assert [k for k in st.stats if k.startswith("engine:")] == [f"engine:{runner.engine_mode}"], st.stats
    # ... and how it is set up to serve: the threads, the wake-up latency hold and the priority it runs at
    for setting in ("torch_threads", "decoder_threads", "wake_latency_us", "nice"):
        assert f"setting:{setting}" in st.stats, st.stats
    assert st.stats["setting:torch_threads"] >= 1 and st.stats["setting:decoder_threads"] >= 1
    assert st.stats["state_to_forward_ms_median"] <= st.stats["state_to_chunk_ms_median"]
    chunks.undeclare()


@pytest.mark.parametrize("decoders", [None, 0])
def test_one_server_batches_two_rigs(tiny_ckpt, episodes, zenoh_pair, wait_for, decoders):
    """Two rigs whose requests coincide are answered by ONE forward (step() publishes both chunks), with
    frames decoded on decoder threads (the default) or on the loop thread (decoders=0)."""
    from policy_server.serving import PolicyServer

    srv_session, rig_session = zenoh_pair
    runner = PolicyRunner(tiny_ckpt, warmup_batches=(1, 2))
    server = PolicyServer(runner, srv_session, ["ra", "rb"], decoders=decoders)
    # one decoder per camera stream (2 rigs x 2 cameras), up to the core count
    assert len(server._decoders) == (0 if decoders == 0 else min(4, os.cpu_count() or 1))
    server.start()
    ep = episodes[2]
    f = ep.follower[5].astype(np.float64)
    joints = [j.split("/", 1)[1] for j in ep.joints]
    got: dict[str, list] = {"ra": [], "rb": []}
    subs = [
        TypedSubscriber(
            rig_session, keys.chunk(r, "main"), ActionChunk, on_message=lambda m, k, r=r: got[r].append(m)
        )
        for r in got
    ]
    pubs = {}
    for r in got:
        pubs[r] = [TypedPublisher(rig_session, keys.camera(r, c)) for c in ("top", "wrist")]
        pubs[r].append(TypedPublisher(rig_session, keys.state(r, "main")))
    assert wait_for(lambda: all(p.matching for ps in pubs.values() for p in ps), timeout=10)
    for r, (top, wrist, state) in pubs.items():
        for pub, cam in ((top, "top"), (wrist, "wrist")):
            img = np.ascontiguousarray(ep.images[cam][5])
            pub.put(
                CameraFrame(
                    t_ns=T0,
                    rig=r,
                    camera=cam,
                    encoding="raw_rgb8",
                    width=img.shape[1],
                    height=img.shape[0],
                    data=img.tobytes(),
                )
            )
        blk = _block(T0, joints, f[0], f[1], f[2])
        blk.rig = r
        state.put(blk)
    assert wait_for(
        lambda: all(rs.counters["states"] == 1 and len(rs.window.frames) == 2 for rs in server.rigs.values()),
        timeout=10,
    )
    assert server.step() == 2  # both rigs in one batch
    assert wait_for(lambda: got["ra"] and got["rb"], timeout=5)
    # Same inputs, but rows of one batch may take different GEMM kernels (AVX-512 vs AVX2 tails), so the two
    # chunks agree to float32 rounding, not bit for bit.
    np.testing.assert_allclose(got["ra"][0].ref, got["rb"][0].ref, rtol=1e-5, atol=1e-5)
    assert got["ra"][0].obs_t_ns == T0 and got["rb"][0].rig == "rb"
    assert server.step() == 0  # nothing new: no second inference for the same observation
    for s in subs:
        s.undeclare()
    server.close()


def test_serve_reads_a_deployment_file():
    """`biact up` starts `biact serve --config DEPLOYMENT`: the [policy] table and the host's router."""
    import tomllib
    from pathlib import Path

    from common.errors import ConfigError
    from policy_server.server import from_deployment

    raw = tomllib.loads((Path(__file__).parents[2] / "deploy" / "sim.toml").read_text())
    raw["policy"]["checkpoint"] = "runs/ckpt"
    cfg = from_deployment(raw, "sim.toml")
    assert cfg.rigs == ["omx"] and cfg.device == "cpu" and str(cfg.checkpoint) == "runs/ckpt"
    assert cfg.wake_latency_us == 0  # the host's PM QoS hold (deploy/sim.toml)
    raw["hosts"]["local"]["wake_latency_us"] = -1
    assert from_deployment(raw, "sim.toml").wake_latency_us is None
    assert (
        cfg.transport.connect == [raw["zenoh"]["routers"]["local"]] and not cfg.transport.multicast_scouting
    )
    raw["policy"]["chekpoint"] = "typo"
    with pytest.raises(ConfigError, match="policy.chekpoint"):
        from_deployment(raw, "sim.toml")


def test_a_paused_rig_gets_its_newest_observation_answered(tiny_ckpt, episodes, zenoh_pair, wait_for):
    """A lockstep sim world pauses until a chunk answers its newest observation, although the last chunk still
    has rows left: when no state arrives for stall_ms the server answers anyway, once."""
    from policy_server.serving import PolicyServer

    srv_session, rig_session = zenoh_pair
    server = PolicyServer(PolicyRunner(tiny_ckpt), srv_session, [RIG], stall_ms=500.0)
    ep = episodes[0]
    f = ep.follower[8].astype(np.float64)
    joints = [j.split("/", 1)[1] for j in ep.joints]
    pubs = [TypedPublisher(rig_session, keys.camera(RIG, c)) for c in ("top", "wrist")]
    state = TypedPublisher(rig_session, keys.state(RIG, "main"))
    assert wait_for(lambda: state.matching and all(p.matching for p in pubs), timeout=10)

    def observe(t: int) -> None:
        n = server.rigs[RIG].counters["states"] + 1
        for pub, cam in zip(pubs, ("top", "wrist"), strict=True):
            img = np.ascontiguousarray(ep.images[cam][8])
            pub.put(
                CameraFrame(
                    t_ns=t + 4_000_000,
                    rig=RIG,
                    camera=cam,
                    encoding="raw_rgb8",
                    width=img.shape[1],
                    height=img.shape[0],
                    data=img.tobytes(),
                )
            )
        state.put(_block(t, joints, f[0], f[1], f[2]))
        assert wait_for(
            lambda: (
                server.rigs[RIG].counters["states"] == n
                and getattr(server.rigs[RIG].window.frames.get("wrist"), "t_ns", None) == t + 4_000_000
            ),
            timeout=10,
        )

    observe(T0)
    assert server.step() == 1  # the first observation is always answered
    observe(T0 + 10_000_000)  # 9.5 of 10 rows left: not due by the threshold rule
    assert server.step() == 0
    time.sleep(0.6)  # the rig's clock has stopped for longer than stall_ms
    assert server.step() == 1
    assert server.rigs[RIG].last_obs_t == T0 + 14_000_000
    assert server.step() == 0  # once per stall
    server.close()
