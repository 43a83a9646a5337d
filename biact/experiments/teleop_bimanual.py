"""`biact sim teleop --robot alpha --task T`: the two-handed scripted operator on ALPHA-alpha's two pairs,
through the arm driver's own rig and tick (biact.experiments.sim_session), scored by the task's stages from
world state. Prints one line per episode (stages, failure reason, the objects' peak grip forces, the cap's
torque), then the success per stage, and writes the results as JSON with --json.

    biact sim teleop --robot alpha --task put_cup_ball --episodes 20
    biact sim teleop --robot alpha --task all --episodes 20 --json results.json
    biact sim teleop --robot alpha --task open_cap --video open_cap.mp4 --camera side
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError

STAGE_LABELS: dict[str, tuple[str, ...]] = {
    "put_cup_ball": ("Pick #1", "Place cup, move ball #2", "Ball in cup #3"),
    "egg_handling": ("Pick #1", "Move #2", "Place #3"),
    "open_cap": ("Grasp #1", "Handover #2", "Open #3"),
}


def bimanual_tasks(arg: str) -> list[str]:
    from sim.tasks import BIMANUAL_TASKS

    names = list(BIMANUAL_TASKS) if arg == "all" else [s.strip() for s in arg.split(",") if s.strip()]
    for n in names:
        if n not in BIMANUAL_TASKS:
            raise ConfigError(
                "--task", "task", f"no ALPHA-alpha task {n!r}", ", ".join(BIMANUAL_TASKS) + ", all"
            )
    return names


@dataclass
class BimanualResult:
    task: str
    seed: int
    stages: dict[str, bool]
    success: bool
    failure: str
    sim_s: float
    wall_s: float
    physics: dict[str, Any] = field(default_factory=dict)


def forces(physics: dict[str, Any]) -> dict[str, float]:
    """The figures worth a glance: each object's peak finger force (N), the cap's peak torque (N*m)."""
    out = {}
    for k, v in physics.items():
        if k.endswith(".peak_grip_force_n") or k.startswith("cap."):
            try:
                out[k] = float(v)
            except (TypeError, ValueError):
                continue
    return out


def run_task(task: str, episodes: int, seed: int, max_s: float, robot_config: str | None, on_episode: Any,
             video: Any = None, camera: str = "side", fps: int = 30) -> list[BimanualResult]:
    """All episodes of one task; `video`: a biact.experiments.teleop._Video that every episode's frames of
    `camera` go to (None: nothing rendered)."""
    from biact.experiments.sim_session import SimSession, sim_rig_config
    from biact.experiments.teleop import _Frames

    session = SimSession(sim_rig_config("alpha", task, pace="realtime"), robot=robot_config)
    frames = _Frames(session.world, camera, max(1, round(1000 / fps))) if video is not None else None
    results = []
    try:
        for i in range(episodes):
            s = seed + i
            t0 = time.perf_counter()
            run = session.teleop_episode(f"{task}_seed{s}", s, max_s=max_s, record=frames is not None,
                                         render=frames, frame_every=frames.every if frames else 0)
            if frames is not None:
                video.write(run.data.frames.get(camera, []), f"{task} seed {s}")
            stages = {k: v for k, v in run.stages.items() if k != "failed"}
            r = BimanualResult(task, s, stages, run.success, run.failure, run.sim_s, time.perf_counter() - t0,
                               run.physics)
            results.append(r)
            on_episode(r)
    finally:
        if frames is not None:
            frames.close()
        session.close()
    return results


def summary(results: list[BimanualResult]) -> str:
    lines = []
    for task in dict.fromkeys(r.task for r in results):
        rs = [r for r in results if r.task == task]
        names = list(rs[0].stages)
        labels = STAGE_LABELS.get(task, tuple(names))
        cells = [
            f"{label} {sum(r.stages[n] for r in rs)}/{len(rs)}"
            for n, label in zip(names, labels, strict=False)
        ]
        lines.append(f"{task:14s} " + "  ".join(cells) + f"  success {sum(r.success for r in rs)}/{len(rs)}")
        fails = [f"seed {r.seed}: {r.failure or 'stages incomplete'}" for r in rs if not r.success]
        lines.extend(f"    {f}" for f in fails)
        peak = {}
        for r in rs:
            for k, v in forces(r.physics).items():
                peak.setdefault(k, []).append(v)
        if peak:
            lines.append(
                "    "
                + ", ".join(
                    f"{k} median {np.median(v):.2f} max {np.max(v):.2f}" for k, v in sorted(peak.items())
                )
            )
        starts = {}
        for r in rs:
            for k, v in r.physics.items():
                if k.startswith("start."):
                    starts.setdefault(k[6:], []).append(float(v))
        if starts:
            lines.append(
                "    start spread: "
                + ", ".join(f"{k} {min(v):+.3f}..{max(v):+.3f}" for k, v in sorted(starts.items()))
            )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    # the driver logs every mode change and episode; one line per episode here says what matters
    logging.getLogger("biact.arm_driver").setLevel(logging.WARNING)
    tasks = bimanual_tasks(args.task)
    results: list[BimanualResult] = []
    bar = tqdm(total=len(tasks) * args.episodes, unit="ep", desc="teleop alpha", dynamic_ncols=True)

    def on_episode(r: BimanualResult) -> None:
        st = "  ".join(f"{k} {'yes' if v else 'no '}" for k, v in r.stages.items())
        f = ", ".join(
            f"{k.split('.')[0]} {v:.1f}"
            for k, v in forces(r.physics).items()
            if k.endswith("peak_grip_force_n")
        )
        why = f"  ({r.failure})" if r.failure else ""
        tqdm.write(
            f"{r.task:13s} seed {r.seed:3d}: {st}  peak N: {f}  {r.sim_s:4.1f} s sim in "
            f"{r.wall_s:5.1f} s{why}"
        )
        bar.update(1)

    from biact.experiments.teleop import _Video

    writer = _Video(args.video, args.fps) if args.video else None
    t0 = time.perf_counter()
    try:
        for task in tasks:
            results.extend(run_task(task, args.episodes, args.seed, args.max_s, args.config, on_episode,
                                    writer, args.camera, args.fps))
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    print()
    print(summary(results))
    print(f"\n{sum(r.sim_s for r in results):.1f} s simulated in {time.perf_counter() - t0:.1f} s")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps([asdict(r) for r in results], indent=1, default=str))
        print(f"results: {args.json}")
    if args.video:
        print(f"video: {args.video}")
    return 0
