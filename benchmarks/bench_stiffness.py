"""`biact bench stiffness`: the hardness of the nine objects as the OMX fingers feel it.

Each object is squeezed by the follower's own gripper (sim.tasks.squeeze: a gentle close, then a slow torque
ramp in current mode) and two stiffnesses are fitted over 2-6 N of finger force: the one felt at a finger
(force against finger travel, what a sensorless observer plus an encoder see) and the contact's own (force
against penetration). Beside them, the documented value each object was given (docs/physics.md) and the
paper's hardness class; the last column says whether the felt stiffness keeps the classes in order.
Physics figures, not timings: the machine's load does not change them.
"""

from __future__ import annotations

import argparse

from common.report import print_table


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--objects", default="all", metavar="A,B,...", help="objects (default all nine)")


def run(args: argparse.Namespace) -> int:
    from sim.object_spec import HARDNESS_CLASSES
    from sim.objects import OBJECTS
    from sim.tasks.squeeze import measure_stiffness

    names = list(OBJECTS) if args.objects == "all" else [s.strip() for s in args.objects.split(",")]
    for n in names:
        if n not in OBJECTS:
            raise SystemExit(f"--objects: unknown object '{n}' (allowed: {', '.join(OBJECTS)})")
    names.sort(key=lambda n: (HARDNESS_CLASSES.index(OBJECTS[n].hardness), OBJECTS[n].stiffness_n_per_m))
    results = {n: measure_stiffness(n) for n in names}
    felt = {n: r.stiffness_n_per_m for n, r in results.items()}
    rows = []
    for n in names:
        o, r = OBJECTS[n], results[n]
        cls = HARDNESS_CLASSES.index(o.hardness)
        softer = [felt[m] for m in names if HARDNESS_CLASSES.index(OBJECTS[m].hardness) < cls]
        harder = [felt[m] for m in names if HARDNESS_CLASSES.index(OBJECTS[m].hardness) > cls]
        in_order = (not softer or felt[n] > max(softer)) and (not harder or felt[n] < min(harder))
        travel = r.travel_mm_at.get(4.0)
        rows.append((n, o.hardness, f"{o.stiffness_n_per_m:,.0f}", f"{r.contact_stiffness_n_per_m:,.0f}",
                     f"{r.stiffness_n_per_m:,.0f}", "-" if travel is None else f"{travel:.2f}",
                     "yes" if in_order else "NO"))
    print_table("Stiffness at one OMX finger, fitted over 2-6 N (N/m)",
                ("object", "paper class", "documented", "contact", "felt at finger", "travel @4 N mm",
                 "class order"), rows)
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
