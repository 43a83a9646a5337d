"""`biact experiment unimanual --preset fast|paper [--objects-file FILE]`: the paper's unimanual experiment.

    biact experiment unimanual --preset fast                       # this machine, ~80 min, resumable
    biact experiment unimanual --preset fast --stages record,train # just the first two stages
    biact experiment unimanual --preset paper --out runs/paper     # a GPU machine (README)
    biact experiment unimanual --preset fast --objects-file my_objects.toml
    biact experiment unimanual --preset fast --train-seeds 1       # seed 0 of every variant first, then 3
    biact experiment unimanual --preset fast --out runs/shift4 --set biact.image_shift_px=4   # an ablation

Stages (see biact.experiments.unimanual): record -> train -> select -> test -> report. Each picks up where a
stopped run left off (the first missing demonstration, checkpoint or trial), so the same command line run
again continues. DIR/experiment.log is the human log of every run; DIR/results.md, results.json and
results.png the table; DIR/torque_hardness.png and torque_consistency.png the torque analysis.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

from biact.experiments.runlog import RunLog, Timings, read_json
from biact.experiments.unimanual import settings as setting
from common.errors import BiactError, ConfigError

STAGES = ("record", "train", "select", "test", "report")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from biact.experiments.unimanual.presets import PRESETS, VARIANTS

    p.add_argument("--preset", default="fast", choices=list(PRESETS),
                   help="fast: this CPU machine (~80 min on 2 vCPUs); paper: the paper's model size on a "
                        "GPU machine; smoke: the CI pipeline check (default fast)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="experiment folder (default runs/unimanual-<preset>); run again to resume")
    p.add_argument("--objects-file", type=Path, default=None, metavar="TOML",
                   help="more test objects defined in TOML (sim.object_file documents the format)")
    p.add_argument("--stages", default=",".join(STAGES), metavar="A,B",
                   help=f"stages to run, in order (default all: {','.join(STAGES)})")
    p.add_argument("--variants", default=",".join(VARIANTS), metavar="A,B",
                   help=f"variants to train and test (default {','.join(VARIANTS)})")
    p.add_argument("--train-seeds", type=int, default=None, metavar="N",
                   help="training seeds 0..N-1 per variant (default: the preset's, 3). It may be run in "
                        "parts: --train-seeds 1 trains, selects and tests seed 0 of every variant; the same "
                        "command with 3 later adds seeds 1 and 2 and keeps what is done. The table states "
                        "the seeds it pooled")
    p.add_argument("--workers", type=int, default=None,
                   help="processes for training and for trials (default: the preset's; fast: 2)")
    p.add_argument("--set", action="append", default=[], metavar="VARIANT.FIELD=VALUE", dest="settings",
                   help="one variant's setting over the preset's, for an ablation run end to end: a "
                        "BiActConfig field (e.g. biact.image_shift_px=4) or steps (biact.steps=8000); "
                        "repeatable; kept in DIR/settings.json, and a resumed run must give the same")


class _Log(RunLog):
    """The run's log (biact.experiments.runlog.RunLog) plus one line per unimanual trial."""

    def trial(self, r: dict[str, Any]) -> None:
        stages = " ".join(f"{k}:{'ok' if r['stages'].get(k) else '--'}" for k in ("pick", "move", "place"))
        why = f" ({r['failure']})" if r["failure"] and not r["success"] else ""
        self.quiet(f"{r['stage']} {r['variant']} s{r['train_seed']} {r['object']} seed {r['seed']}: {stages}"
                   f"{why}; {r['sim_s']:.1f} s sim in {r['wall_s']:.1f} s, {r['inferences']} chunks")


