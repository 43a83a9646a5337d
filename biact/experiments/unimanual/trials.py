"""Stages 3 and 4: autonomous trials in lockstep, in worker processes, one ledger line per trial.

A trial is one `biact eval` episode (biact.experiments.evaluate.EvalRig.run_episode): the arm driver's own sim
rig and tick, the lockstep gate, the policy server's observation assembly, the checkpoint through
PolicyRunner, its chunks through the driver's chunk gate. Work is grouped by (checkpoint, object, execution)
so a worker builds one rig and loads one checkpoint for all of a group's seeds; each finished trial goes back
to the parent, which appends it to the stage's ledger at once (so a stopped run resumes at the first missing
trial) and writes the follower gripper's torque trace to DIR/traces (the torque analysis reads them).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import queue as queue_mod
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from biact.experiments.unimanual.protocol import Ledger, trial_key
from policy_server.variants import Execution

log = logging.getLogger("biact.unimanual")


def execution_id(ex: Execution) -> str:
    """A short stable name of an execution setting (ledger keys, trace file names)."""
    body = json.dumps(ex.to_dict(), sort_keys=True)
    opts = ("pv_" if ex.path_velocity else "") + ("grip_" if ex.gripper_force_only else "")
    return f"m{ex.ensemble_m:g}_r{ex.replan_s:g}_{opts}" + hashlib.sha256(body.encode()).hexdigest()[:6]


def describe_execution(execution: dict[str, float]) -> str:
    """An execution in words, for logs and the table's header."""
    ex = Execution.from_dict(execution)
    return (f"ensemble_m {ex.ensemble_m:g}, replan {ex.replan_s:g} s"
            + (", velocity from the angle rows" if ex.path_velocity else "")
            + (", 4ch law on the gripper only (arm joints on the position law)"
               if ex.gripper_force_only else ""))


@dataclass
class TrialGroup:
    stage: str  # "val" | "test"
    variant: str
    train_seed: int
    checkpoint: str
    object: str
    seen: bool
    seeds: list[int]
    execution: dict[str, float]
    render_size: tuple[int, int]
    max_s: float
    start_jitter_m: float  # the object's start spread per axis (Preset.start_jitter_m)
    objects_file: str = ""
    traces: str = ""  # folder for gripper traces ("" : none)
    keys: list[tuple] = field(default_factory=list)

    @property
    def execution_id(self) -> str:
        return execution_id(Execution.from_dict(self.execution))


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)
    logging.getLogger("biact.arm_driver").setLevel(logging.WARNING)
    logging.getLogger("policy_server").setLevel(logging.WARNING)


def run_group(g: TrialGroup, report: Callable[[dict[str, Any]], None]) -> int:
    """Run a group's trials (in a worker process or here); report(record) after each. Returns the count."""
    from biact.experiments.evaluate import EvalRig, check_compatible, chunk_config, execution_for, load_runner

    if g.objects_file:
        from sim.object_file import register_objects_file

        register_objects_file(g.objects_file)
    runner = load_runner(Path(g.checkpoint))
    cfg = chunk_config(g.execution)
    execution_for(runner.meta, cfg)  # refuses an execution a recurrent checkpoint cannot run with
    arm = runner.cfg.arms[0]
    rig = EvalRig("pick_place", g.object, arm, render_size=tuple(g.render_size), chunk_cfg=cfg)
    try:
        check_compatible(runner, list(rig.joints), rig.cameras, g.checkpoint)
        for seed in g.seeds:
            trace: dict[str, list] = {}
            t = time.perf_counter()
            r = rig.run_episode(runner, seed, label=g.variant, max_s=g.max_s, seen=g.seen,
                                gripper_trace=trace if g.traces else None, start_jitter_m=g.start_jitter_m)
            rec = {"stage": g.stage, "variant": g.variant, "train_seed": g.train_seed, "object": g.object,
                   "seed": seed, "execution_id": g.execution_id, "execution": g.execution,
                   "seen": g.seen, "stages": r.stages, "success": r.success, "failure": r.failure,
                   "sim_s": r.sim_s, "wall_s": time.perf_counter() - t, "policy_s": r.policy_s,
                   "inferences": r.inferences, "law": r.law, "watchdog_holds": r.watchdog_holds,
                   "chunks_rejected": r.chunks_rejected, "grip_tau_true": r.grip_tau_true,
                   "start_xy": r.start_xy, "start_yaw": r.start_yaw, "start_jitter_m": g.start_jitter_m,
                   "recurrent_resets": r.recurrent_resets,
                   "physics": dict(getattr(r, "physics", {}) or {})}
            if g.traces:
                rec["trace"] = _save_trace(Path(g.traces), g, seed, trace)
            report(rec)
    finally:
        rig.close()
    return len(g.seeds)


