"""The recurrent `lstm` baseline (Sakaino et al.'s bilateral IL): its hidden state carries across control
steps, is trained on whole episodes by truncated BPTT exactly as it is served, starts afresh at an episode
start (the one rule the server and eval share), and is served per rig over real Zenoh."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
import torch

from common import keys
from common.errors import ConfigError
from common.messages import ActionChunk, ArmSignals, CameraFrame, Command, EpisodeEvent, JointStateBlock
from common.transport import TypedPublisher, TypedSubscriber
from policy_server.observation import ArmObservation, Observation
from policy_server.recurrent import EpisodeBoundaries
from policy_server.runner import PolicyRunner
from policy_server.samples import to_torch
from policy_server.sequences import SequenceStreams

RIG = "r1"
T0 = 5_000_000_000
STEP = 10_000_000


def _obs(ep, t: int, t_ns: int | None = None) -> Observation:
    f = ep.follower[t]
    return Observation(int(ep.t_ns[t]) if t_ns is None else t_ns, {"main": ArmObservation(f[0], f[1], f[2])},
                       {c: ep.images[c][ep.frame_index[c][t]] for c in ("top", "wrist")})


def test_hidden_state_carries_across_steps_and_resets(lstm_ckpt, episodes):
    runner = PolicyRunner(lstm_ckpt)
    assert runner.recurrent and runner.cfg.chunk_size == 5
    ep_a, ep_b = episodes[0], episodes[1]
    probe = _obs(ep_a, 20)
    fresh = runner.predict(probe).ref["main"]
    # the same observation after two different histories gives two different answers
    runner.reset()
    for t in range(15):
        runner.predict(_obs(ep_a, t))
    after_a = runner.predict(probe).ref["main"]
    runner.reset()
    for t in range(15):
        runner.predict(_obs(ep_b, t))
    after_b = runner.predict(probe).ref["main"]
    assert np.abs(after_a - after_b).max() > 1e-3
    assert np.abs(after_a - fresh).max() > 1e-3
    # a reset forgets the history: the first step again, to float32 rounding
    runner.reset()
    np.testing.assert_allclose(runner.predict(probe).ref["main"], fresh, rtol=1e-5, atol=1e-6)
    # the chunk is the next step's prediction, held over the cushion (a zero-order hold)
    assert np.all(fresh == fresh[:1])
    # streams are independent: stepping one does not move the other
    runner.reset()
    one = runner.predict(probe, stream="a").ref["main"]
    runner.predict(_obs(ep_b, 3), stream="b")
    runner.predict(_obs(ep_b, 4), stream="b")
    runner.reset("a")
    np.testing.assert_allclose(runner.predict(probe, stream="a").ref["main"], one, rtol=1e-5, atol=1e-6)


def test_windows_with_carried_state_equal_one_pass_over_the_episode(lstm_ckpt, episodes):
    """TBPTT streaming is exact: the model run window by window with the carried state gives, step for step,
    what one uninterrupted pass gives, and that is what the runner serves step by step."""
    runner = PolicyRunner(lstm_ckpt)
    policy = runner.policy
    cfg = dataclasses.replace(policy.cfg, seq_len=7)
    ep = episodes[0]
    streams = SequenceStreams([ep], cfg, n_streams=1)
    assert streams.windows_in(0) == -(-(len(ep) - 1) // 7)
    preds, hidden = [], None
    with torch.no_grad():
        for w in streams.windows(0):
            b = to_torch(streams.batch(w), "cpu")
            assert bool(b["reset"][0, 0]) == (w.index == 0)  # the episode starts once, at its first step
            if hidden is not None:
                b["h0"], b["c0"] = hidden
            pred, hidden = policy.forward_window(b)
            preds.append(policy.action_norm.unnormalize(pred)[0, b["valid"][0]])
    windowed = torch.cat(preds).numpy()
    assert windowed.shape == (len(ep) - 1, policy.cfg.action_dim)
    runner.reset()
    served = np.stack([runner.predict(_obs(ep, t)).ref["main"][0].reshape(-1) for t in range(len(ep) - 1)])
    np.testing.assert_allclose(served, windowed, rtol=1e-4, atol=1e-4)


def test_streams_cover_every_step_once_and_mark_episode_starts(lstm_cfg, episodes):
    cfg = dataclasses.replace(lstm_cfg, seq_len=8)
    streams = SequenceStreams(episodes, cfg, n_streams=2, seed=3)
    seen = 0
    starts = 0
    for w in streams.windows(1):
        b = streams.batch(w)
        seen += int(b["valid"].sum())
        starts += int(b["reset"].sum())
        assert b["frames"].shape[0] <= b["frame_index"].size  # each distinct frame listed once
    assert seen == sum(len(e) - 1 for e in episodes)
    assert starts == len(episodes)
    assert streams.locate(streams.windows_in(0) + 1) == (1, 1)


def test_episode_boundaries_rule():
    b = EpisodeBoundaries()
    assert b.before_step(T0) == "first step"
    assert b.before_step(T0 + STEP) is None
    b.note(EpisodeEvent(rig=RIG, event="start", episode="e1", task="pick_place", meta={}))
    assert "e1" in b.before_step(T0 + 2 * STEP)
    b.note(EpisodeEvent(rig=RIG, event="mark", episode="e1", task="pick_place", meta={"stage": "pick"}))
    b.note(Command(rig=RIG, mode="hold"))
    assert b.before_step(T0 + 3 * STEP) is None  # marks and non-chunk modes leave the memory alone
    b.note(Command(rig=RIG, mode="autonomous"))
    assert "autonomous" in b.before_step(T0 + 4 * STEP)
    assert b.before_step(T0 + 7 * STEP) is None and b.counters["recurrent_skipped_steps"] == 2
    assert "back" in b.before_step(T0)
    assert "jumped" in b.before_step(T0 + 2_000_000_000)
    assert b.counters["recurrent_resets"] == 5


def test_serving_a_recurrent_checkpoint_needs_its_step_rate(lstm_ckpt):
    from policy_server.checkpoint import read_config
    from policy_server.server import ServeConfig

    meta = read_config(lstm_ckpt)
    assert meta["recurrent"] and meta["execution"]["replan_s"] == pytest.approx(0.01)
    assert ServeConfig(lstm_ckpt, [RIG]).schedule_for(meta).replan_s == pytest.approx(0.01)
    bad = ServeConfig(lstm_ckpt, [RIG], replan_s=0.1, schedule_source="deploy.toml: rigs.omx.chunks")
    with pytest.raises(ConfigError, match=r"rigs\.omx\.chunks.*replan_s.*0\.01"):
        bad.schedule_for(meta)


def _block(t_ns: int, joints: list[str], f: np.ndarray, rig: str = RIG) -> JointStateBlock:
    n, j = 10, len(joints)

    def sig():
        return ArmSignals(pos=np.tile(f[0], (n, 1)), vel=np.tile(f[1], (n, 1)), tau=np.tile(f[2], (n, 1)),
                          i_cmd=np.zeros((n, j)), i_meas=np.zeros((n, j)))

    return JointStateBlock(t_ns=t_ns, rig=rig, arm="main", joints=joints, first_tick=t_ns // 1_000_000, n=n,
                           dt_ns=1_000_000, mode="autonomous", leader=sig(), follower=sig())


def test_server_keeps_a_state_per_rig_and_resets_it_at_an_episode_start(lstm_ckpt, episodes, zenoh_pair,
                                                                         wait_for):
    """Over real Zenoh: each observation steps the rig's state once (the chunks equal the runner's step by
    step), and an EpisodeEvent start on the rig's episode key makes the next step start from zeros."""
    from policy_server.serving import PolicyServer

    srv_session, rig_session = zenoh_pair
    server = PolicyServer(PolicyRunner(lstm_ckpt), srv_session, [RIG], stall_ms=0.0)
    server.start()
    ep = episodes[1]
    joints = [j.split("/", 1)[1] for j in ep.joints]
    got: list[ActionChunk] = []
    sub = TypedSubscriber(rig_session, keys.chunk(RIG, "main"), ActionChunk,
                          on_message=lambda m, k: got.append(m))
    cams = {c: TypedPublisher(rig_session, keys.camera(RIG, c)) for c in ("top", "wrist")}
    state = TypedPublisher(rig_session, keys.state(RIG, "main"))
    events = TypedPublisher(rig_session, keys.episode(RIG))
    assert wait_for(lambda: state.matching and events.matching and all(p.matching for p in cams.values()),
                    timeout=10)

    def observe(t: int, i: int) -> np.ndarray:
        t_ns = T0 + i * STEP
        n = len(got)
        for c, pub in cams.items():
            img = np.ascontiguousarray(ep.images[c][ep.frame_index[c][t]])
            pub.put(CameraFrame(t_ns=t_ns + 9_000_000, rig=RIG, camera=c, encoding="raw_rgb8",
                                width=img.shape[1], height=img.shape[0], data=img.tobytes()))
        state.put(_block(t_ns, joints, ep.follower[t].astype(np.float64)))
        assert wait_for(lambda: server.rigs[RIG].window.now_ns() == t_ns + 9_000_000 and all(
            getattr(server.rigs[RIG].window.frames.get(c), "t_ns", 0) == t_ns + 9_000_000 for c in cams),
            timeout=10)
        assert server.step() == 1
        assert wait_for(lambda: len(got) == n + 1, timeout=5)
        return got[-1].ref

    reference = PolicyRunner(lstm_ckpt)
    served = [observe(t, t) for t in range(6)]
    expect = [reference.predict(_obs(ep, t, T0 + t * STEP + 9_000_000)).ref["main"] for t in range(6)]
    np.testing.assert_allclose(np.stack(served), np.stack(expect), rtol=1e-4, atol=1e-5)
    events.put(EpisodeEvent(rig=RIG, event="start", episode="next", task="pick_place", meta={}))
    assert wait_for(lambda: server.rigs[RIG].boundaries._pending is not None, timeout=5)
    reference.reset()
    first = observe(0, 6)
    np.testing.assert_allclose(first, reference.predict(_obs(ep, 0)).ref["main"], rtol=1e-4, atol=1e-5)
    st = server.rigs[RIG].boundaries.counters
    assert st["recurrent_resets"] == 2 and st["recurrent_skipped_steps"] == 0
    sub.undeclare()
    server.close()
    time.sleep(0.1)