def run(args: argparse.Namespace) -> int:
    from biact.experiments.unimanual.presets import PRESETS, VARIANTS

    preset = PRESETS[args.preset]
    if getattr(args, "train_seeds", None) is not None:
        if args.train_seeds < 1:
            raise ConfigError("--train-seeds", "train_seeds", f"got {args.train_seeds}", ">= 1")
        preset = dataclasses.replace(preset, train_seeds=args.train_seeds)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ConfigError("--stages", "stages", f"unknown {bad}", ", ".join(STAGES))
    variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise ConfigError("--variants", "variants", f"unknown {bad}", ", ".join(VARIANTS))
    variants = tuple(v for v in VARIANTS if v in variants)  # the paper's order
    out: Path = args.out or Path("runs") / f"unimanual-{preset.name}"
    settings = setting.parse(getattr(args, "settings", None) or [], VARIANTS)
    preset = setting.apply(preset, settings)
    setting.remember(out, settings)
    workers = args.workers or preset.workers
    if workers < 1:
        raise ConfigError("--workers", "workers", f"got {workers}", ">= 1")
    say = _Log(out / "experiment.log")
    logging.getLogger("biact.arm_driver").setLevel(logging.WARNING)
    file_objects = _file_objects(args.objects_file)
    objects = _objects(preset, file_objects)
    say(f"biact experiment unimanual --preset {preset.name}: {out}/ ({', '.join(stages)}; variants "
        f"{', '.join(variants)}; training seeds 0-{preset.train_seeds - 1}; {len(objects)} objects; "
        f"{workers} worker(s){'; --set ' + setting.describe(settings) if settings else ''})")
    timings = _Timings(out / "timings.json")
    for stage in stages:
        t = time.monotonic()
        say(f"== {stage}")
        if stage == "record":
            from biact.experiments.unimanual.record import record_demos

            record_demos(out, preset, say=say)
        elif stage == "train":
            _need_demos(out, preset)
            from biact.experiments.unimanual.training import train_all

            train_all(out, preset, variants, workers=args.workers or preset.train_workers, say=say)
        elif stage == "select":
            select(out, preset, variants, workers, say, args.objects_file)
        elif stage == "test":
            test(out, preset, variants, objects, workers, say, args.objects_file)
        elif stage == "report":
            report(out, preset, variants, objects, say, timings, settings)
        timings.add(stage, time.monotonic() - t)
        say(f"   {stage}: {(time.monotonic() - t) / 60:.1f} min this run, "
            f"{timings.get(stage) / 60:.1f} min over all runs")
    return 0


# ------------------------------------------------------------------------------------------ stages


def _need_demos(out: Path, preset: Any) -> None:
    from biact.experiments.unimanual.record import kept_demos

    kept = kept_demos(out)
    short = {o: len(v) for o, v in kept.items() if len(v) < preset.demos_per_object}
    if short:
        raise BiactError(f"{out}: demonstrations missing ({short} of {preset.demos_per_object} per object): "
                         "run the record stage first")


def _checkpoint(out: Path, variant: str, seed: int) -> Path:
    from biact.experiments.unimanual.training import checkpoint_dir

    ck = checkpoint_dir(out, variant, seed)
    if not (ck / "DONE.json").is_file():
        raise BiactError(f"{ck}: no finished checkpoint: run the train stage first")
    return ck


