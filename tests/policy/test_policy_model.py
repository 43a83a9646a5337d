"""Bi-ACT and its baselines on CPU: overfitting a handful of (synthetic) episodes, checkpoint round trip and
tamper detection, resume, every variant sized from a bimanual robot, and observation checks."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from policy_server.checkpoint import CheckpointError, load_policy, read_config, save_checkpoint
from policy_server.configuration_biact import BiActConfig
from policy_server.observation import ArmObservation, Observation, ObservationError
from policy_server.runner import PolicyRunner
from policy_server.synthetic import make_episodes
from policy_server.train import TrainConfig, lr_factor, train
from policy_server.variants import VARIANTS, get_variant

IMAGE = (32, 56)


def _obs(ep, t: int) -> Observation:
    f = ep.follower[t]
    return Observation(
        int(ep.t_ns[t]),
        {"main": ArmObservation(f[0], f[1], f[2])},
        {c: ep.images[c][ep.frame_index[c][t]] for c in ep.images},
    )


def test_tiny_model_overfits_a_handful_of_episodes(tmp_path, episodes):
    out = train(
        TrainConfig(
            data=episodes,
            out=tmp_path / "ck",
            preset="tiny",
            steps=400,
            image_size=IMAGE,
            progress=False,
            val_fraction=0.0,
            val_every=100,
            overrides={"chunk_size": 10, "kl_weight": 1.0},
        )
    )
    hist = json.loads((out / "train_log.json").read_text())
    loss = [h["loss"] for h in hist if "loss" in h]
    l1 = [h["l1"] for h in hist if "l1" in h]
    assert np.mean(loss[:5]) / np.mean(loss[-10:]) >= 10.0
    assert np.mean(l1[:5]) / np.mean(l1[-10:]) >= 4.0
    assert (out / "loss_curve.png").stat().st_size > 1000
    runner = PolicyRunner(out)
    errs, pos_err = [], []
    for ep in episodes:
        scale = np.maximum(ep.leader.std(axis=0), 1e-2)  # per row and joint, over the episode
        for t in range(0, 39, 3):
            chunk = runner.predict(_obs(ep, t))
            target = ep.leader[t + 1 : t + 11]
            errs.append(np.abs(chunk.ref["main"] - target) / scale)
            pos_err.append(np.abs(chunk.ref["main"][:, 0] - target[:, 0]).mean())
    # tolerance: reconstructed chunks within 0.4 episode-std on average over rows (pos, vel, tau), and
    # joint angles within 0.05 rad on average (the reaches span ~0.8 rad)
    print(
        f"overfit: loss {np.mean(loss[:5]):.3g} -> {np.mean(loss[-10:]):.3g}, l1 {np.mean(l1[:5]):.3g} -> "
        f"{np.mean(l1[-10:]):.3g}, chunk error {np.mean(errs):.3f} std, angles {np.mean(pos_err):.4f} rad"
    )
    assert np.mean(errs) < 0.4, np.mean(errs, axis=(0, 2, 3))
    assert np.mean(pos_err) < 0.05


def test_save_load_round_trip_is_bit_identical(tmp_path, episodes, tiny_ckpt):
    policy, body = load_policy(tiny_ckpt)
    save_checkpoint(tmp_path / "again", policy, training=body["training"])
    again, _ = load_policy(tmp_path / "again")
    for (k, a), (_, b) in zip(policy.state_dict().items(), again.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    obs = _obs(episodes[1], 7)
    a = PolicyRunner(tiny_ckpt).predict(obs).ref["main"]
    b = PolicyRunner(tmp_path / "again").predict(obs).ref["main"]
    assert np.array_equal(a, b)
    assert body["robot"]["joints_per_arm"]["main"] == ["j1", "j2", "j3", "j4", "gripper"]
    assert body["robot"]["cameras"] == ["top", "wrist"] and body["variant"] == "biact"
    assert len(body["normalization"]["state"]["std"]) == 15 and body["software_version"]


def test_tampered_checkpoint_fails_clearly(tmp_path, tiny_ckpt):
    cfg_edit = shutil.copytree(tiny_ckpt, tmp_path / "cfg")
    body = json.loads((cfg_edit / "config.json").read_text())
    body["normalization"]["action"]["mean"][0] += 0.1
    (cfg_edit / "config.json").write_text(json.dumps(body))
    with pytest.raises(CheckpointError, match="config.json was edited"):
        load_policy(cfg_edit)

    w_edit = shutil.copytree(tiny_ckpt, tmp_path / "weights")
    raw = bytearray((w_edit / "model.safetensors").read_bytes())
    raw[-5] ^= 0x01  # one bit of one weight
    (w_edit / "model.safetensors").write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="weights were modified"):
        PolicyRunner(w_edit)
    read_config(tiny_ckpt)  # the original is untouched and still verifies


def test_resume_continues_from_the_train_state(tmp_path, episodes):
    kw = dict(
        data=episodes,
        out=tmp_path / "ck",
        preset="tiny",
        image_size=IMAGE,
        progress=False,
        val_fraction=0.34,
        val_every=3,
        overrides={"chunk_size": 5, "batch_size": 4},
    )
    train(TrainConfig(steps=3, **kw))
    train(TrainConfig(steps=6, resume=True, **kw))
    state = json.loads((tmp_path / "ck" / "train_state" / "state.json").read_text())
    assert state["step"] == 6
    assert [h["step"] for h in state["history"] if "loss" in h] == [1, 2, 3, 4, 5, 6]


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_sizes_from_a_bimanual_robot(variant):
    eps = make_episodes(1, arms=("left", "right"), joints_per_arm=7, steps=12, image_size=IMAGE)
    cfg = BiActConfig.tiny(variant=variant, image_size=IMAGE, chunk_size=4).with_robot(
        arms=eps[0].arms, joints=eps[0].joints, cameras=sorted(eps[0].images)
    )
    n_out = 3 * 14 if variant in ("biact", "lstm") else 14
    assert cfg.action_dim == n_out and len(cfg.joints_of("right")) == 7
    policy = get_variant(variant).load_class()(cfg)
    from policy_server.samples import ChunkDataset, to_torch
    from policy_server.sequences import SequenceStreams

    per_field = {f"l1_{f}" for f in cfg.out_fields}
    if get_variant(variant).recurrent:  # trained on windows of whole episodes (truncated BPTT)
        streams = SequenceStreams(eps, dataclasses.replace(cfg, seq_len=5), n_streams=1)
        batch = to_torch(streams.batch(next(streams.windows(0))), "cpu")
        per_field |= {"pos_err"}
    else:
        batch = to_torch(ChunkDataset(eps, cfg).batch([0, 5, 10]), "cpu")
    loss, parts = policy(batch)
    loss.backward()
    assert torch.isfinite(loss) and set(parts) == {"l1", "kl", "loss"} | per_field
    policy.eval()
    state = batch["state"].reshape(-1, cfg.state_dim)[:3]
    images = torch.zeros((3, len(cfg.cameras), *cfg.image_size, 3), dtype=torch.uint8)
    with torch.no_grad():
        out = policy.predict_chunk(state, images)
    assert out.shape == (3, 4, n_out)


def test_mismatched_observations_are_refused(tiny_ckpt, episodes):
    runner = PolicyRunner(tiny_ckpt)
    good = _obs(episodes[0], 3)
    assert runner.check(good) is None
    bad_joints = Observation(
        good.t_ns, {"main": ArmObservation(np.zeros(4), np.zeros(4), np.zeros(4))}, good.images
    )
    with pytest.raises(ObservationError, match="shape"):
        runner.predict(bad_joints)
    no_cam = Observation(good.t_ns, good.arms, {"top": good.images["top"]})
    assert "wrist" in runner.check(no_cam)
    square = Observation(good.t_ns, good.arms, {**good.images, "top": np.zeros((64, 64, 3), np.uint8)})
    assert "aspect" in runner.check(square)
    big = Observation(good.t_ns, good.arms, {c: np.zeros((360, 640, 3), np.uint8) for c in good.images})
    assert runner.predict(big).ref["main"].shape == (10, 3, 5)  # 640x360 frames are resized, not refused


def test_bf16_inference_is_close_to_fp32(tiny_ckpt, episodes):
    from policy_server.inference import cpu_bf16_supported

    fp32 = PolicyRunner(tiny_ckpt, mode="eager")
    bf16 = PolicyRunner(tiny_ckpt, mode="bf16")
    assert fp32.engine.mode == "eager"
    assert bf16.engine.mode == ("bf16" if cpu_bf16_supported() else "eager")
    if not cpu_bf16_supported():  # and it says so
        assert "bf16 off (no native bf16 on this CPU)" in bf16.engine.describe()
    obs = _obs(episodes[0], 20)
    a, b = fp32.predict(obs).ref["main"], bf16.predict(obs).ref["main"]
    scale = np.maximum(episodes[0].leader.std(axis=0), 1e-2)
    assert np.max(np.abs(a - b) / scale) < 0.1  # bf16 keeps ~3 significant digits


def test_tiny_preset_warms_up_then_decays_its_learning_rate(tmp_path, episodes):
    """The tiny preset once trained at a constant 1e-3 from step 0: on recorded pick-place episodes the
    post-norm transformer never recovered from its first steps (biact stalled at L1 ~0.6, angles no better
    than the mean; biact-noforce failed the same way with another seed). The loop must apply the warmup and
    the decay the preset asks for, step by step."""
    cfg = BiActConfig.tiny()
    assert cfg.lr_schedule == "cosine" and cfg.warmup_steps > 0
    total = 3 * cfg.warmup_steps
    f = [lr_factor(cfg, s, total) for s in range(total)]
    assert f[0] == pytest.approx(1 / cfg.warmup_steps)
    assert f[cfg.warmup_steps - 1] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(f[: cfg.warmup_steps - 1], f[1 : cfg.warmup_steps], strict=True))
    tail = f[cfg.warmup_steps :]
    assert all(a >= b for a, b in zip(tail, tail[1:], strict=False))
    assert tail[-1] == pytest.approx(cfg.lr_min_ratio)
    # the paper preset keeps ACT's constant rate
    assert {lr_factor(BiActConfig.paper(), s, 100) for s in range(100)} == {1.0}

    steps = 30
    out = train(
        TrainConfig(
            data=episodes,
            out=tmp_path / "ck",
            preset="tiny",
            steps=steps,
            image_size=IMAGE,
            progress=False,
            val_fraction=0.34,
            val_every=steps,
            overrides={"chunk_size": 10, "warmup_steps": 10},
        )
    )
    hist = json.loads((out / "train_log.json").read_text())
    lrs = [h["lr"] for h in hist if "lr" in h]
    assert len(lrs) == steps
    assert lrs[0] == pytest.approx(cfg.lr / 10) and max(lrs) == pytest.approx(cfg.lr)
    assert lrs[-1] == pytest.approx(cfg.lr * cfg.lr_min_ratio)
    # validation reports L1 per signal and the served policy's angle error, not only the mean over 3 x J
    val = [h for h in hist if "val_loss" in h][-1]
    assert {"val_l1_pos", "val_l1_vel", "val_l1_tau", "val_pos_err"} <= set(val)
    assert val["val_l1"] == pytest.approx(np.mean([val["val_l1_pos"], val["val_l1_vel"], val["val_l1_tau"]]))
    assert 0.0 < val["val_pos_err"] < 10.0


def test_frame_lag_augmentation_shows_older_frames_on_the_training_split_only():
    """augment=True: each camera's frame is the matched one or up to frame_lag_max frames older, drawn
    independently per camera, reproducibly per seed; augment=False (validation) always the matched one."""
    from policy_server.samples import ChunkDataset

    eps = make_episodes(1, steps=60, image_size=IMAGE)
    for cam in eps[0].images:  # frame i is filled with the value i: the sample shows which frame it used
        eps[0].images[cam] = np.repeat(np.arange(60, dtype=np.uint8), IMAGE[0] * IMAGE[1] * 3).reshape(
            60, *IMAGE, 3
        )
    cfg = BiActConfig.tiny(image_size=IMAGE, chunk_size=4, frame_lag_max=3).with_robot(
        arms=eps[0].arms, joints=eps[0].joints, cameras=sorted(eps[0].images)
    )
    assert len(cfg.cameras) == 2
    val = ChunkDataset(eps, cfg)
    # synthetic episodes match frame t to step t
    assert all((val.sample(t)["images"][:, 0, 0, 0] == t).all() for t in range(len(val)))
    shown = {t: [] for t in range(10, 50)}
    train_ds = ChunkDataset(eps, cfg, augment=True, seed=3)
    for _ in range(20):
        for t in shown:
            shown[t].append(train_ds.sample(t)["images"][:, 0, 0, 0].astype(int))
    lags = np.array([[t - f for f in shown[t]] for t in shown])  # [t, draw, camera]
    assert lags.min() == 0 and lags.max() == 3
    assert set(np.unique(lags)) == {0, 1, 2, 3}
    assert (lags[..., 0] != lags[..., 1]).mean() > 0.5  # the cameras lag independently
    again = ChunkDataset(eps, cfg, augment=True, seed=3)
    first = [again.sample(t)["images"][:, 0, 0, 0].astype(int) for t in shown]
    assert all((a == s[0]).all() for a, s in zip(first, shown.values(), strict=True))
    with pytest.raises(ValueError, match="frame_lag_max"):
        BiActConfig.tiny(frame_lag_max=-1)


def test_image_shift_translates_each_camera_on_the_training_split_only():
    """augment=True with image_shift_px s: each camera's image is the original translated by (dy, dx), each
    in [-s, s], drawn independently per camera and reproducibly per seed, the edge pixels repeated into the
    border; validation samples are the originals. Out-of-range and recurrent settings are refused."""
    from policy_server.samples import ChunkDataset

    s = 3
    eps = make_episodes(1, steps=30, image_size=IMAGE)
    h, w = IMAGE
    ys, xs = np.mgrid[0:h, 0:w]
    pattern = np.stack([ys, xs, np.zeros_like(ys)], axis=-1).astype(np.uint8)  # a pixel says where it was
    for cam in eps[0].images:
        eps[0].images[cam] = np.repeat(pattern[None], 30, axis=0)
    cfg = BiActConfig.tiny(image_size=IMAGE, chunk_size=4, image_shift_px=s).with_robot(
        arms=eps[0].arms, joints=eps[0].joints, cameras=sorted(eps[0].images)
    )
    val = ChunkDataset(eps, cfg)
    assert all((val.sample(t)["images"] == pattern).all() for t in range(5))
    train_ds = ChunkDataset(eps, cfg, augment=True, seed=1)
    shifts = []
    for t in range(len(train_ds)):
        imgs = train_ds.sample(t)["images"]
        per_cam = []
        for img in imgs:
            dy, dx = int(ys[s, s]) - int(img[s, s, 0]), int(xs[s, s]) - int(img[s, s, 1])
            want = pattern[np.clip(ys - dy, 0, h - 1), np.clip(xs - dx, 0, w - 1)]
            assert (img == want).all(), (dy, dx)
            per_cam.append((dy, dx))
        shifts.append(per_cam)
    d = np.array(shifts)  # [sample, camera, (dy, dx)]
    assert d.min() == -s and d.max() == s and set(np.unique(d)) == set(range(-s, s + 1))
    assert (d[:, 0] != d[:, 1]).any(axis=-1).mean() > 0.5  # the cameras shift independently
    one, two = ChunkDataset(eps, cfg, augment=True, seed=1), ChunkDataset(eps, cfg, augment=True, seed=1)
    assert all((one.sample(t)["images"] == two.sample(t)["images"]).all() for t in range(10))
    with pytest.raises(ValueError, match="image_shift_px"):
        BiActConfig.tiny(image_size=IMAGE, image_shift_px=min(IMAGE) // 4 + 1)
    with pytest.raises(ValueError, match="image_shift_px.*recurrent"):
        BiActConfig.tiny(variant="lstm", image_size=IMAGE, image_shift_px=2)


def _twin_policies(variant: str, *, trained_stats: bool = False, **changes):  # noqa: ANN202
    """(config, a tiny untrained BiActPolicy, the same weights under the config with `changes`, a batch of
    three samples with its latent noise drawn). trained_stats: normalizer stats other than (0, 1), as trained
    ones are, in both."""
    from policy_server.modeling_biact import BiActPolicy
    from policy_server.samples import ChunkDataset, to_torch

    eps = make_episodes(1, steps=20, image_size=IMAGE)
    base = BiActConfig.tiny(variant=variant, image_size=IMAGE, chunk_size=4).with_robot(
        arms=eps[0].arms, joints=eps[0].joints, cameras=sorted(eps[0].images))
    torch.manual_seed(0)
    plain = BiActPolicy(base, load_pretrained=False).eval()
    if trained_stats:
        g = torch.Generator().manual_seed(1)
        for norm in (plain.state_norm, plain.action_norm):
            norm.mean.copy_(torch.randn(norm.mean.shape, generator=g))
            norm.std.copy_(torch.rand(norm.std.shape, generator=g) + 0.5)
    other = BiActPolicy(dataclasses.replace(base, **changes), load_pretrained=False).eval()
    other.load_state_dict(plain.state_dict())
    batch = to_torch(ChunkDataset(eps, base).batch([0, 4, 8]), "cpu")
    batch["latent_noise"] = torch.randn(3, base.latent_dim)
    return base, plain, other, batch


def test_loss_weight_pos_weighs_the_angle_rows_of_the_l1_term_only():
    """loss_weight_pos w: the L1 term is (w * L1_pos + L1_vel + L1_tau) / 3 for the force model (1: the plain
    mean), the per-field parts and the KL unchanged, on the same weights, batch and latent noise; a
    position-only model's L1 is scaled by w. Impossible and recurrent settings are refused."""
    for variant, n_fields in (("biact", 3), ("biact-noforce", 1)):
        base, plain, heavy, batch = _twin_policies(variant, loss_weight_pos=3.0)
        with torch.no_grad():
            _, p1 = plain(batch)
            _, p3 = heavy(batch)
        others = sum(p1[f"l1_{f}"] for f in base.out_fields if f != "pos")
        assert p1["l1"] == pytest.approx(sum(p1[f"l1_{f}"] for f in base.out_fields) / n_fields, rel=1e-5)
        assert p3["l1"] == pytest.approx((3.0 * p1["l1_pos"] + others) / n_fields, rel=1e-5)
        assert p3["l1"] > p1["l1"] and p3["kl"] == pytest.approx(p1["kl"], rel=1e-6)
        assert all(p3[f"l1_{f}"] == pytest.approx(p1[f"l1_{f}"], rel=1e-6) for f in base.out_fields)
    for bad in (0.0, -1.0, 101.0):
        with pytest.raises(ValueError, match="loss_weight_pos"):
            BiActConfig.tiny(image_size=IMAGE, loss_weight_pos=bad)
    with pytest.raises(ValueError, match="loss_weight_pos.*recurrent"):
        BiActConfig.tiny(variant="lstm", image_size=IMAGE, loss_weight_pos=3.0)


