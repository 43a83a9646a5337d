"""`biact sim self-collision`: where an arm's links touch each other in MuJoCo, and whether the robot config's
keep-out planes (control/config.py [[keepout]]) keep the arm out of it.

It samples joint configurations uniformly over the robot config's joint box (pos_min..pos_max, motor space),
measures the clearance of every self-contact geom pair MuJoCo collides (sim.self_collision) and prints:
- the colliding set: the fraction of the box nearer contact than --clearance, per body pair, and the joint
  ranges it spans. Configurations that put a link through the surface the base stands on are left out (the
  table stops the arm there first: that is contact with the world, not with itself), and so are pairs whose
  gap is the same in every configuration (a joint's own bearing faces, such as the OMX base and link 1);
- the keep-out check: how much of the box the planes exclude and how much their soft walls (walls.margin)
  reach, whether any allowed configuration is near contact, and the clearance on each plane itself and
  walls.margin inside it (configurations sampled on the plane: the wall holds the arm on its allowed side, so
  that is the clearance the keep-out guarantees). Exit status 1 if an allowed configuration is nearer
  contact than --clearance;
- with --fit J1,J2,..: the one plane over those joints that has every near-contact configuration past it
  and cuts the least of the rest, its offset then lowered until every configuration sampled on it is at
  least --clearance from contact: a [[keepout]] table to paste into the config;
- with --plot PATH: projections of the colliding set and what the planes cut (PNG).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from services.arm_driver.control import RobotConfig, load_robot_config
from sim.self_collision import SelfContactProbe


class Sampler:
    """Clearances of a robot's self-contact pairs (the probe leaves fixed gaps out) over configurations."""

    def __init__(self, cfg: RobotConfig, probe: SelfContactProbe, q: np.ndarray) -> None:
        self.cfg, self.probe = cfg, probe
        self.q = q
        self.clear, self.floor = self.measure(q, progress=sys.stderr.isatty())
        self.names = np.array(probe.pair_names)

    def measure(self, q: np.ndarray, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """([N, P] clearance of every pair, [N] clearance to the floor) at configurations q [N, J]."""
        clear, floor = np.empty((len(q), len(self.probe.pairs))), np.empty(len(q))
        for i in tqdm(range(len(q)), desc="clearance", unit="pose", disable=not progress, mininterval=1.0):
            self.probe.clearance(q[i], clear[i])
            floor[i] = self.probe.floor_clearance(q[i])
        return clear, floor

    def nearest(self, q: np.ndarray) -> np.ndarray:
        """[N] the smallest clearance of a pair that can collide, +inf below the floor (unreachable)."""
        clear, floor = self.measure(q)
        out = clear.min(axis=1)
        out[floor < 0.0] = np.inf
        return out


def plane_distance(cfg: RobotConfig, q: np.ndarray) -> np.ndarray:
    """[N, K] distance (rad, along each unit normal) from configurations q [N, J] to each keep-out plane;
    negative past it."""
    normals, offsets = cfg.keepout_planes()
    return offsets - q @ normals.T


def on_plane(cfg: RobotConfig, normal: np.ndarray, offset: float, n: int, rng: np.random.Generator,
             others: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """n configurations in the joint box on the plane normal @ q = offset (and on the allowed side of the
    planes `others`, (normals, offsets)): uniform box samples projected onto it, those outside dropped."""
    lo, hi = cfg.array("pos_min"), cfg.array("pos_max")
    found: list[np.ndarray] = []
    for _ in range(200):
        q = rng.uniform(lo, hi, (4 * n, cfg.n))
        q += np.outer(offset - q @ normal, normal)
        ok = np.all((q >= lo) & (q <= hi), axis=1)
        if others is not None and len(others[1]):
            ok &= np.all(others[1] - q @ others[0].T >= -1e-12, axis=1)
        found.append(q[ok])
        if sum(len(f) for f in found) >= n:
            break
    return np.concatenate(found)[:n]


def fit_plane(sampler: Sampler, joints: list[str], clearance: float, boundary: int, rng: np.random.Generator,
              directions: int = 20_000) -> tuple[np.ndarray, float, float, float]:
    """(unit normal [J], offset, fraction of the reachable box it cuts, smallest clearance on it) of the plane
    over `joints` that has every near-contact sample past it and the fewest others, its offset lowered in
    steps of 0.01 rad until `boundary` configurations sampled on it are all at least `clearance` clear."""
    cfg, q = sampler.cfg, sampler.q
    nearest = sampler.clear.min(axis=1)
    reach = sampler.floor >= 0.0
    near = (nearest < clearance) & reach
    idx = [cfg.joints.index(j) for j in joints]
    dirs = rng.normal(size=(directions, len(idx)))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    proj = q[:, idx] @ dirs.T  # [N, D]
    offsets = proj[near].min(axis=0)  # through the nearest near-contact sample
    cut = ((proj >= offsets) & reach[:, None]).sum(axis=0) / max(int(reach.sum()), 1)
    best = int(np.argmin(cut))
    normal = np.zeros(cfg.n)
    normal[idx] = dirs[best]
    offset = float(np.floor(offsets[best] * 100) / 100)
    while True:
        worst = float(sampler.nearest(on_plane(cfg, normal, offset, boundary, rng)).min())
        if worst >= clearance:
            break
        offset -= 0.01
    cut_final = float((((q @ normal) > offset) & reach).sum() / max(int(reach.sum()), 1))
    return normal, offset, cut_final, worst


def _ranges(cfg: RobotConfig, q: np.ndarray) -> str:
    return ", ".join(f"{j} [{q[:, i].min():+.2f}, {q[:, i].max():+.2f}]" for i, j in enumerate(cfg.joints))


def _plot(path: Path, cfg: RobotConfig, q: np.ndarray, near: np.ndarray, reach: np.ndarray,
          dist: np.ndarray | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    normals, _ = cfg.keepout_planes()
    used = [j for j in range(cfg.n) if normals.size and np.any(normals[:, j] != 0)]
    pitch = used[:3] if len(used) >= 2 else list(range(1, min(4, cfg.n)))
    combos = [(a, b) for i, a in enumerate(pitch) for b in pitch[i + 1:]]
    fig, axes = plt.subplots(1, len(combos), figsize=(5 * len(combos), 4.6), squeeze=False)
    for ax, (a, b) in zip(axes[0], combos, strict=True):
        free = reach & ~near
        ax.scatter(q[free, a], q[free, b], s=1, c="0.85", label="clear")
        if dist is not None:
            cut = free & (dist.min(axis=1) < 0.0)
            ax.scatter(q[cut, a], q[cut, b], s=2, c="tab:orange", label="clear, kept out")
        ax.scatter(q[near, a], q[near, b], s=3, c="tab:red", label="near contact")
        ax.set_xlabel(f"{cfg.joints[a]} (rad)")
        ax.set_ylabel(f"{cfg.joints[b]} (rad)")
    axes[0][0].legend(loc="upper left", markerscale=4, fontsize=8)
    fig.suptitle(f"{cfg.name}: self-contact over the joint box (projections of the reachable samples)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="omx",
                        help="robot config name or TOML path (default omx); the model is sim.robots.<name>")
    parser.add_argument("--samples", type=int, default=60_000, help="configurations sampled over the box")
    parser.add_argument("--boundary", type=int, default=4_000,
                        help="configurations sampled on each keep-out plane and walls.margin inside it")
    parser.add_argument("--clearance", type=float, default=0.005,
                        help="m: nearer than this counts as near contact (default 5 mm)")
    parser.add_argument("--fit", default="", help="comma-separated joints: fit one plane over them")
    parser.add_argument("--plot", type=Path, default=None, help="write projections of the colliding set, PNG")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    cfg = load_robot_config(args.robot)
    fit = [j.strip() for j in args.fit.split(",") if j.strip()]
    for j in fit:
        if j not in cfg.joints:
            print(f"--fit: unknown joint {j!r} (allowed: {', '.join(cfg.joints)})", file=sys.stderr)
            return 2
    probe = SelfContactProbe(cfg.name)
    rng = np.random.default_rng(args.seed)
    q = rng.uniform(cfg.array("pos_min"), cfg.array("pos_max"), (args.samples, cfg.n))
    s = Sampler(cfg, probe, q)
    nearest = s.clear.min(axis=1)
    reach = s.floor >= 0.0
    near = (nearest < args.clearance) & reach
    mm = args.clearance * 1e3
    print(f"{cfg.name}: {len(probe.pairs)} self-contact geom pairs; {args.samples} configurations over the "
          f"joint box, {reach.mean():.1%} of them above the floor")
    print(f"  fixed gaps left out: {', '.join(probe.fixed_gaps) or 'none'}")
    print(f"  above the floor: in contact {np.mean((nearest < 0) & reach):.2%}, nearer than {mm:.0f} mm "
          f"{near.mean():.2%} of the box")
    for pair in sorted(set(s.names)):
        hit = (s.clear[:, s.names == pair].min(axis=1) < args.clearance) & reach
        if hit.any():
            print(f"    {pair:>16}: {hit.mean():6.2%}  {_ranges(cfg, q[hit])}")
    if near.any():
        print(f"  near contact spans {_ranges(cfg, q[near])}")
    status, dist = 0, None
    if cfg.keepout:
        normals, offsets = cfg.keepout_planes()
        dist = plane_distance(cfg, q)
        allowed = dist.min(axis=1) >= 0.0
        soft = allowed & (dist.min(axis=1) < cfg.walls.margin)
        print(f"keep-out: {len(cfg.keepout)} plane(s) in {cfg.source}: exclude "
              f"{np.mean(~allowed & reach):.2%} of the box above the floor, their soft walls reach "
              f"{np.mean(soft & reach):.2%} more")
        missed = allowed & near
        print(f"  allowed side: smallest clearance {nearest[allowed & reach].min() * 1e3:+.1f} mm; "
              f"{int(missed.sum())} of {int(near.sum())} near-contact samples allowed")
        if missed.any():
            status = 1
            print(f"  FAIL: allowed and near contact at {np.round(q[missed][np.argmin(nearest[missed])], 3)}")
        for k, plane in enumerate(cfg.keepout):
            for depth in (0.0, cfg.walls.margin):
                others = (np.delete(normals, k, axis=0), np.delete(offsets, k))
                qb = on_plane(cfg, normals[k], offsets[k] - depth, args.boundary, rng, others)
                cb = s.nearest(qb)
                cb = cb[np.isfinite(cb)]
                where = "on the plane" if depth == 0.0 else f"{depth:.2f} rad inside it"
                print(f"  {plane.name!r} {where}: {len(cb)} reachable samples, smallest clearance "
                      f"{cb.min() * 1e3:+.1f} mm, median {np.median(cb) * 1e3:.1f} mm")
                if cb.min() < args.clearance:
                    status = 1
                    print(f"  FAIL: {plane.name!r} is nearer contact than {mm:.0f} mm")
    else:
        print(f"keep-out: none in {cfg.source}")
        status = int(near.any())
    if fit:
        if not near.any():
            print("fit: no near-contact configuration to fit a plane to")
        else:
            normal, offset, cut, worst = fit_plane(s, fit, args.clearance, args.boundary, rng)
            coefs = ", ".join(f"{j} = {normal[cfg.joints.index(j)]:.4f}" for j in fit)
            print(f"fit: one plane over {', '.join(fit)}: cuts {cut:.2%} of the reachable box, smallest "
                  f"clearance on it {worst * 1e3:+.1f} mm")
            print(f'  [[keepout]]\n  name = "fit"\n  a = {{ {coefs} }}\n  b = {offset:.2f}')
    if args.plot is not None:
        _plot(args.plot, cfg, q, near, reach, dist)
        print(f"plot: {args.plot}")
    return status
