"""`biact experiment bimanual --task T|all --preset fast|paper`: the paper's bimanual experiments on
ALPHA-alpha, in sim.

    biact experiment bimanual --task all --preset fast                 # this machine, hours, resumable
    biact experiment bimanual --task egg_handling --preset fast        # one task
    biact experiment bimanual --task all --preset fast --train-seeds 1 # seed 0 of every task first
    biact experiment bimanual --task all --preset paper --out runs/bimanual-paper   # a GPU machine

Order: for each training seed, for each task: record its demonstrations (the first time), train both
variants with that seed, test them on that seed's fresh start states, and rewrite the table. So the table
has whole rows as soon as the first task's first seed is tested, and a stopped run, started again with the
same command line, picks up at the first missing demonstration, checkpoint or trial.

DIR (default runs/bimanual-<preset>): <task>/demos/*.mcap and <task>/demos.jsonl (the recordings),
<task>/checkpoints/<variant>/seed<k> (the models), test_trials.jsonl (every trial), experiment.log (the
human log of every run), timings.json, and results.md, results.json, results.png (the table).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

from biact.experiments.runlog import RunLog, Timings, read_json
from common.errors import BiactError, ConfigError

STAGES = ("record", "train", "test", "report")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from biact.experiments.bimanual.presets import PRESETS, TASKS, VARIANTS

    p.add_argument("--task", default="all", metavar="T",
                   help=f"{' | '.join(TASKS)} | all, or a comma-separated list (default all)")
    p.add_argument("--preset", default="fast", choices=list(PRESETS),
                   help="fast: this CPU machine; paper: the paper's model size on a GPU machine; smoke: the "
                        "CI pipeline check (default fast)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="experiment folder (default runs/bimanual-<preset>); run again to resume")
    p.add_argument("--train-seeds", type=int, default=None, metavar="N",
                   help="training seeds 0..N-1 per task and variant (default: the preset's; fast 2, paper "
                        "3). Seeds run one after another, every task of a seed before the next seed; the "
                        "same command with a larger N later adds seeds and keeps what is done. The table "
                        "states the seeds it pooled")
    p.add_argument("--variants", default=",".join(VARIANTS), metavar="A,B",
                   help=f"variants to train and test (default {','.join(VARIANTS)})")
    p.add_argument("--stages", default=",".join(STAGES), metavar="A,B",
                   help=f"stages to run (default all: {','.join(STAGES)})")
    p.add_argument("--workers", type=int, default=None,
                   help="processes for training and for trials (default: the preset's; fast: 2)")


class _Log(RunLog):
    """The run's log plus one line per bimanual trial (the terminal has the progress bar)."""

    def trial(self, r: dict[str, Any]) -> None:
        stages = " ".join(f"{k}:{'ok' if v else '--'}" for k, v in r["stages"].items())
        why = f" ({r['failure']})" if r["failure"] and not r["success"] else ""
        self.quiet(f"{r['stage']} {r['variant']} s{r['train_seed']} {r['object']} seed {r['seed']}: {stages}"
                   f"{why}; {r['sim_s']:.1f} s sim in {r['wall_s']:.1f} s, {r['inferences']} chunks")


def tasks_of(text: str) -> list[str]:
    from biact.experiments.bimanual.presets import TASKS

    names = list(TASKS) if text == "all" else [s.strip() for s in text.split(",") if s.strip()]
    bad = [n for n in names if n not in TASKS]
    if bad or not names:
        raise ConfigError("--task", "task", f"unknown {bad or text!r}", ", ".join(TASKS) + ", all")
    return [t for t in TASKS if t in names]  # the paper's order


