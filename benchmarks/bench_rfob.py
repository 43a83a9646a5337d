"""`biact bench rfob`: how well the follower's reaction-force observer reads the gripper's contact torque,
with ideal sensing and with each departure of a real XM430 from the controller's model, one at a time and
all together (sim.motor_model.Sensing).

Every row runs the same scripted bilateral teleop episodes (objects x seeds, the same start states) and
compares the follower's RFOB on the gripper (joint 5, the paper's) with MuJoCo's true contact torque:
- RMS error over the grasp (ticks where the true torque exceeds 10 % of its peak), % of the true peak, median
  over the episodes;
- bias of the steady grasp: (median RFOB - median true) / median true while carrying, median over episodes;
- the steady grasp torque the operator ended up with (the operator feels the leader's RFOB, so sensing
  changes the grip itself), and the success of the episodes.
Accuracy figures, not timings: the machine's load does not change them.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from common.report import print_table

DEFAULT_OBJECTS = "foam_ball,softball,table_tennis_ball,canele,glue_jar,honey_bottle"


def conditions() -> list[tuple[str, object]]:
    """(label, Sensing): ideal, each departure alone, then the full XM430 profile."""
    from sim.motor_model import Sensing

    full = Sensing.xm430()
    ideal = Sensing.ideal()
    return [
        ("ideal (quantization only)", ideal),
        (f"+ current noise {full.current_noise_lsb:g} LSB",
         dataclasses.replace(ideal, current_noise_lsb=full.current_noise_lsb)),
        (f"+ current lag {full.current_tau * 1e3:g} ms",
         dataclasses.replace(ideal, current_tau=full.current_tau)),
        (f"+ plant K_t +-{full.k_t_spread:.0%}", dataclasses.replace(ideal, k_t_spread=full.k_t_spread)),
        (f"+ plant friction +-{full.friction_spread:.0%}",
         dataclasses.replace(ideal, friction_spread=full.friction_spread)),
        ("xm430 (all of the above)", full),
    ]


def run_condition(sensing, objects: list[str], seeds: list[int]) -> dict[str, float]:  # noqa: ANN001
    from biact.experiments.sim_session import SimSession, sim_rig_config
    from sim.tasks.metrics import rfob_error, steady_grasp_torque, true_grasp_torque

    errs, biases, grips, ok = [], [], [], 0
    for obj in objects:
        session = SimSession(sim_rig_config(pace="realtime"), object_name=obj)  # the arm driver's own rig
        session.world.set_sensing(sensing)
        for seed in seeds:
            run = session.teleop_episode(f"{obj}_{seed}", seed, record=True, true_torque=True)
            ep, stages = run.data, run.stages
            rms, peak = rfob_error(ep)
            if peak > 0:
                errs.append(100.0 * rms / peak)
            est, true = steady_grasp_torque(ep), true_grasp_torque(ep)
            if np.isfinite(est) and np.isfinite(true) and true > 0:
                biases.append(100.0 * (est - true) / true)
                grips.append(true)
            ok += int(all(stages.get(s) for s in ("pick", "move", "place")))
        session.close()
    return {"rms_pct": float(np.median(errs)) if errs else float("nan"),
            "rms_pct_max": float(np.max(errs)) if errs else float("nan"),
            "bias_pct": float(np.median(biases)) if biases else float("nan"),
            "bias_pct_max": float(np.max(np.abs(biases))) if biases else float("nan"),
            "grip": float(np.median(grips)) if grips else float("nan"),
            "ok": ok, "n": len(objects) * len(seeds)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--objects", default=DEFAULT_OBJECTS, metavar="A,B,...",
                        help=f"objects, or 'all' (default {DEFAULT_OBJECTS})")
    parser.add_argument("--seeds", type=int, default=2, metavar="N", help="episodes per object (default 2)")


def run(args: argparse.Namespace) -> int:
    from sim.objects import OBJECTS

    objects = list(OBJECTS) if args.objects == "all" else [s.strip() for s in args.objects.split(",")]
    for o in objects:
        if o not in OBJECTS:
            raise SystemExit(f"--objects: unknown object '{o}' (allowed: {', '.join(OBJECTS)})")
    seeds = list(range(args.seeds))
    rows = []
    t0 = time.perf_counter()
    for label, sensing in conditions():
        r = run_condition(sensing, objects, seeds)
        rows.append((label, f"{r['rms_pct']:.1f}", f"{r['rms_pct_max']:.1f}", f"{r['bias_pct']:+.1f}",
                     f"{r['bias_pct_max']:.1f}", f"{r['grip']:.3f}", f"{r['ok']}/{r['n']}"))
        print(f"  {label}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
    print()
    print_table(f"Gripper RFOB vs MuJoCo's true contact torque: {len(objects)} objects x {len(seeds)} "
                "scripted teleop episodes per row",
                ("sensing", "RMS % of peak (median)", "max", "steady bias % (median)", "max |bias|",
                 "grip N*m", "success"), rows)
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
