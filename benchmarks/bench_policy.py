"""`biact bench policy`: inference latency and training throughput of Bi-ACT (DESIGN.md 10).

Inference: latency at batch 1 of the `paper` preset (OpenMANIPULATOR-X sizes: 15 in, 100 x 15 out) with 2 and
4 cameras at 360x640, through the same InferenceEngine the server uses, from uint8 frames and a float state on
the host to the chunk on the host (preprocessing and copies included). On CPU: eager fp32, every installed
exported engine (onnxruntime, openvino, jit: policy_server/engines.py) and LeRobot's ACTPolicy (same size)
when `lerobot` is importable (README, "LeRobot beside biact"), called in turn round after round so that the
machine's load falls on each alike; each row gives the median, the interquartile range and the minimum, its
ratio to eager and to LeRobot, and its largest difference from eager. A last table gives the fp32 floor: the
forward's FLOPs at this machine's measured matmul rate. With --device cuda: eager fp32, bf16 autocast and bf16
+ CUDA graph (and torch.compile with --compile). Targets: >= 200 Hz on an H100 (the paper ran at 70 Hz); on
CPU the best engine <= 0.5x LeRobot's latency (issue 16).

Recurrent step (`lstm`, the paper's baseline, stepped at 100 Hz): one step with its hidden state carried, at
batch 1, eager against the ONNX Runtime export the runner uses on a CPU (engines.prepare_step), at the fast
preset's size (tiny, 2 cameras at 64x112) and the paper's (2 cameras at 360x640), in alternating rounds.

Training: samples/s of forward + backward + AdamW step for the tiny and paper presets on synthetic episodes
(policy_server.synthetic), bf16 autocast on CUDA, batch = the preset's.

    python -m benchmarks.bench_policy                # CPU, 8 rounds (a paper forward is ~0.4 s here)
    python -m benchmarks.bench_policy --device cuda  # GPU figures (benchmarks/gpu_check.sh)
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

import policy_server  # noqa: F401  (sets OMP_WAIT_POLICY before torch first loads)
from common.entry import hw_size, standalone_main
from common.report import print_table

log = logging.getLogger("bench_policy")


def _robot_cfg(preset: str, cameras: int, image: tuple[int, int], **over):
    from policy_server.configuration_biact import BiActConfig

    joints = [f"main/j{i}" for i in range(1, 5)] + ["main/gripper"]
    cfg = BiActConfig.from_preset(preset, image_size=image, pretrained_backbone=False, **over)
    return cfg.with_robot(arms=["main"], joints=joints, cameras=[f"cam{i}" for i in range(cameras)])


def _latency(engine, cfg, iters: int) -> tuple[float, float]:
    """(median ms, min ms) at batch 1 after one warm-up call (two for graphs: capture + first replay)."""
    rng = np.random.default_rng(0)
    state = rng.normal(size=(1, cfg.state_dim)).astype(np.float32)
    h, w = cfg.image_size
    images = rng.integers(0, 255, size=(1, len(cfg.cameras), h, w, 3), dtype=np.uint8)
    for _ in range(2 if engine.mode in ("graph", "compile") else 1):
        engine(state, images)
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        engine(state, images)
        times.append((time.perf_counter() - t) * 1e3)
    return float(np.median(times)), float(np.min(times))


def _calibrated_policy(cfg, seed: int = 0):  # noqa: ANN001, ANN202
    """The policy at cfg's size with seeded random weights and its frozen BN statistics set from random
    images (as training does before its first step), so activations and outputs have a trained model's
    scale and the engines' differences are measured against a meaningful magnitude."""
    import torch

    from policy_server.layers import images_to_input
    from policy_server.modeling_biact import BiActPolicy

    torch.manual_seed(seed)
    policy = BiActPolicy(cfg, load_pretrained=False).eval()
    h, w = cfg.image_size
    rng = np.random.default_rng(seed)
    imgs = torch.from_numpy(rng.integers(0, 256, size=(2, len(cfg.cameras), h, w, 3), dtype=np.uint8))
    it = policy.net.images
    policy.backbone.calibrate(images_to_input(imgs, it.img_mean, it.img_std))
    return policy