def select(out: Path, preset: Any, variants: tuple[str, ...], workers: int, say: Any,
           objects_file: Path | None) -> dict[str, Any]:
    """Each variant's execution, chosen on the validation seeds of the trained objects with the first
    training seed's checkpoint: the most full successes, the first (prior default) candidate on a tie."""
    from biact.experiments.unimanual.presets import DEMO_OBJECTS
    from biact.experiments.unimanual.protocol import Ledger, validation_seeds, write_json
    from biact.experiments.unimanual.trials import TrialGroup, describe_execution, execution_id, run_trials

    groups, cands = [], {}
    for v in variants:
        cands[v] = preset.candidates_for(v)
        if len(cands[v]) < 2:
            continue  # nothing to choose
        ck = str(_checkpoint(out, v, 0))
        for ex in cands[v]:
            for obj in DEMO_OBJECTS:
                groups.append(TrialGroup("val", v, 0, ck, obj, True, validation_seeds(preset), ex.to_dict(),
                                         preset.camera_size, preset.max_s, preset.start_jitter_m,
                                         objects_file=str(objects_file or "")))
    if groups:
        say(f"selection: {sum(len(g.seeds) for g in groups)} validation trials (seeds "
            f"{preset.val_seed0}-{preset.val_seed0 + preset.val_trials - 1}, trained objects only)")
    records = run_trials(groups, Ledger(out / "val_trials.jsonl"), workers=workers, desc="select",
                         on_record=getattr(say, "trial", None))
    chosen: dict[str, Any] = {}
    for v in variants:
        rows = []
        for ex in cands[v]:
            mine = [r for r in records if r["variant"] == v and r["execution_id"] == execution_id(ex)]
            rows.append({"execution": ex.to_dict(), "execution_id": execution_id(ex),
                         "success": sum(bool(r["success"]) for r in mine), "n": len(mine)})
        best = max(range(len(rows)), key=lambda i: (rows[i]["success"], -i))
        chosen[v] = {"execution": rows[best]["execution"], "execution_id": rows[best]["execution_id"],
                     "candidates": rows}
        txt = "; ".join(f"{describe_execution(r['execution'])}: {r['success']}/{r['n']}" for r in rows)
        won = describe_execution(rows[best]["execution"])
        say(f"  {v}: {txt if len(rows) > 1 else 'one candidate'} -> {won}")
    old = _read_json(out / "selection.json")
    write_json(out / "selection.json", {**old, **chosen})
    return chosen


def _selection(out: Path, variants: tuple[str, ...]) -> dict[str, Any]:
    sel = _read_json(out / "selection.json")
    missing = [v for v in variants if v not in sel]
    if missing:
        raise BiactError(f"{out / 'selection.json'}: no execution chosen for {missing}: run the select stage")
    return sel


def test(out: Path, preset: Any, variants: tuple[str, ...], objects: list[str], workers: int, say: Any,
         objects_file: Path | None) -> list[dict[str, Any]]:
    from biact.experiments.unimanual.presets import DEMO_OBJECTS
    from biact.experiments.unimanual.protocol import Ledger, trial_seeds
    from biact.experiments.unimanual.trials import TrialGroup, run_trials

    sel = _selection(out, variants)
    groups = []
    # training seed first: a run cut short still compares every variant on every object
    for s in range(preset.train_seeds):
        for obj in objects:
            for v in variants:
                groups.append(TrialGroup("test", v, s, str(_checkpoint(out, v, s)), obj, obj in DEMO_OBJECTS,
                                         trial_seeds(preset, s), sel[v]["execution"], preset.camera_size,
                                         preset.max_s, preset.start_jitter_m,
                                         objects_file=str(objects_file or ""), traces=str(out / "traces")))
    say(f"test: {sum(len(g.seeds) for g in groups)} trials ({len(variants)} variants x {preset.train_seeds} "
        f"training seeds x {len(objects)} objects x {preset.trials} seeds from {preset.test_seed0}), "
        "lockstep")
    return run_trials(groups, Ledger(out / "test_trials.jsonl"), workers=workers, desc="test",
                      on_record=getattr(say, "trial", None))