def _save_trace(folder: Path, g: TrialGroup, seed: int, trace: dict[str, list]) -> str:
    path = folder / g.variant / f"seed{g.train_seed}" / f"{g.object}_{seed}_{g.execution_id}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **{k: np.asarray(v, dtype=np.float32) for k, v in trace.items()})
    tmp.replace(path)
    return str(path)


GroupRunner = Callable[[Any, Callable[[dict[str, Any]], None]], int]  # (group, report) -> trials run


def _run_in_worker(g: Any, q: Any, run: GroupRunner) -> int:
    _worker_init()
    return run(g, q.put)


def run_trials(groups: Sequence[Any], ledger: Ledger, *, workers: int, desc: str,
               on_record: Callable[[dict[str, Any]], None] | None = None,
               run: GroupRunner = run_group) -> list[dict[str, Any]]:
    """Every trial of `groups` not yet in `ledger`, on `workers` processes (1: in this process). Returns the
    ledger's records of these groups afterwards (old and new). `run` runs one group's trials (a module-level
    function, so a spawned worker can import it): the unimanual pick-and-place's by default, the bimanual
    experiment's (biact.experiments.bimanual.trials.run_group) for its groups. A group is a dataclass with
    stage, variant, train_seed, object, seeds and execution_id, whatever else it carries."""
    from tqdm import tqdm

    done = {trial_key(r) for r in ledger.read()}
    todo: list[TrialGroup] = []
    for g in groups:
        seeds = [s for s in g.seeds if _key(g, s) not in done]
        if seeds:
            todo.append(type(g)(**{**asdict(g), "seeds": seeds}))
    n = sum(len(g.seeds) for g in todo)
    total = sum(len(g.seeds) for g in groups)
    bar = tqdm(total=total, initial=total - n, unit="trial", desc=desc, dynamic_ncols=True)
    ok = {"n": 0, "success": 0}

    def accept(rec: dict[str, Any]) -> None:
        ledger.append(rec)
        ok["n"] += 1
        ok["success"] += int(bool(rec["success"]))
        bar.update(1)
        bar.set_postfix(success=f"{ok['success']}/{ok['n']}")
        if on_record is not None:
            on_record(rec)

    try:
        if todo and workers <= 1:
            _worker_init()
            for g in todo:
                run(g, accept)
        elif todo:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            env_threads = os.environ.get("OMP_NUM_THREADS")
            os.environ["OMP_NUM_THREADS"] = "1"
            try:
                with ctx.Manager() as manager, \
                        ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                    q = manager.Queue()
                    futures: list[Future] = [pool.submit(_run_in_worker, g, q, run) for g in todo]
                    while True:
                        try:
                            accept(q.get(timeout=0.5))
                            continue
                        except queue_mod.Empty:
                            pass
                        if all(f.done() for f in futures):
                            while True:  # what arrived after the last poll
                                try:
                                    accept(q.get_nowait())
                                except queue_mod.Empty:
                                    break
                            for f in futures:
                                f.result()  # a worker's error stops the stage, with its traceback
                            break
            finally:
                if env_threads is None:
                    os.environ.pop("OMP_NUM_THREADS", None)
                else:
                    os.environ["OMP_NUM_THREADS"] = env_threads
    finally:
        bar.close()
    wanted = {_key(g, s) for g in groups for s in g.seeds}
    return [r for r in ledger.read() if trial_key(r) in wanted]


def _key(g: Any, seed: int) -> tuple:
    return (g.stage, g.variant, int(g.train_seed), g.object, int(seed), g.execution_id)