def test_exported_step_serves_what_the_eager_step_serves(lstm_ckpt, episodes):
    """On a CPU the runner steps a recurrent checkpoint on ONNX Runtime with the hidden state as an input and
    an output; over an episode, two streams and a reset it serves what the eager step serves."""
    from policy_server import engines

    if not engines.available("onnxruntime"):
        pytest.skip("onnxruntime is not installed here")
    fast, eager = PolicyRunner(lstm_ckpt), PolicyRunner(lstm_ckpt, mode="eager")
    assert fast._step_engine is not None and eager._step_engine is None
    # what runs is what is reported, and the unused chunk graph is not exported beside the step
    assert (fast.engine_mode, eager.engine_mode) == ("onnxruntime-step", "eager-step")
    assert fast.engine.mode == "eager" and "recurrent step on onnxruntime" in fast.describe()
    ep_a, ep_b = episodes[0], episodes[1]
    worst = 0.0
    for t in range(30):
        if t == 20:  # a new episode on stream a only
            fast.reset("a")
            eager.reset("a")
        for stream, ep in (("a", ep_a), ("b", ep_b)):
            got = fast.predict(_obs(ep, t), stream=stream).ref["main"]
            want = eager.predict(_obs(ep, t), stream=stream).ref["main"]
            worst = max(worst, float(np.abs(got - want).max() / max(np.abs(want).max(), 1e-6)))
    assert worst < 1e-4, worst
    both = fast.predict_batch([_obs(ep_a, 30), _obs(ep_b, 30)], streams=["a", "b"])
    one = eager.predict_batch([_obs(ep_a, 30), _obs(ep_b, 30)], streams=["a", "b"])
    for g, w in zip(both, one, strict=True):
        np.testing.assert_allclose(g.ref["main"], w.ref["main"], rtol=1e-4, atol=1e-5)
