"""`biact experiment window`: the force-window map. For every object, how wrong may a policy's gripper width
be before the pick-and-place fails, under position-only and under bilateral execution?

For each object and seed the scripted operator first teleoperates the episode (sim.operators, through the
bilateral loop, feeling the grip). Its leader trajectory is then served as chunks, the perfect policy, except
for the gripper: while the hand holds the object its commanded angle is that of a width `object width +
offset` (closing and opening blend into and out of it the way the operator's hand did). The object's width is
the finger opening at which both fingers first touched it in that demonstration: what its size means to this
gripper (the pads are a groove of two capsules, so a 40 mm ball is touched with the pads' planes about 38 mm
apart; a fluted or oval object's width depends on its yaw). Offsets run from -3 to +3 mm; each point runs
twice through the in-process evaluation path (biact.experiments.evaluate: EvalRig, the arm driver's own tick,
lockstep):
- position: fields ["pos"], the position-only law a position policy gets (Bi-ACT without force);
- bilateral: fields [pos, vel, tau] with the demonstration's torque, the bilateral follower law (Bi-ACT).
Success is all three stages; a failure keeps its cause (broken, crushed, slipped, dropped, timeout). The map
is the ceiling against which policy results are read: no policy does better than its own width error allows.

    biact experiment window                    # all nine objects, -3..+3 mm, 10 seeds, both laws
    biact experiment window --objects table_tennis_ball,canele --seeds 2 --jobs 2

Results are written as they come (DIR/window.jsonl, one line per object and seed), so a stopped run resumes
where it was; then DIR/window.json, DIR/window.png and the tables on the terminal.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from biact.experiments.unimanual.presets import PROTOCOL_START_JITTER
from common.errors import ConfigError
from sim.tasks.pick_place import PICK_HALF, START_JITTER, start_jitter_from

OFFSETS_MM = (-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0)
MODES = ("position", "bilateral")
FIRST_SEED = 2000  # the test seeds of the unimanual protocol: start states no demonstration was recorded on
ARM = "main"
PICK_GRACE_S = 0.5  # s past the demonstration's lift by which the object must be up
PLACE_GRACE_S = 1.0  # s past the demonstration's end by which it must rest in the place area
GRIPPER = -1  # the gripper's column in the joint order


@dataclass
class WindowPoint:
    object: str
    seed: int
    mode: str
    offset_mm: float
    success: bool
    stages: dict[str, bool]
    failure: str
    cause: str  # "" | broken | crushed | dropped | slipped | timeout | demo failed | other
    physics: dict[str, Any]
    sim_s: float
    demo_success: bool
    # the object's start spread per axis; a journal line written before the spread was recorded ran with the
    # task's default, which is what the default says
    start_jitter_m: float = START_JITTER


def touch_angle(demo: Any) -> float:
    """The follower's gripper angle (motor rad) when both fingers first touched the object in `demo`."""
    t = float(demo.meta.get("physics", {}).get("first_touch_s", -1.0))
    if t < 0.0:
        raise ValueError(f"{demo.meta.get('object')} seed {demo.meta.get('seed')}: the fingers never touched")
    k = min(int(round(t / 1e-3)), demo.n_ticks - 1)
    return float(demo.follower["pos"][k, GRIPPER])


def commanded_width_episode(demo: Any, offset_m: float) -> Any:
    """The demonstration with the leader's gripper commanded `offset_m` wider than the touch width (negative:
    narrower) while the hand holds the object (see hold_gripper_at)."""
    from sim.operators.pick_place import GRIPPER_M_PER_RAD

    # each finger moves half the offset
    return hold_gripper_at(demo, touch_angle(demo) + 0.5 * offset_m / GRIPPER_M_PER_RAD)


def hold_gripper_at(demo: Any, angle: float, torque: float | None = None) -> Any:
    """The demonstration with the leader's gripper commanded to `angle` (motor rad) while the hand holds the
    object: exactly that angle between the end of the closing and the start of the release; while closing
    and opening, a blend from the recorded angle by how far the hand had closed, so the fingers move as the
    operator's did. Velocity follows the new angle. The torque row is the demonstration's, or, with
    `torque`, that leader torque (N*m; the squeeze a policy learned elsewhere) blended in the same way."""
    w = _grip_weight(demo)
    g = demo.leader["pos"][:, GRIPPER]
    cmd = (1.0 - w) * g + w * angle
    leader = {k: v.copy() for k, v in demo.leader.items()}
    leader["pos"][:, GRIPPER] = cmd
    leader["vel"][:, GRIPPER] = np.gradient(cmd, 1e-3)
    if torque is not None:
        tau = leader["tau"][:, GRIPPER]
        leader["tau"][:, GRIPPER] = (1.0 - w) * tau + w * torque
    return dataclasses.replace(demo, leader=leader)