def _lerobot_act(cfg):  # noqa: ANN001, ANN202
    """LeRobot's ACTPolicy at the same size as cfg (state 15 -> 100 x 15, d 512, ff 3200, 4 enc / 1 dec,
    ResNet18 on each camera), as a callable on our numpy inputs that includes the uint8 -> float conversion;
    or the reason it is not importable here. Not a dependency: see README ("LeRobot beside biact")."""
    try:
        import torch
        from lerobot.configs.types import FeatureType, PolicyFeature
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy
    except Exception as exc:  # noqa: BLE001 - ImportError, or torchvision failing beside this torch
        return None, f"{type(exc).__name__}: {str(exc).splitlines()[0][:100]}"
    h, w = cfg.image_size
    cams = [f"observation.images.{c}" for c in cfg.cameras]
    feats = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(cfg.state_dim,))}
    feats.update({c: PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w)) for c in cams})
    acfg = ACTConfig(input_features=feats,
                     output_features={"action": PolicyFeature(type=FeatureType.ACTION,
                                                              shape=(cfg.action_dim,))},
                     chunk_size=cfg.chunk_size, n_action_steps=cfg.chunk_size, dim_model=cfg.d_model,
                     n_heads=cfg.n_heads, dim_feedforward=cfg.dim_feedforward,
                     n_encoder_layers=cfg.n_encoder_layers, n_decoder_layers=cfg.n_decoder_layers,
                     latent_dim=cfg.latent_dim, pretrained_backbone_weights=None, device="cpu")
    torch.manual_seed(0)
    act = ACTPolicy(acfg).eval()

    def run(state: np.ndarray, images: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            batch = {"observation.state": torch.from_numpy(state)}
            x = torch.from_numpy(images).permute(0, 1, 4, 2, 3).float().div_(255.0)
            for i, c in enumerate(cams):
                batch[c] = x[:, i]
            return act.predict_action_chunk(batch).numpy()

    n_params = sum(p.numel() for p in act.parameters()) / 1e6
    return run, f"LeRobot {_version('lerobot')} ACTPolicy, {n_params:.1f} M params"


def _version(pkg: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(pkg)
    except PackageNotFoundError:
        return "?"


def _forward_gflop(policy, state: np.ndarray, images: np.ndarray) -> float:  # noqa: ANN001
    """GFLOP of one eager forward (2 per multiply-add of every conv, matmul and attention), by torch's
    counter."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    # its module hooks fail under inference_mode and no_grad: count with gradients off on the weights instead
    frozen = [p for p in policy.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    try:
        with FlopCounterMode(display=False) as fc:
            policy.predict_chunk(torch.from_numpy(state), torch.from_numpy(images))
    finally:
        for p in frozen:
            p.requires_grad_(True)
    return fc.get_total_flops() / 1e9


def _matmul_gflops(n: int = 2048) -> float:
    """This machine's fp32 matmul rate right now (GFLOP/s, torch's threads): the ceiling for a dense fp32
    forward, which no engine can beat without doing less arithmetic (lower precision, Winograd)."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    t = time.perf_counter()
    torch.mm(a, b)
    return 2 * n**3 / (time.perf_counter() - t) / 1e9


def bench_inference_cpu(iters: int, cameras: list[int], image: tuple[int, int]) -> None:
    """Every CPU engine (eager, each installed exported engine, LeRobot's ACTPolicy when importable) on the
    same inputs, called in turn round after round so the machine's load falls on each alike."""
    import torch

    from policy_server import engines
    from policy_server.inference import InferenceEngine

    rows, floors = [], []
    for n_cam in cameras:
        cfg = _robot_cfg("paper", n_cam, image)
        policy = _calibrated_policy(cfg)
        n_params = sum(p.numel() for p in policy.parameters()) / 1e6
        rng = np.random.default_rng(1)
        state = rng.normal(size=(1, cfg.state_dim)).astype(np.float32)
        h, w = cfg.image_size
        images = rng.integers(0, 256, size=(1, n_cam, h, w, 3), dtype=np.uint8)
        runs: dict[str, tuple[object, str]] = {}
        eager = InferenceEngine(policy, "cpu", "eager")
        runs["eager"] = (eager, eager.describe())
        for name in engines.CPU_ORDER:
            t = time.perf_counter()
            e = InferenceEngine(policy, "cpu", name)
            if e.mode == name:
                runs[name] = (e, f"{e.describe()}; prepared in {time.perf_counter() - t:.0f} s")
            else:
                print(f"  {name}: not available ({'; '.join(e.fallbacks)})", flush=True)
        act, act_desc = _lerobot_act(cfg)
        if act is not None:
            runs["lerobot"] = (act, act_desc)
        else:
            print(f"  LeRobot ACTPolicy not importable ({act_desc}); comparing with our eager", flush=True)
        ref = eager(state, images)
        errs = {k: engines.max_relative_error(np.asarray(f(state, images)), ref) for k, (f, _) in runs.items()
                if k != "lerobot"}
        gflop = _forward_gflop(policy, state, images)
        times: dict[str, list[float]] = {k: [] for k in runs}
        rates = []
        for _ in range(iters):
            rates.append(_matmul_gflops())
            for k, (f, _) in runs.items():
                t = time.perf_counter()
                f(state, images)
                times[k].append((time.perf_counter() - t) * 1e3)
        floors.append((n_cam, gflop, float(np.median(rates)), float(np.max(rates))))
        base_name = "lerobot" if "lerobot" in runs else "eager"
        base = float(np.median(times[base_name]))
        for k, (_, desc) in runs.items():
            t = np.asarray(times[k])
            med, q1, q3 = np.median(t), np.percentile(t, 25), np.percentile(t, 75)
            rows.append([f"paper, {n_cam} cam {image[1]}x{image[0]}", k, f"{n_params:.1f}", iters,
                         f"{med:.1f}", f"{q1:.0f}-{q3:.0f}", f"{t.min():.1f}",
                         f"{med / float(np.median(times['eager'])):.2f}", f"{med / base:.2f}",
                         "-" if k == "lerobot" else f"{errs[k]:.1e}"])
            print(f"  {k}: {desc}", flush=True)
        print("  measured: " + " | ".join(str(c) for c in rows[-1]), flush=True)
    print_table(
        f"Bi-ACT inference at batch 1 on the CPU, preprocessing included (torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; each round calls every engine once; target: best <= 0.50 x "
        "the LeRobot column, or x eager where LeRobot is not importable)",
        ["model", "engine", "M params", "rounds", "median ms", "p25-p75 ms", "min ms", "x eager",
         "x LeRobot (or eager)", "max err / scale"],
        rows,
    )
    print_table(
        "The fp32 floor: one forward's arithmetic at this machine's fp32 matmul rate, measured in the same "
        "rounds (2048^3 torch.mm; the best round is the least disturbed)",
        ["cameras", "GFLOP per forward", "matmul GFLOP/s median / best", "floor ms at the best rate"],
        [[n, f"{g:.1f}", f"{med:.0f} / {best:.0f}", f"{g / best * 1e3:.0f}"] for n, g, med, best in floors],
    )


def bench_recurrent_step(iters: int) -> None:
    """The lstm variant's step, eager vs exported, in alternating rounds (module docstring)."""
    import torch

    from policy_server import engines
    from policy_server.layers import images_to_input
    from policy_server.variants import get_variant

    rows = []
    for preset, image in (("tiny", (64, 112)), ("paper", (360, 640))):
        cfg = _robot_cfg(preset, 2, image, variant="lstm", chunk_size=5)
        torch.manual_seed(0)
        policy = get_variant("lstm").load_class()(cfg).eval()
        rng = np.random.default_rng(0)
        imgs = rng.integers(0, 256, size=(2, 2, *image, 3), dtype=np.uint8)
        policy.backbone_.calibrate(images_to_input(torch.from_numpy(imgs), policy.img_mean, policy.img_std))
        try:
            step = engines.prepare_step(policy)
        except Exception as exc:  # noqa: BLE001 - a benchmark reports what it cannot run
            print(f"  {preset}: onnxruntime step not available ({type(exc).__name__}: {exc})", flush=True)
            continue
        state = rng.normal(size=(1, cfg.state_dim)).astype(np.float32)
        im = imgs[:1]
        h, c = step.zero_state(1)
        s_t, im_t, hid = torch.from_numpy(state), torch.from_numpy(im), None
        times: dict[str, list[float]] = {"eager": [], "onnxruntime": []}
        with torch.inference_mode():
            for k in range(iters + 1):
                t = time.perf_counter()
                _, hid = policy.predict_step(s_t, im_t, hid)
                t1 = time.perf_counter()
                _, h, c = step(state, im, h, c)
                t2 = time.perf_counter()
                if k:  # the first round warms both up
                    times["eager"].append((t1 - t) * 1e3)
                    times["onnxruntime"].append((t2 - t1) * 1e3)
        base = float(np.median(times["eager"]))
        for name, t in times.items():
            med = float(np.median(t))
            rows.append([f"lstm {preset}, 2 cam {image[1]}x{image[0]}", name, iters, f"{med:.2f}",
                         f"{np.percentile(t, 25):.2f}-{np.percentile(t, 75):.2f}", f"{min(t):.2f}",
                         f"{med / base:.2f}", "-" if name == "eager" else f"{step.check_error:.1e}"])
    print_table(
        f"Recurrent step at batch 1 with the hidden state carried (torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; alternating rounds; a 100 Hz policy has 10 ms per step)",
        ["model", "engine", "rounds", "median ms", "p25-p75 ms", "min ms", "x eager", "max err / scale"],
        rows,
    )


def bench_inference(
    device: str, iters: int, cameras: list[int], image: tuple[int, int], compile_: bool
) -> None:
    import torch

    from policy_server.inference import InferenceEngine
    from policy_server.modeling_biact import BiActPolicy

    if device == "cpu":
        bench_inference_cpu(iters, cameras, image)
        return
    modes = ["eager", "bf16", "graph"] + (["compile"] if compile_ else [])
    rows = []
    for n_cam in cameras:
        cfg = _robot_cfg("paper", n_cam, image)
        torch.manual_seed(0)
        policy = BiActPolicy(cfg, load_pretrained=False)
        n_params = sum(p.numel() for p in policy.parameters()) / 1e6
        base = None
        for mode in modes:
            engine = InferenceEngine(policy, device, mode)
            med, best = _latency(engine, cfg, iters)
            base = base or med
            rows.append(
                [
                    f"paper, {n_cam} cam {image[1]}x{image[0]}",
                    engine.describe(),
                    f"{n_params:.1f}",
                    iters,
                    f"{med:.2f}",
                    f"{best:.2f}",
                    f"{1e3 / med:.1f}",
                    f"{base / med:.2f}x",
                ]
            )
            print("  measured: " + " | ".join(str(c) for c in rows[-1]), flush=True)
    print_table(
        f"Bi-ACT inference at batch 1 (torch {torch.__version__}, {torch.get_num_threads()} threads)",
        ["model", "mode", "M params", "iters", "median ms", "min ms", "Hz", "vs eager"],
        rows,
    )


def _train_step(policy, opt, ds, cfg, rng, device: str) -> None:
    import torch

    from policy_server.samples import to_torch

    idx = rng.choice(len(ds), size=cfg.batch_size, replace=len(ds) < cfg.batch_size)
    batch = to_torch(ds.batch(idx), device)
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.startswith("cuda")):
        loss, _ = policy(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def bench_training(device: str, presets: list[str], steps: int, n_cam: int) -> None:
    import torch

    from policy_server.samples import ChunkDataset
    from policy_server.synthetic import make_episodes
    from policy_server.train import make_optimizer
    from policy_server.variants import get_variant

    rows = []
    for preset in presets:
        from policy_server.configuration_biact import BiActConfig

        image = BiActConfig.from_preset(preset).image_size
        cfg = _robot_cfg(preset, n_cam, image)
        eps = make_episodes(2, steps=cfg.chunk_size + 20, cameras=tuple(cfg.cameras), image_size=image)
        ds = ChunkDataset(eps, cfg)
        torch.manual_seed(0)
        policy = get_variant(cfg.variant).load_class()(cfg, load_pretrained=False).to(device).train()
        opt = make_optimizer(policy)  # the same optimizer as `biact train`
        rng = np.random.default_rng(0)
        cuda = device.startswith("cuda")

        _train_step(policy, opt, ds, cfg, rng, device)  # warm-up
        if cuda:
            torch.cuda.synchronize()
        t = time.perf_counter()
        for _ in range(steps):
            _train_step(policy, opt, ds, cfg, rng, device)
        if cuda:
            torch.cuda.synchronize()
        dt = time.perf_counter() - t
        rows.append(
            [
                f"{preset}, {n_cam} cam {image[1]}x{image[0]}",
                device,
                cfg.batch_size,
                steps,
                f"{dt / steps * 1e3:.0f}",
                f"{steps * cfg.batch_size / dt:.1f}",
            ]
        )
        print("  measured: " + " | ".join(str(c) for c in rows[-1]), flush=True)
    print_table(
        "Bi-ACT training (forward + backward + AdamW, synthetic episodes)",
        ["model", "device", "batch", "steps", "ms/step", "samples/s"],
        rows,
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument(
        "--iters", type=int, help="timed rounds (CPU: each calls every engine once; default 8) or forwards "
        "per mode (CUDA; default 200)"
    )
    p.add_argument("--cameras", type=int, nargs="+", default=[2, 4], help="camera counts (default 2 4)")
    p.add_argument(
        "--image-size", type=hw_size, default=(360, 640), help="HxW for inference (default 360x640)"
    )
    p.add_argument("--compile", action="store_true", help="also time torch.compile (slow to build)")
    p.add_argument(
        "--train-steps", type=int, help="timed training steps per preset (default: 2 CPU, 20 CUDA)"
    )
    p.add_argument(
        "--train-presets", nargs="*", default=["tiny", "paper"], help="presets for training throughput"
    )
    p.add_argument("--threads", type=int, help="torch intra-op threads on CPU (default: torch's)")
    p.add_argument("--skip-inference", action="store_true")
    p.add_argument("--skip-training", action="store_true")
    p.add_argument("--skip-recurrent", action="store_true", help="skip the lstm step (CPU only)")


def run(args: argparse.Namespace) -> int:
    import torch

    from common.errors import BiactError

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise BiactError(f"--device {args.device}: CUDA is not available")
    cuda = args.device.startswith("cuda")
    if args.threads:
        torch.set_num_threads(args.threads)
    if cuda:
        print(f"device: {torch.cuda.get_device_name()}", flush=True)
    else:
        print("note: CPU figures on a shared VM are noisy; medians are quoted", flush=True)
    if not args.skip_inference:
        bench_inference(
            args.device, args.iters or (200 if cuda else 8), args.cameras, args.image_size, args.compile
        )
    if not cuda and not args.skip_recurrent:
        bench_recurrent_step(args.iters or 50)
    if not args.skip_training and args.train_presets:
        bench_training(args.device, args.train_presets, args.train_steps or (20 if cuda else 2), 2)
    return 0


def main(argv: list[str] | None = None) -> int:
    return standalone_main(
        "python -m benchmarks.bench_policy", __doc__, add_arguments, run, argv, level=logging.WARNING
    )


if __name__ == "__main__":
    raise SystemExit(main())