def run(args: argparse.Namespace) -> int:
    from biact.experiments.bimanual.presets import PRESETS, VARIANTS

    preset = PRESETS[args.preset]
    if args.train_seeds is not None:
        if args.train_seeds < 1:
            raise ConfigError("--train-seeds", "train_seeds", f"got {args.train_seeds}", ">= 1")
        preset = dataclasses.replace(preset, train_seeds=args.train_seeds)
    tasks = tasks_of(args.task)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ConfigError("--stages", "stages", f"unknown {bad}", ", ".join(STAGES))
    variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise ConfigError("--variants", "variants", f"unknown {bad or variants}", ", ".join(VARIANTS))
    variants = tuple(v for v in VARIANTS if v in variants)
    workers = args.workers or preset.workers
    if workers < 1:
        raise ConfigError("--workers", "workers", f"got {workers}", ">= 1")
    out: Path = args.out or Path("runs") / f"bimanual-{preset.name}"
    say = _Log(out / "experiment.log")
    logging.getLogger("biact.arm_driver").setLevel(logging.WARNING)
    say(f"biact experiment bimanual --preset {preset.name}: {out}/ (tasks {', '.join(tasks)}; stages "
        f"{', '.join(stages)}; variants {', '.join(variants)}; training seeds 0-{preset.train_seeds - 1}; "
        f"{workers} worker(s))")
    timings = Timings(out / "timings.json")

    def timed(stage: str, fn: Any, *a: Any, **kw: Any) -> Any:
        t = time.monotonic()
        try:
            return fn(*a, **kw)
        finally:
            timings.add(stage, time.monotonic() - t)

    for seed in range(preset.train_seeds):
        for task in tasks:
            say(f"== {task}, training seed {seed}")
            if "record" in stages:
                from biact.experiments.bimanual.record import record_demos

                timed("record", record_demos, out, task, preset, say=say)
            if "train" in stages:
                _need_demos(out, task, preset)
                from biact.experiments.bimanual.record import task_dir
                from biact.experiments.unimanual.training import train_all

                timed("train", train_all, task_dir(out, task), preset, variants,
                      workers=args.workers or preset.train_workers, say=say, seeds=[seed],
                      desc=f"train {task} s{seed}")
            if "test" in stages:
                timed("test", test, out, task, seed, preset, variants, workers, say)
            if "report" in stages and "test" in stages and _has_trials(out):  # the table grows as it goes
                timed("report", report, out, preset, tasks, variants, say, timings, quiet=True)
    if "report" in stages and _has_trials(out):
        timed("report", report, out, preset, tasks, variants, say, timings)
    total = timings.all()
    say("wall time over all runs: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in total.items()))
    return 0


# ------------------------------------------------------------------------------------------ stages


def _need_demos(out: Path, task: str, preset: Any) -> None:
    from biact.experiments.bimanual.record import kept_demos

    n = len(kept_demos(out, task))
    if n < preset.demos_per_task:
        raise BiactError(f"{out / task}: {n} of {preset.demos_per_task} demonstrations recorded: run the "
                         "record stage first")


def _checkpoint(out: Path, task: str, variant: str, seed: int) -> Path:
    from biact.experiments.bimanual.record import task_dir
    from biact.experiments.unimanual.training import checkpoint_dir

    ck = checkpoint_dir(task_dir(out, task), variant, seed)
    if not (ck / "DONE.json").is_file():
        raise BiactError(f"{ck}: no finished checkpoint: run the train stage first")
    return ck


def test(out: Path, task: str, seed: int, preset: Any, variants: tuple[str, ...], workers: int,
         say: Any) -> list[dict[str, Any]]:
    from biact.experiments.bimanual.trials import BimanualGroup, run_group
    from biact.experiments.unimanual.protocol import Ledger, trial_seeds
    from biact.experiments.unimanual.trials import run_trials

    seeds = trial_seeds(preset, seed)
    groups = [BimanualGroup("test", v, seed, str(_checkpoint(out, task, v, seed)), task, seeds,
                            preset.execution.to_dict(), preset.camera_size, preset.max_s_for(task))
              for v in variants]
    say(f"{task}: {len(groups) * len(seeds)} trials ({len(variants)} variants x {len(seeds)} seeds from "
        f"{seeds[0]}, training seed {seed}), lockstep, up to {preset.max_s_for(task):g} s each")
    return run_trials(groups, Ledger(out / "test_trials.jsonl"), workers=workers, desc=f"test {task} s{seed}",
                      on_record=getattr(say, "trial", None), run=run_group)


def _has_trials(out: Path) -> bool:
    return (out / "test_trials.jsonl").is_file()


def _stage_names(task: str) -> tuple[str, ...]:
    import importlib

    from sim.tasks import TASKS

    module, cls, _ = TASKS[task]
    return tuple(getattr(importlib.import_module(module), cls).stage_names)


def report(out: Path, preset: Any, tasks: list[str], variants: tuple[str, ...], say: Any, timings: Any,
           quiet: bool = False) -> dict[str, Any]:
    from biact.experiments.bimanual import report as rep
    from biact.experiments.bimanual.record import CAMERAS
    from biact.experiments.unimanual.protocol import Ledger, write_json

    trials = [t for t in Ledger(out / "test_trials.jsonl")
              if t["variant"] in variants and t["object"] in tasks
              and int(t["train_seed"]) < preset.train_seeds]
    if not trials:
        raise BiactError(f"{out / 'test_trials.jsonl'}: no test trials yet: run the test stage")
    names = {t: _stage_names(t) for t in tasks}
    summary = rep.summarize(trials, variants, tasks, names, rep.load_paper())
    expected = len(variants) * preset.train_seeds * len(tasks) * preset.trials
    spread: dict[str, list[float]] = {}
    for t in trials:
        for k, v in (t.get("physics") or {}).items():
            if k.startswith("start.") and isinstance(v, int | float):
                spread.setdefault(f"{t['object']}.{k[6:]}", []).append(float(v))
    start = {k: [min(v), max(v)] for k, v in sorted(spread.items())}
    demos = {task: len(_kept(out, task)) for task in tasks}
    h, w = preset.camera_size
    pooled = sorted({int(t["train_seed"]) for t in trials})
    header = (f"# Bimanual ALPHA-alpha, `--preset {preset.name}` ({len(trials)} of {expected} test "
              f"trials)\n\nSuccess in % with 95 % Wilson intervals and (successes/trials), "
              f"{preset.trials} trials per cell and training seed on fresh start states (test seeds "
              f"{preset.test_seed0}+, the same for both models); training seeds pooled: "
              f"{', '.join(map(str, pooled))} of {preset.train_seeds}. Demonstrations per task: "
              + ", ".join(f"{t} {demos[t]}" for t in tasks)
              + " (DABI: 10 phases each), recorded through the live services with "
              f"{len(CAMERAS)} cameras at {w}x{h}, {preset.camera_fps} Hz. 'paper' is the paper's "
              "ALPHA-alpha/Bi-ACT row (5 trials; it has no position-only row). "
              f"Both models run ACT's temporal ensembling (m = {preset.execution.ensemble_m:g}, a chunk per "
              f"{preset.execution.replan_s:g} s). act-unilateral is trained on the same bilateral "
              "demonstrations (positions only in and out) and executed under position control. Forces: "
              "peak finger force per trial (the egg's break limit is 30 N); the cap opens at pi rad.")
    md = rep.markdown(summary, variants, header)
    if start:  # the randomized start states the trials really had (each object within +-2 cm, any yaw)
        md += "\nStart states seen (m, rad): " + ", ".join(
            f"{k} {lo:+.3f}..{hi:+.3f}" for k, (lo, hi) in start.items()) + "\n"
    (out / "results.md").write_text(md)
    rep.plot(summary, variants, tasks, out / "results.png",
             f"ALPHA-alpha bimanual tasks, --preset {preset.name}: success by stage (95 % Wilson), paper as "
             "diamonds")
    write_json(out / "results.json", {
        "preset": dataclasses.asdict(preset), "tasks": tasks, "variants": list(variants),
        "trials": len(trials), "expected_trials": expected, "demonstrations": demos,
        "start_state_seen": start, "stage_names": {t: list(v) for t, v in names.items()},
        "timings_s": timings.all(), **summary})
    if not quiet:
        say(md)
    say(f"results ({len(trials)} of {expected} trials): {out / 'results.md'}, {out / 'results.json'}, "
        f"{out / 'results.png'}")
    return summary


def _kept(out: Path, task: str) -> list[dict[str, Any]]:
    from biact.experiments.bimanual.record import kept_demos

    return kept_demos(out, task)


__all__ = ["STAGES", "add_arguments", "read_json", "run"]