def test_backbone_stride_16_doubles_the_token_grid_with_the_same_parameters(tmp_path, episodes):
    """backbone_stride 16 runs ResNet18's last stage at stride 1: the same parameters (ImageNet weights still
    copy in), a token grid twice as fine each way, and a checkpoint that loads back with it; an unknown
    stride is refused naming the field."""
    from policy_server.backbone import ResNet18

    x = torch.zeros(1, 3, 64, 112)
    coarse, fine = ResNet18(16), ResNet18(16, stride=16)
    assert coarse(x).shape[2:] == (2, 4) and fine(x).shape[2:] == (4, 7)
    assert [p.shape for p in coarse.parameters()] == [p.shape for p in fine.parameters()]
    cfg = BiActConfig.tiny(image_size=IMAGE, chunk_size=4, backbone_stride=16).with_robot(
        arms=episodes[0].arms, joints=episodes[0].joints, cameras=sorted(episodes[0].images))
    policy = get_variant("biact").load_class()(cfg)
    tokens, _ = policy.net.images(torch.zeros((1, len(cfg.cameras), *IMAGE, 3), dtype=torch.uint8))
    h, w = (-(-s // 16) for s in IMAGE)
    assert tokens.shape[1] == len(cfg.cameras) * h * w
    save_checkpoint(tmp_path / "ck", policy)
    assert read_config(tmp_path / "ck")["policy"]["backbone_stride"] == 16
    back, _ = load_policy(tmp_path / "ck")
    zeros = torch.zeros((1, len(cfg.cameras), *IMAGE, 3), dtype=torch.uint8)
    assert back.net.images(zeros)[0].shape == tokens.shape
    with pytest.raises(ValueError, match="backbone_stride=8: allowed 16, 32"):
        BiActConfig.tiny(backbone_stride=8)


def test_chunk_residual_predicts_every_row_as_a_correction_to_the_followers_state():
    """chunk_residual: on the same weights, every predicted row differs from the plain model's by the
    follower's (pos, vel, -tau) minus the actions' mean (the base the network corrects), in the exported
    predict_chunk and in the training loss; a network that outputs zeros then serves the follower's own state.
    The recurrent variant is refused (it has lstm_residual)."""
    from policy_server.layers import bilateral_guess

    for variant in ("biact", "biact-noforce"):
        base, plain, resid, batch = _twin_policies(variant, trained_stats=True, chunk_residual=True)
        with torch.no_grad():
            a = plain.predict_chunk(batch["state"], batch["images"])
            b = resid.predict_chunk(batch["state"], batch["images"])
            want = bilateral_guess(base, batch["state"]) - plain.action_norm.mean
            torch.testing.assert_close(b - a, want[:, None, :].expand_as(a), rtol=1e-4, atol=1e-4)
            _, p_plain = plain(batch)
            _, p_resid = resid(batch)
            assert p_resid["l1"] != pytest.approx(p_plain["l1"], rel=1e-3)  # the loss sees the same base
            for p in resid.net.head.parameters():
                p.zero_()
            served = resid.predict_chunk(batch["state"], batch["images"])
        follower = bilateral_guess(base, batch["state"])[:, None, :].expand_as(served)
        torch.testing.assert_close(served, follower, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="chunk_residual.*lstm_residual"):
        BiActConfig.tiny(variant="lstm", image_size=IMAGE, chunk_residual=True)