def report(out: Path, preset: Any, variants: tuple[str, ...], objects: list[str], say: Any,
           timings: Any, settings: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    from biact.experiments.unimanual import report as rep
    from biact.experiments.unimanual import torque
    from biact.experiments.unimanual.presets import DEMO_OBJECTS
    from biact.experiments.unimanual.protocol import Ledger, write_json
    from biact.experiments.unimanual.trials import describe_execution
    trials = [t for t in Ledger(out / "test_trials.jsonl")
              if t["variant"] in variants and t["object"] in objects
              and int(t["train_seed"]) < preset.train_seeds]
    if not trials:
        raise BiactError(f"{out / 'test_trials.jsonl'}: no test trials yet: run the test stage")
    order = [o for o in DEMO_OBJECTS if o in objects] + [o for o in objects if o not in DEMO_OBJECTS]
    paper = rep.load_paper()
    summary = rep.summarize(trials, variants, order, DEMO_OBJECTS, paper)
    expected = len(variants) * preset.train_seeds * len(objects) * preset.trials
    xy = [t["start_xy"] for t in trials if t.get("start_xy")]
    yaw = [t["start_yaw"] for t in trials if t.get("start_yaw") is not None]
    # what the trials were run with (a run resumed across a change of preset would show two values); a trial
    # recorded before the spread was sent ran with the task's default, as the window journal reads it too
    from sim.tasks.pick_place import START_JITTER

    jitters = sorted({float(t.get("start_jitter_m", START_JITTER)) for t in trials})
    spread = {"position_jitter_m": jitters[0] if len(jitters) == 1 else jitters,
              "yaw_range_rad": [-3.141592653589793, 3.141592653589793],
              "measured_x_m": [min(p[0] for p in xy), max(p[0] for p in xy)] if xy else None,
              "measured_y_m": [min(p[1] for p in xy), max(p[1] for p in xy)] if xy else None,
              "measured_yaw_rad": [min(yaw), max(yaw)] if yaw else None}
    sel = _read_json(out / "selection.json")
    set_text = f" `--set {setting.describe(settings)}`" if settings else ""
    header = (f"# Unimanual pick-and-place, `--preset {preset.name}`{set_text} ({len(trials)} of {expected} "
              f"test trials)\n\nSuccess in % with 95 % Wilson intervals, {preset.train_seeds} training "
              f"seeds x {preset.trials} "
              f"trials per cell (test seeds {preset.test_seed0}+, fresh start states: object within "
              f"+-{' / '.join(f'{j * 1e3:.0f}' for j in jitters)} mm of the pick centre per axis, any "
              "yaw). 'paper' is the paper's Pick/Move/Place/Total for the same cell. Forces: median over "
              "the cell's trials. Executions chosen on validation seeds " + ", ".join(
                  f"{v}: {describe_execution(sel[v]['execution'])}" for v in variants if v in sel) + ".")
    md = rep.markdown(summary, variants, header)
    (out / "results.md").write_text(md)
    rep.plot(summary, variants, order, out / "results.png",
             f"unimanual pick-and-place, --preset {preset.name}: total success (95 % Wilson), "
             "paper as diamonds")
    hard = torque.plot_hardness(trials, order, out / "torque_hardness.png")
    cons = torque.plot_consistency(trials, out / "torque_consistency.png")
    write_json(out / "results.json", {"preset": preset.name, "settings": settings or {},
                                      "variants": list(variants), "objects": order,
                                      "trials": len(trials), "expected_trials": expected,
                                      "start_state": spread, "selection": sel, "summary": summary,
                                      "torque": {"hardness": hard, "consistency": cons},
                                      "timings_s": timings.all()})
    say(md)
    say(f"results: {out / 'results.md'}, {out / 'results.json'}, {out / 'results.png'}, "
        f"{out / 'torque_hardness.png'}, {out / 'torque_consistency.png'}")
    return summary


# ------------------------------------------------------------------------------------------ helpers


def _file_objects(path: Path | None) -> list[str]:
    if path is None:
        return []
    from sim.object_file import register_objects_file

    return register_objects_file(path)


PAPER_OBJECTS = ("foam_ball", "softball", "table_tennis_ball", "eye_cream", "canele", "soccer_ball",
                 "honey_bottle", "bell_pepper", "glue_jar")  # the paper's Tab. "Detail of ... Objects"


def _objects(preset: Any, extra: list[str]) -> list[str]:
    base = list(preset.objects) if preset.objects is not None else list(PAPER_OBJECTS)
    return base + [o for o in extra if o not in base]


_read_json = read_json
_Timings = Timings
