"""Stage 3 per task: autonomous trials in lockstep, one ledger line per trial.

A trial is what `biact eval` runs (biact.experiments.evaluate), on ALPHA-alpha: the arm driver's own sim rig
with both pairs and its tick, the lockstep gate, at each pause the observation the policy server would
assemble (both arms' state blocks, the four cameras rendered from the paused world and JPEG-encoded as the
sim camera service does), the checkpoint through PolicyRunner, and its chunk for each arm through the wire
codec into the driver's chunk gate. A `biact` chunk (pos, vel, tau) runs the bilateral follower law, an
`act-unilateral` chunk (pos) the position-only law, as on the rig. The trial ends when the task's last stage
or a failure latches (plus a short tail), or max_s after the switch to autonomous.

The workers, the ledger and the resumption are the unimanual experiment's
(biact.experiments.unimanual.trials.run_trials); this module is the group runner it is given.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from biact.experiments.evaluate import EvalRig, ReplayPolicy, chunk_config
from biact.experiments.unimanual.trials import execution_id
from common.errors import BiactError
from policy_server.variants import Execution


@dataclass
class BimanualGroup:
    """One checkpoint's trials on one task (the ledger's `object` is the task's name)."""

    stage: str  # "test"
    variant: str
    train_seed: int
    checkpoint: str
    object: str  # the task
    seeds: list[int]
    execution: dict[str, float]
    render_size: tuple[int, int]
    max_s: float
    keys: list[tuple] = field(default_factory=list)

    @property
    def execution_id(self) -> str:
        return execution_id(Execution.from_dict(self.execution))


def check_compatible(policy: Any, rig: EvalRig, source: str) -> None:
    """Refuse a checkpoint that was not trained on this rig: both arms, each with the robot's joints in
    order, cameras of the scene, chunk fields the arm driver executes."""
    c = policy.cfg
    pairs = [p.name for p in rig.session.driver.pairs]
    if list(c.arms) != pairs:
        raise BiactError(f"{source}: trained on the arms {c.arms}; ALPHA-alpha's rig has {pairs}")
    for arm in pairs:
        got = c.joints_of(arm)
        if list(got) != list(rig.joints):
            raise BiactError(f"{source}: arm {arm} trained on joints {got}, the rig has {list(rig.joints)}")
    missing = [cam for cam in c.cameras if cam not in rig.cameras]
    if missing:
        raise BiactError(f"{source}: cameras {missing} are not in the sim scene (it has {rig.cameras})")
    if list(policy.fields) not in (["pos", "vel", "tau"], ["pos"]):
        raise BiactError(f"{source}: chunk fields {policy.fields}: the arm driver executes "
                         "[pos, vel, tau] or [pos]")


class BimanualEvalRig(EvalRig):
    """EvalRig on ALPHA-alpha: both pairs of the rig in one driver, the task's stages and physics."""

    def __init__(self, task: str, *, render_size: tuple[int, int], chunk_cfg: Any = None,
                 robot_config: str | None = None) -> None:
        super().__init__(task, None, "left", robot="alpha", robot_config=robot_config,
                         render_size=render_size, chunk_cfg=chunk_cfg)

    def run_episode(self, policy: Any, seed: int, *, label: str, max_s: float = 15.0,  # type: ignore[override]
                    **_: Any) -> dict[str, Any]:
        session = self.session
        pairs = list(session.driver.pairs)
        if isinstance(policy, ReplayPolicy):
            raise BiactError("the replay policy serves one arm; the bimanual trials need a checkpoint")
        self.source.use(policy)
        holds0 = {p.name: p.counters["watchdog_holds"] for p in pairs}
        ticks = {"pos_only": 0, "bilateral": 0}

        def on_tick() -> None:
            for p in pairs:  # what the driver ran this tick (not what the policy claims)
                if p.law == "autonomous":
                    ticks["pos_only" if p.pos_only else "bilateral"] += 1

        run = session.autonomous_episode(f"{label}_seed{seed}", seed, gate=self.gate, max_s=max_s,
                                         on_tick=on_tick)
        task = session.task
        names = tuple(task.stage_names)
        failure = run.failure or ("estop" if any(p.estopped for p in pairs) else "")
        if not failure and not run.success:
            failure = f"timeout after {max_s:g} s"
        src = self.source
        return {
            "stages": {s: bool(run.final.get(s)) for s in names}, "success": run.success, "failure": failure,
            "sim_s": run.sim_s, "policy_s": src.policy_s, "inferences": src.inferences,
            "chunks_rejected": dict(src.rejected),
            "law": ("position" if ticks["pos_only"] > ticks["bilateral"]
                    else "bilateral" if ticks["bilateral"] else "none"),
            "watchdog_holds": sum(p.counters["watchdog_holds"] - holds0[p.name] for p in pairs),
            "physics": dict(run.physics),
        }


def run_group(g: BimanualGroup, report: Callable[[dict[str, Any]], None]) -> int:
    """A group's trials (in a worker process or here), report(record) after each. Returns the count."""
    from biact.experiments.evaluate import execution_for, load_runner

    runner = load_runner(Path(g.checkpoint))
    cfg = chunk_config(g.execution)
    execution_for(runner.meta, cfg)
    rig = BimanualEvalRig(g.object, render_size=tuple(g.render_size), chunk_cfg=cfg)
    try:
        check_compatible(runner, rig, g.checkpoint)
        for seed in g.seeds:
            t = time.perf_counter()
            r = rig.run_episode(runner, seed, label=g.variant, max_s=g.max_s)
            report({"stage": g.stage, "variant": g.variant, "train_seed": g.train_seed, "object": g.object,
                    "task": g.object, "seed": seed, "execution_id": g.execution_id,
                    "execution": g.execution, **r, "wall_s": time.perf_counter() - t})
    finally:
        rig.close()
    return len(g.seeds)


# ------------------------------------------------------------------------------------------ what force did


def egg_figures(physics: dict[str, Any]) -> dict[str, Any]:
    """The eggs of one trial: the peak finger force on either egg (N) and how many broke."""
    peaks = [_num(physics.get(f"{e}.peak_grip_force_n")) for e in ("egg_left", "egg_right")]
    broken = sum(1 for e in ("egg_left", "egg_right") if physics.get(f"{e}.damage"))  # broken or crushed
    vals = [p for p in peaks if p is not None]
    return {"peak_force_n": max(vals) if vals else None, "broken": broken}


def cap_figures(physics: dict[str, Any]) -> dict[str, Any]:
    """The cap of one trial: its peak torque (N*m) and the angle it was turned by (rad)."""
    return {"peak_torque_nm": _num(physics.get("cap.peak_torque_nm")),
            "angle_rad": _num(physics.get("cap.angle_rad"))}


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def peak_forces(physics: dict[str, Any], objects: Sequence[str] = ()) -> dict[str, float]:
    """Each object's peak finger force (N) of one trial, keyed by object."""
    out = {}
    for k, v in physics.items():
        if k.endswith(".peak_grip_force_n") and (not objects or k.split(".")[0] in objects):
            f = _num(v)
            if f is not None:
                out[k.split(".")[0]] = f
    return out