def held_torque(demo: Any) -> float:
    """The leader's gripper torque while the hand held the object (median): the squeeze a policy learns."""
    w = _grip_weight(demo)
    return float(np.median(demo.leader["tau"][w >= 1.0, GRIPPER]))


def _grip_weight(demo: Any) -> np.ndarray:
    """Per tick, how far the operator's hand had closed on the object: 0 open, 1 holding (from the end of the
    closing to the start of the release)."""
    g = demo.leader["pos"][:, GRIPPER]
    phases = demo.meta.get("phases", {})
    t = np.arange(len(g)) * 1e-3
    hold_from = phases["close"][1] if "close" in phases else math.inf
    hold_to = phases["release"][0] if "release" in phases else math.inf
    closing = t < hold_from
    g_open = float(g[closing].max()) if closing.any() else float(g.max())
    hold = (t >= hold_from) & (t < hold_to)
    g_stop = float(np.median(g[hold])) if hold.any() else float(g.min())
    span = max(g_open - g_stop, 1e-6)
    w = np.clip((g_open - g) / span, 0.0, 1.0)
    w[hold] = 1.0
    return w


def failure_cause(success: bool, failure: str, stages: dict[str, bool]) -> str:
    """One word for why a point failed, for the summary."""
    if success:
        return ""
    f = failure.lower()
    for word in ("broken", "crushed"):
        if f.startswith(word):
            return word
    if "dropped" in f or "fell" in f:
        return "dropped"
    if "not picked up" in f:
        return "slipped"
    if "timeout" in f:
        return "slipped" if not stages.get("pick") else "timeout"
    return "other"


def run_unit(obj: str, seed: int, offsets: Sequence[float], modes: Sequence[str],
             start_jitter_m: float = PROTOCOL_START_JITTER) -> list[WindowPoint]:
    """Every (mode, offset) point of one object and seed, on one rig: the demonstration, then its replays
    (the object's start drawn within start_jitter_m per axis, as the unimanual experiment's)."""
    from biact.experiments.evaluate import EvalRig, ReplayPolicy, teleop_episode
    from biact.experiments.sim_session import AUTONOMOUS_SETTLE_S

    logging.getLogger("biact.arm_driver").setLevel(logging.WARNING)
    demo, demo_stages = teleop_episode("pick_place", obj, seed, ARM, start_jitter_m=start_jitter_m)
    demo_ok = all(demo_stages.get(k) for k in ("pick", "move", "place"))
    if float(demo.meta.get("physics", {}).get("first_touch_s", -1.0)) < 0.0:  # no width to offset from
        return [WindowPoint(object=obj, seed=seed, mode=m, offset_mm=float(o), success=False, stages={},
                            failure="the demonstration never touched the object", cause="demo failed",
                            physics={}, sim_s=0.0, demo_success=False, start_jitter_m=start_jitter_m)
                for m in modes for o in offsets]
    rig = EvalRig("pick_place", obj, ARM)  # the same robot (sensing, unit) as the demonstration's world
    lift = demo.meta.get("phases", {}).get("lift")
    # the task's clock starts at the reset, the replay's when the arm goes autonomous after the settle
    rig.session.task.pick_deadline_s = lift[1] + AUTONOMOUS_SETTLE_S + PICK_GRACE_S if lift else None
    out = []
    try:
        for mode in modes:
            for off in offsets:
                ep = commanded_width_episode(demo, off * 1e-3)
                pol = ReplayPolicy(ep, ARM, pos_only=mode == "position")
                r = rig.run_episode(pol, seed, label=f"{mode} {off:+g} mm",
                                    max_s=demo.duration_s + PLACE_GRACE_S, start_jitter_m=start_jitter_m)
                out.append(WindowPoint(object=obj, seed=seed, mode=mode, offset_mm=float(off),
                                       success=r.success, stages=r.stages, failure=r.failure,
                                       cause=failure_cause(r.success, r.failure, r.stages),
                                       physics=r.physics, sim_s=r.sim_s, demo_success=demo_ok,
                                       start_jitter_m=start_jitter_m))
    finally:
        rig.close()
    return out


# ------------------------------------------------------------------------------------------ many units


def _load(path: Path) -> list[WindowPoint]:
    """The journal's points; where a point was run twice (a unit re-run with other offsets), the last."""
    points: dict[tuple[str, int, str, float], WindowPoint] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                for raw in json.loads(line):
                    p = WindowPoint(**raw)
                    points[(p.object, p.seed, p.mode, p.offset_mm)] = p
    return list(points.values())


