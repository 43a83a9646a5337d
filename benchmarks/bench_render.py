"""`biact bench render`: the cost of one camera image of the pick-and-place scene, with the offscreen buffer
at the model's default size and at exactly the image's size (sim.render.make_fast), side by side in
alternating rounds, and whether the two give the same pixels.

On a CPU renderer (EGL or OSMesa on a software rasterizer) a frame's cost grows with the offscreen buffer, not
only with the viewport that is drawn and read: the lockstep evaluation renders two cameras at every policy
step, so this is a large share of an evaluation's wall time.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from common.report import print_table

SIZES = "128x224,360x640"


def _renderer(model, width: int, height: int, exact: bool):  # noqa: ANN001, ANN202
    from sim.render import SceneRenderer

    if not exact:  # the buffer a model has before make_fast sized it to the image (at least 640x360 here)
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), 640, width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), 360, height)
    return SceneRenderer(model, width=width, height=height, exact_buffer=exact)


def measure(size: tuple[int, int], rounds: int, frames: int) -> dict[str, float]:
    """ms per image for each buffer (median over rounds) and the largest pixel difference between them."""
    from biact.experiments.sim_session import SimSession, sim_rig_config

    h, w = size
    cfg = sim_rig_config("omx", "pick_place", "main", rig="bench", pace="lockstep", operator="none")
    session = SimSession(cfg, object_name="foam_ball")
    model = session.world.model
    cams = ["overhead", "side"]
    times: dict[bool, list[float]] = {False: [], True: []}
    images: dict[bool, list[np.ndarray]] = {}
    renderers = {}
    for exact in (False, True):  # each context reads the buffer size once, when it is made
        renderers[exact] = _renderer(model, w, h, exact)
    rng = np.random.default_rng(0)
    q0 = session.world.qpos.copy()
    poses = [q0 + np.concatenate([rng.normal(0, 0.2, 5), np.zeros(len(q0) - 5)]) for _ in range(8)]
    out = np.empty((h, w, 3), np.uint8)
    for r in range(rounds):
        for exact in ((False, True) if r % 2 == 0 else (True, False)):
            rend = renderers[exact]
            t = time.perf_counter()
            for i in range(frames):
                rend.set_state(poses[i % len(poses)])
                for c in cams:
                    rend.render(c, out=out)
            times[exact].append((time.perf_counter() - t) / (frames * len(cams)) * 1e3)
    for exact in (False, True):
        rend = renderers[exact]
        rend.set_state(poses[1])
        images[exact] = [rend.render(c).copy() for c in cams]
        rend.close()
    session.close()
    diff = max(int(np.abs(a.astype(int) - b).max()) for a, b in zip(images[False], images[True], strict=True))
    return {"default": float(np.median(times[False])), "exact": float(np.median(times[True])), "diff": diff}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default=SIZES, metavar="HxW,...", help=f"image sizes (default {SIZES})")
    parser.add_argument("--rounds", type=int, default=6, help="alternating rounds per size (default 6)")
    parser.add_argument("--frames", type=int, default=50,
                        help="poses per round, two cameras each (default 50)")


def run(args: argparse.Namespace) -> int:
    sizes = []
    for s in args.sizes.split(","):
        try:
            h, w = (int(v) for v in s.lower().split("x"))
        except ValueError:
            raise SystemExit(f"--sizes: {s!r} is not HxW (e.g. 128x224)") from None
        sizes.append((h, w))
    rows = []
    for size in sizes:
        r = measure(size, args.rounds, args.frames)
        rows.append((f"{size[0]}x{size[1]}", f"{r['default']:.2f}", f"{r['exact']:.2f}",
                     f"{r['exact'] / r['default']:.2f}x", str(r["diff"])))
    print_table(f"ms per camera image, MUJOCO_GL={os.environ.get('MUJOCO_GL', '?')}, median of "
                f"{args.rounds} alternating rounds", ("image", "buffer 640x360+", "buffer = image", "ratio",
                                                      "max pixel difference"), rows)
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
