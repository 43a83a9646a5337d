"""`biact sim teleop`: scripted bilateral teleoperation in MuJoCo, in-process at 1 kHz (no Zenoh).

A scripted operator moves the leader through its hand; the follower moves only through the bilateral
controller. It is the arm driver's own rig and tick, run in this process (biact.experiments.sim_session). Each
episode is scored by stage (Pick #1 / Move #2 / Place #3) from the world state, by the driver's stage marks.
Optional outputs: an mp4 of a camera, PNG keyframes at the operator's phase changes, and the paper's "Effect
of Hardness" plot (steady grasp torque per object, grouped by hardness class).

    biact sim teleop --object foam_ball --episodes 20
    biact sim teleop --object all --episodes 3 --plot-hardness hardness.png
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import BiactError, ConfigError

log = logging.getLogger("biact.sim.teleop")

STAGE_LABELS = (("pick", "Pick #1"), ("move", "Move #2"), ("place", "Place #3"))
# contact force of each finger per N*m of gripper motor torque: the rack moves 0.02 m per motor rad and the
# motor pushes both fingers (sim.robots.omx GRIPPER_M_PER_RAD)
FINGER_N_PER_NM = 1.0 / (2 * 0.02)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="omx", choices=["omx"], help="robot model (default omx)")
    parser.add_argument("--task", default="pick_place", help="task name (default pick_place)")
    parser.add_argument("--object", default="foam_ball", metavar="NAME",
                        help="object name, a comma-separated list, or 'all' (the nine paper objects)")
    parser.add_argument("--episodes", type=int, default=1, metavar="N",
                        help="episodes per object (default 1)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="seed of the first episode; episode i uses seed+i")
    parser.add_argument("--config", default=None,
                        help="robot controller TOML (default: the robot's own, common/robots/<robot>.toml)")
    parser.add_argument("--max-s", type=float, default=14.0,
                        help="sim seconds before an episode is cut off")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--video", type=Path, metavar="PATH",
                     help="write an mp4 of every episode (MuJoCo offscreen render)")
    out.add_argument("--keyframes", type=Path, metavar="DIR",
                     help="write PNG keyframes at each phase change into DIR")
    parser.add_argument("--camera", default="side", help="camera for --video/--keyframes (default side)")
    parser.add_argument("--fps", type=int, default=30, help="video frame rate (default 30)")
    parser.add_argument("--plot-hardness", type=Path, metavar="PATH",
                        help="write the steady grasp torque per object, grouped by hardness (PNG)")


@dataclass
class EpisodeResult:
    object: str
    hardness: str
    seed: int
    stages: dict[str, bool]
    grasp_tau: float  # steady follower grasp torque (RFOB), N*m
    grasp_tau_true: float
    rfob_rms: float  # N*m
    rfob_peak: float  # N*m
    sim_s: float
    wall_s: float
    failure: str = ""
    extra: dict = field(default_factory=dict)
    physics: dict = field(default_factory=dict)  # grip force, slip, damage (sim.tasks.grasp_physics)

    @property
    def success(self) -> bool:
        return all(self.stages.get(k, False) for k, _ in STAGE_LABELS)


def _objects(arg: str) -> list[str]:
    from sim.objects import OBJECTS

    names = list(OBJECTS) if arg == "all" else [s.strip() for s in arg.split(",") if s.strip()]
    for n in names:
        if n not in OBJECTS:
            raise ConfigError("--object", "object", f"unknown object '{n}'", ", ".join(OBJECTS))
    return names


class _Frames:
    """Renders one camera of the world every `every` ticks, for video or keyframes."""

    def __init__(self, world: Any, camera: str, every: int) -> None:
        from sim.render import SceneRenderer

        self.world = world
        self.renderer = SceneRenderer(world.model)
        if camera not in self.renderer.cameras:
            raise ConfigError("--camera", "camera", f"unknown camera '{camera}'",
                              ", ".join(self.renderer.cameras))
        self.camera = camera
        self.every = every

    def __call__(self) -> dict[str, np.ndarray]:
        self.renderer.set_state(self.world.qpos)
        return {self.camera: self.renderer.render(self.camera).copy()}

    def close(self) -> None:
        self.renderer.close()


def run_object(obj_name: str, args: argparse.Namespace, on_episode, writer=None) -> list[EpisodeResult]:  # noqa: ANN001
    """All episodes of one object; on_episode(result) is called after each."""
    from biact.experiments.sim_session import SimSession, sim_rig_config
    from sim.tasks.metrics import rfob_error, steady_grasp_torque, true_grasp_torque

    session = SimSession(sim_rig_config(args.robot, args.task, pace="realtime"), object_name=obj_name,
                         robot=args.config)
    frames = None
    if args.video or args.keyframes:
        every = max(1, round(1000 / args.fps)) if args.video else 50
        frames = _Frames(session.world, args.camera, every)
    results = []
    try:
        for i in range(args.episodes):
            seed = args.seed + i
            run = session.teleop_episode(f"{obj_name}_seed{seed}", seed, max_s=args.max_s, record=True,
                                         true_torque=True, render=frames,
                                         frame_every=frames.every if frames else 0)
            ep = run.data
            rms, peak = rfob_error(ep)
            hardness = session.task.obj.hardness
            r = EpisodeResult(object=obj_name, hardness=hardness, seed=seed, stages=run.stages,
                              grasp_tau=steady_grasp_torque(ep), grasp_tau_true=true_grasp_torque(ep),
                              rfob_rms=rms, rfob_peak=peak, sim_s=run.sim_s, wall_s=run.wall_s,
                              failure=run.failure, physics=run.physics)
            if frames is not None:
                cam_frames = ep.frames.get(args.camera, [])
                if args.video and writer is not None:
                    writer.write(cam_frames, f"{obj_name} seed {seed}")
                if args.keyframes:
                    _write_keyframes(args.keyframes, obj_name, seed, cam_frames, ep.meta.get("phases", {}))
            results.append(r)
            on_episode(r)
    finally:
        if frames is not None:
            frames.close()
        session.close()
    return results


class _Video:
    """One mp4 for the whole run (cv2.VideoWriter), opened on the first frame."""

    def __init__(self, path: Path, fps: int) -> None:
        self.path, self.fps, self._w = path, fps, None

    def write(self, frames: list[tuple[int, np.ndarray]], label: str) -> None:
        import cv2

        for _, img in frames:
            if self._w is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                h, w = img.shape[:2]
                self._w = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
                if not self._w.isOpened():
                    raise BiactError(f"cannot open video writer for {self.path}")
            bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            cv2.putText(bgr, label, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
            self._w.write(bgr)

    def close(self) -> None:
        if self._w is not None:
            self._w.release()


def _write_keyframes(folder: Path, obj: str, seed: int, frames: list[tuple[int, np.ndarray]],
                     phases: dict[str, list[float]]) -> None:
    import cv2

    if not frames:
        return
    folder.mkdir(parents=True, exist_ok=True)
    times = np.array([t for t, _ in frames], dtype=np.float64) * 1e-9
    t_first = times[0]
    marks = [("start", 0.0)] + [(name, a) for name, (a, _b) in phases.items()]
    marks.append(("end", times[-1] - t_first))
    for k, (name, t) in enumerate(marks):
        i = int(np.argmin(np.abs(times - t_first - t)))
        path = folder / f"{obj}_seed{seed:03d}_{k:02d}_{name}.png"
        cv2.imwrite(str(path), cv2.cvtColor(frames[i][1], cv2.COLOR_RGB2BGR))


def _fmt_stage(ok: bool) -> str:
    return "yes" if ok else "no "


def summary_table(results: list[EpisodeResult]) -> str:
    """One row per object: success per stage (%), steady grasp torque (RFOB and true), the contact force on
    each finger it means, the RFOB's RMS error relative to the true peak, and from the grasp record the peak
    finger force, the slip along the fingers (medians) and how many episodes damaged the object."""
    rows = [("object", "hardness", "n", "Pick #1", "Move #2", "Place #3", "grasp N*m", "true N*m",
             "finger N", "RFOB err", "peak N", "slip mm", "damaged")]
    for obj in dict.fromkeys(r.object for r in results):
        rs = [r for r in results if r.object == obj]
        pct = [f"{100 * np.mean([r.stages.get(k, False) for r in rs]):.0f} %" for k, _ in STAGE_LABELS]
        g = [r.grasp_tau for r in rs if math.isfinite(r.grasp_tau)]
        gt = [r.grasp_tau_true for r in rs if math.isfinite(r.grasp_tau_true)]
        err = [r.rfob_rms / r.rfob_peak for r in rs if r.rfob_peak > 0 and math.isfinite(r.rfob_rms)]
        rows.append((obj, rs[0].hardness, str(len(rs)), *pct,
                     f"{np.median(g):.3f}" if g else "-", f"{np.median(gt):.3f}" if gt else "-",
                     f"{np.median(gt) * FINGER_N_PER_NM:.1f}" if gt else "-",
                     f"{100 * np.median(err):.1f} %" if err else "-", *_physics_cells(rs)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]

    def line(r: tuple[str, ...]) -> str:
        cells = zip(r, widths, strict=True)
        return "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(cells))

    lines = [line(r) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _physics_cells(rs: list[EpisodeResult]) -> tuple[str, str, str]:
    ph = [r.physics for r in rs if r.physics]
    if not ph:
        return "-", "-", "-"
    peak = np.median([float(p.get("peak_grip_force_n", 0.0)) for p in ph])
    slip = np.median([float(p.get("slip_mm", 0.0)) for p in ph])
    return f"{peak:.1f}", f"{slip:.1f}", str(sum(1 for p in ph if p.get("damage")))


def plot_hardness(results: list[EpisodeResult], path: Path) -> None:
    """Steady grasp torque of the follower's gripper per object, objects grouped by hardness (paper's Fig.
    "Effect of Hardness"): one dot per episode, a bar at the median."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim.objects import HARDNESS_CLASSES

    colors = dict(zip(HARDNESS_CLASSES, ("#4c9be8", "#5cc2a0", "#e8c14c", "#e8884c", "#d9534f"), strict=True))
    objs = sorted(dict.fromkeys(r.object for r in results),
                  key=lambda o: HARDNESS_CLASSES.index(next(r.hardness for r in results if r.object == o)))
    fig, ax = plt.subplots(figsize=(9, 4.2), dpi=110)
    for x, obj in enumerate(objs):
        rs = [r for r in results if r.object == obj and math.isfinite(r.grasp_tau)]
        if not rs:
            continue
        h = rs[0].hardness
        vals = [r.grasp_tau for r in rs]
        ax.bar(x, float(np.median(vals)), color=colors[h], alpha=0.7, label=h.replace("_", " "))
        xs = np.full(len(vals), x) + np.linspace(-0.15, 0.15, len(vals))
        ax.scatter(xs, vals, s=12, color="k", zorder=3)
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    ax.legend(uniq.values(), uniq.keys(), title="hardness", fontsize=8)
    ax.set_xticks(range(len(objs)), [o.replace("_", "\n") for o in objs], fontsize=8)
    ax.set_ylabel("steady grasp torque, follower joint5 [N·m]")
    ax.set_title("Effect of hardness: follower gripper torque while carrying (RFOB)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    if args.episodes < 1:
        raise ConfigError("--episodes", "episodes", f"must be >= 1, got {args.episodes}")
    objects = _objects(args.object)
    from sim.tasks import TASKS

    if args.task not in TASKS:
        raise ConfigError("--task", "task", f"unknown task '{args.task}'", ", ".join(TASKS))
    writer = _Video(args.video, args.fps) if args.video else None
    results: list[EpisodeResult] = []
    bar = tqdm(total=len(objects) * args.episodes, unit="ep", desc="teleop", dynamic_ncols=True)
    done = {"n": 0, "ok": 0}

    def on_episode(r: EpisodeResult) -> None:
        s = "  ".join(f"{label} {_fmt_stage(r.stages.get(k, False))}" for k, label in STAGE_LABELS)
        g = f"{r.grasp_tau:.3f}" if math.isfinite(r.grasp_tau) else "  -  "
        why = f"  ({r.failure})" if r.failure else ""
        tqdm.write(f"{r.object:18s} seed {r.seed:3d}: {s}  grasp {g} N*m  {r.sim_s:4.1f} s sim in "
                   f"{r.wall_s:4.1f} s{why}")
        done["n"] += 1
        done["ok"] += int(r.success)
        bar.update(1)
        bar.set_postfix(success=f"{done['ok']}/{done['n']}")

    try:
        for obj in objects:
            results.extend(run_object(obj, args, on_episode, writer))
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    print()
    print(summary_table(results))
    total = sum(r.success for r in results)
    print(f"\nsuccess (all three stages): {total}/{len(results)}; "
          f"{sum(r.sim_s for r in results):.1f} s simulated in {sum(r.wall_s for r in results):.1f} s")
    if args.video:
        print(f"video: {args.video}")
    if args.keyframes:
        print(f"keyframes: {args.keyframes}/")
    if args.plot_hardness:
        plot_hardness(results, args.plot_hardness)
        print(f"hardness plot: {args.plot_hardness}")
    return 0