def sweep(objects: Sequence[str], seeds: Sequence[int], offsets: Sequence[float], modes: Sequence[str],
          out: Path, jobs: int = 1, progress: bool = True,
          start_jitter_m: float = PROTOCOL_START_JITTER) -> list[WindowPoint]:
    """Run every (object, seed) unit not already in out/window.jsonl at this start spread; return all
    points (of this spread: a journal's points of another are kept in it but neither reused nor returned)."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    journal = out / "window.jsonl"
    wanted = {(m, float(o)) for m in modes for o in offsets}
    points = [p for p in _load(journal)
              if p.object in objects and p.seed in seeds and (p.mode, p.offset_mm) in wanted
              and math.isclose(p.start_jitter_m, start_jitter_m, abs_tol=1e-9)]
    have: dict[tuple[str, int], set] = {}
    for p in points:
        have.setdefault((p.object, p.seed), set()).add((p.mode, p.offset_mm))
    done = {u for u, got in have.items() if got >= wanted}
    points = [p for p in points if (p.object, p.seed) in done]  # a unit is kept whole or run again
    units = [(o, s) for o in objects for s in seeds if (o, s) not in done]
    per_unit = len(offsets) * len(modes)
    bar = tqdm(total=len(units) * per_unit, unit="ep", desc="window", dynamic_ncols=True,
               disable=not progress)

    def keep(unit_points: list[WindowPoint]) -> None:
        points.extend(unit_points)
        with journal.open("a") as f:
            f.write(json.dumps([dataclasses.asdict(p) for p in unit_points]) + "\n")
        bar.update(per_unit)
        ok = sum(p.success for p in points)
        bar.set_postfix(success=f"{ok}/{len(points)}")

    try:
        if jobs <= 1:
            for o, s in units:
                keep(run_unit(o, s, offsets, modes, start_jitter_m))
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(run_unit, o, s, tuple(offsets), tuple(modes), start_jitter_m)
                           for o, s in units]
                for fut in as_completed(futures):
                    keep(fut.result())
    finally:
        bar.close()
    return points


# ------------------------------------------------------------------------------------------ reporting


def success_map(points: Sequence[WindowPoint], objects: Sequence[str], offsets: Sequence[float],
                mode: str) -> dict[str, list[float]]:
    """object -> success % per offset (NaN where nothing ran)."""
    out = {}
    for o in objects:
        row = []
        for off in offsets:
            ps = [p for p in points if p.object == o and p.mode == mode and p.offset_mm == off]
            row.append(100.0 * sum(p.success for p in ps) / len(ps) if ps else math.nan)
        out[o] = row
    return out


def format_map(points: Sequence[WindowPoint], objects: Sequence[str], offsets: Sequence[float],
               mode: str) -> str:
    from sim.objects import get_object

    rows = success_map(points, objects, offsets, mode)
    head = ["object", "class", "size", *(f"{o:+g} mm" for o in offsets), "failures"]
    lines = []
    for o in objects:
        causes: dict[str, int] = {}
        for p in points:
            if p.object == o and p.mode == mode and p.cause:
                causes[p.cause] = causes.get(p.cause, 0) + 1
        spec = get_object(o)
        cells = ("-" if math.isnan(v) else f"{v:.0f}" for v in rows[o])
        lines.append([o, spec.hardness, f"{spec.size_mm:g}", *cells,
                      ", ".join(f"{k} {v}" for k, v in sorted(causes.items(), key=lambda kv: -kv[1])) or "-"])
    widths = [max(len(str(r[i])) for r in [head, *lines]) for i in range(len(head))]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if i in (0, 1, len(cells) - 1) else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True)))

    n = max((sum(1 for p in points if p.object == o and p.mode == mode and p.offset_mm == offsets[0])
             for o in objects), default=0)
    title = f"{mode}: success % by commanded gripper width - object width ({n} seeds per cell)"
    return "\n".join([title, line(head), "  ".join("-" * w for w in widths), *(line(r) for r in lines)])


def plot_map(points: Sequence[WindowPoint], objects: Sequence[str], offsets: Sequence[float],
             modes: Sequence[str], path: Path) -> None:
    """One panel per object: success against width offset, one line per law."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim.objects import get_object

    cols = min(3, len(objects))
    rows = math.ceil(len(objects) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.6 * rows + 0.6), dpi=110, squeeze=False,
                             sharex=True, sharey=True)
    colors = {"position": "#e8884c", "bilateral": "#4c9be8"}
    maps = {m: success_map(points, objects, offsets, m) for m in modes}
    for ax, o in zip(axes.ravel(), objects, strict=False):
        for m in modes:
            ax.plot(offsets, maps[m][o], "o-", color=colors.get(m), label=m, lw=1.6, ms=4)
        spec = get_object(o)
        ax.set_title(f"{o.replace('_', ' ')} ({spec.hardness.replace('_', ' ')}, {spec.size_mm:g} mm)",
                     fontsize=8)
        ax.axvline(0.0, color="0.7", lw=0.8, ls=":")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(objects):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("commanded width - object width [mm]", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("success [%]", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle("Force window: success against the gripper's width error\n(the demonstration replayed, "
                 "its gripper angle offset)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ CLI


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError("--offsets", "offsets", f"got {text!r}", "comma-separated millimetres") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--objects", default="all", metavar="A,B,...",
                        help="comma-separated objects or 'all' (default: the nine paper objects)")
    parser.add_argument("--seeds", type=int, default=10, metavar="N", help="seeds per point (default 10)")
    parser.add_argument("--seed", type=int, default=FIRST_SEED, metavar="S",
                        help=f"first seed (default {FIRST_SEED}, the protocol's test seeds)")
    parser.add_argument("--offsets", default=",".join(f"{o:g}" for o in OFFSETS_MM), metavar="MM,...",
                        help="width offsets in mm (default -3..3 in 1 mm steps); a list that starts with "
                             "a minus needs the '=': --offsets=-3,0,3")
    parser.add_argument("--modes", default=",".join(MODES), metavar="M,...",
                        help="execution laws: position, bilateral (default both)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="worker processes, one object and seed each (default 1; 2 on a 2-core machine)")
    parser.add_argument("--start-jitter-mm", type=float, default=PROTOCOL_START_JITTER * 1e3, metavar="MM",
                        help="the object's start spread per axis (default "
                             f"{PROTOCOL_START_JITTER * 1e3:g}, the unimanual experiment's)")
    parser.add_argument("--out", type=Path, default=Path("runs/window"), metavar="DIR",
                        help="window.jsonl (resumable), window.json and window.png (default runs/window)")


def run(args: argparse.Namespace) -> int:
    from sim.objects import OBJECTS

    names = args.objects.split(",")
    objects = list(OBJECTS) if args.objects == "all" else [s.strip() for s in names if s.strip()]
    for o in objects:
        if o not in OBJECTS:
            raise ConfigError("--objects", "objects", f"unknown object '{o}'", ", ".join(OBJECTS))
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            raise ConfigError("--modes", "modes", f"unknown mode '{m}'", ", ".join(MODES))
    if args.seeds < 1:
        raise ConfigError("--seeds", "seeds", f"must be >= 1, got {args.seeds}")
    offsets = _floats(args.offsets)
    seeds = list(range(args.seed, args.seed + args.seeds))
    try:
        spread = start_jitter_from(args.start_jitter_mm * 1e-3)
    except ValueError:
        raise ConfigError("--start-jitter-mm", "start_jitter_mm", f"{args.start_jitter_mm:g} mm",
                          f"0 to {PICK_HALF * 1e3:g} mm, the pick marker's half-size") from None
    t0 = time.perf_counter()
    points = sweep(objects, seeds, offsets, modes, args.out, jobs=args.jobs, start_jitter_m=spread)
    print(f"object start: within +-{spread * 1e3:g} mm of the pick centre per axis, any yaw")
    wall = time.perf_counter() - t0
    print()
    for m in modes:
        print(format_map(points, objects, offsets, m))
        print()
    bad_demos = sorted({(p.object, p.seed) for p in points if not p.demo_success})
    if bad_demos:
        print(f"scripted demonstrations that failed themselves (their replays still ran): {bad_demos}")
    body = {"objects": objects, "seeds": seeds, "offsets_mm": offsets, "modes": modes, "wall_s": wall,
            "start_jitter_m": spread,
            "maps": {m: success_map(points, objects, offsets, m) for m in modes},
            "points": [dataclasses.asdict(p) for p in points]}
    (args.out / "window.json").write_text(json.dumps(_clean(body), indent=1, allow_nan=False))
    plot_map(points, objects, offsets, modes, args.out / "window.png")
    sim_s = sum(p.sim_s for p in points)
    print(f"{len(points)} episodes, {sim_s:.0f} s simulated; this run took {wall:.0f} s")
    print(f"results: {args.out / 'window.json'}\nplot: {args.out / 'window.png'}")
    return 0


def _clean(v: Any) -> Any:
    """JSON has no NaN: empty cells become null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_clean(x) for x in v]
    return v
