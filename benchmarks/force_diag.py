"""Why does a force-aware Bi-ACT do better or worse than a position-only one? Figures that separate what the
network predicts from how the arm driver executes it (issue 13).

Two checks, side by side for every checkpoint given:

* `openloop` (no physics): the recorded follower state and images of demonstrations go in, every `--stride`
  samples; each chunk's rows are compared with what the recorded leader did (policy_server.open_loop). Besides
  the per-field, per-joint RMSE it prints the gripper during the recorded grasp (samples where the leader's
  gripper torque is past `--grip-nm`): the recorded leader angle and torque next to the predicted ones, so
  one sees whether the predicted gripper closes and squeezes at all.
* `closedloop` (lockstep sim, the `biact eval` path): trials of each checkpoint under an execution mode:
  `as-trained` (its chunks as they come: full chunks run the bilateral follower law, position-only chunks the
  position law), `pos-only` (a full checkpoint's chunks stripped to their angles, so the same predicted
  angles run under the position law) or `path-vel` (the bilateral law, with the derivative of the
  predicted angles as the velocity reference instead of the predicted velocity rows, as the position law
  gets it: the arm driver's [rigs.<rig>.chunks] path_velocity). `--robot-config` runs
  the trials with another controller config; `--arm-kp-scale` and `--arm-kf` derive one that changes the
  follower law on joints 1-4 only (the gripper keeps the 4ch law). If a force model does as well as
  the position-only model once its angles run under the position law, the difference lies in the execution,
  not in what was learned. Per trial it prints the outcome, the contact figures and the gripper: the lowest
  predicted angle (row 0 of every chunk), the follower's lowest angle, the largest predicted squeeze, the
  arm's tracking error (follower against the executed reference, joints 1-4, median over the autonomous
  ticks) and how close the follower's tool centre came to the object's centre, split at that tick into the
  part to the side and the height above it (a miss that stops above reads differently from one beside).
  `--start-jitter-mm 25` starts the objects as the unimanual protocol does (the task's default otherwise); the
  demonstrations' own seeds then replay the start states a checkpoint was trained on, so training starts
  against validation starts separates a model that has not fitted its data from one that does not generalize.

    python -m benchmarks.force_diag openloop --checkpoint RUN/checkpoints/biact/seed0 \\
        RUN/checkpoints/biact-noforce/seed0 --episodes RUN/demos/omx/foam_ball_seed0002.mcap
    python -m benchmarks.force_diag closedloop --checkpoint RUN/checkpoints/biact/seed0 \\
        --exec as-trained,pos-only --objects foam_ball --seeds 500-504 --plot /tmp/grip.png
    # the arm joints as the position law runs them, the gripper under the 4ch law with the predicted torque
    python -m benchmarks.force_diag closedloop --checkpoint RUN/checkpoints/biact/seed0 \\
        --exec path-vel --arm-kp-scale 2 --arm-kf 0 --objects foam_ball --seeds 500-509

Closed-loop trials are lockstep, so their outcomes do not depend on the machine's load (only the wall time
does). The open-loop figures are deterministic for a checkpoint and episode.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from common.entry import hw_size, standalone_main
from common.errors import BiactError

log = logging.getLogger("force_diag")

EXEC_MODES = ("as-trained", "pos-only", "path-vel")
GRIPPER = -1  # the gripper is the last joint of the OpenMANIPULATOR-X


# ------------------------------------------------------------------------------------------ open loop

def grasp_figures(leader: np.ndarray, pred_row0: np.ndarray, grip_nm: float) -> dict[str, float]:
    """Gripper figures over the recorded grasp. leader [T, 3, J] (the recorded leader at the steps the rows
    are for), pred_row0 [T, 3, J] (the prediction for the same steps). Grasp = the leader's gripper torque
    past grip_nm (the scripted hand squeezes with a positive leader torque)."""
    tau = leader[:, 2, GRIPPER]
    grasp = tau > grip_nm
    out = {"grasp_steps": int(grasp.sum())}
    if not grasp.any():
        return out
    out["leader_pos_grasp"] = float(np.median(leader[grasp, 0, GRIPPER]))
    out["pred_pos_grasp"] = float(np.median(pred_row0[grasp, 0, GRIPPER]))
    out["leader_tau_grasp"] = float(np.median(tau[grasp]))
    out["pred_tau_grasp"] = float(np.median(pred_row0[grasp, 2, GRIPPER]))
    out["leader_pos_open"] = float(np.median(leader[~grasp, 0, GRIPPER])) if (~grasp).any() else math.nan
    out["pred_pos_open"] = float(np.median(pred_row0[~grasp, 0, GRIPPER])) if (~grasp).any() else math.nan
    return out


def _predictor(runner: Any, ep: Any, row0: dict[int, np.ndarray]) -> Any:
    """Sample index -> the chunk [k, 3, J] for the recorded follower state and frames there; row 0 kept."""
    from policy_server.observation import ArmObservation, Observation

    arm, cams = runner.cfg.arms[0], runner.cfg.cameras

    def predict(i: int) -> np.ndarray:
        a = ArmObservation(*(ep.follower[i, r] for r in range(3)))
        images = {c: ep.images[c][ep.frame_index[c][i]] for c in cams}
        ref = runner.predict(Observation(int(ep.t_ns[i]), {arm: a}, images)).ref[arm]
        row0[i] = ref[0]
        return ref

    return predict


def _open_loop(args: argparse.Namespace) -> int:
    from policy_server.dataset import load_episodes
    from policy_server.open_loop import score
    from policy_server.runner import PolicyRunner

    rows_out = []
    for ck in args.checkpoint:
        runner = PolicyRunner(ck)
        cfg = runner.cfg
        eps = load_episodes(list(args.episodes), cameras=list(cfg.cameras), image_size=tuple(cfg.image_size),
                            dabi=False)
        for ep in eps:
            if list(ep.joints) != list(cfg.joints):
                raise BiactError(f"{ep.source}: joints {ep.joints}, checkpoint {ck} has {cfg.joints}")
            row0: dict[int, np.ndarray] = {}
            res = score(ep, _predictor(runner, ep, row0), k=cfg.chunk_size, fields=runner.fields,
                        stride=args.stride, model=runner.model_id)
            # the recorded leader's own velocity against its angle's derivative (arm joints)
            lead_path = np.diff(ep.leader[1:, 0, :GRIPPER], axis=0) / (cfg.dt_ns * 1e-9)
            lead_vel = ep.leader[1:-1, 1, :GRIPPER]
            rec_corr = float(np.median([np.corrcoef(lead_vel[:, j], lead_path[:, j])[0, 1]
                                        for j in range(lead_path.shape[1])]))
            idx = np.array(sorted(row0))
            g = grasp_figures(ep.leader[idx + 1], np.stack([row0[i] for i in idx]), args.grip_nm)
            rec = {"checkpoint": str(ck), "variant": cfg.variant, "episode": ep.name,
                   "rmse": res.rmse, "rmse_gripper": {f: res.rmse_joint[f][ep.joints[GRIPPER]]
                                                      for f in res.fields},
                   "recorded_vel_path_corr": rec_corr,
                   "rmse_arm_pos": float(np.sqrt(np.mean([res.rmse_joint["pos"][j] ** 2
                                                          for j in ep.joints[:GRIPPER]]))),
                   **g}
            rows_out.append(rec)
    print(f"open loop: row 0 of a chunk every {args.stride} samples vs the recorded leader; grasp = "
          f"leader gripper torque > {args.grip_nm} N*m")
    head = (f"{'variant':<14} {'episode':<24} {'arm pos':>8} {'grip pos':>8} {'grip tau':>8} | "
            f"{'open: rec/pred':>15} {'grasp: rec/pred rad':>20} {'grasp: rec/pred N*m':>20}")
    print(head)
    print("-" * len(head))
    for r in rows_out:
        g = {k: r.get(k, math.nan) for k in ("leader_pos_open", "pred_pos_open", "leader_pos_grasp",
                                            "pred_pos_grasp", "leader_tau_grasp", "pred_tau_grasp")}
        print(f"{r['variant']:<14} {r['episode']:<24} {r['rmse_arm_pos']:>8.4f} "
              f"{r['rmse_gripper']['pos']:>8.4f} {r['rmse_gripper'].get('tau', math.nan):>8.4f} | "
              f"{g['leader_pos_open']:>7.3f}/{g['pred_pos_open']:<7.3f} "
              f"{g['leader_pos_grasp']:>10.3f}/{g['pred_pos_grasp']:<9.3f} "
              f"{g['leader_tau_grasp']:>10.3f}/{g['pred_tau_grasp']:<9.3f}")
    print("(RMSE: arm pos rad over joints 1-4, gripper pos rad, gripper tau N*m; medians over the samples)")
    corr = [r["recorded_vel_path_corr"] for r in rows_out]
    print(f"recorded leader velocity vs its angle's derivative (arm joints, median correlation): "
          f"{np.median(corr):.3f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows_out, indent=1))
        print(f"figures: {args.json}")
    return 0


# ------------------------------------------------------------------------------------------ closed loop

class LoggedPolicy:
    """A PolicyRunner's chunks as the evaluation asks for them, logged (observation in, chunk out) and, in
    `pos-only`, stripped to their angles (fields ["pos"], zeros elsewhere, as a position variant serves)."""

    def __init__(self, runner: Any, exec_mode: str) -> None:
        if exec_mode not in EXEC_MODES:
            raise BiactError(f"--exec {exec_mode!r}: allowed {', '.join(EXEC_MODES)}")
        self.runner = runner
        self.cfg = runner.cfg
        self.model_id = runner.model_id
        self.recurrent = runner.recurrent
        self.pos_only = exec_mode == "pos-only"
        self.fields = ["pos"] if self.pos_only else list(runner.fields)
        self.obs_pos: list[np.ndarray] = []
        self.obs_tau: list[np.ndarray] = []
        self.chunks: list[np.ndarray] = []  # [k, 3, J] as predicted (before any stripping)

    def check(self, obs: Any) -> str | None:
        return self.runner.check(obs)

    def reset(self, stream: str | None = None) -> None:
        self.runner.reset(stream)

    def clear(self) -> None:
        self.obs_pos.clear()
        self.obs_tau.clear()
        self.chunks.clear()

    def predict(self, obs: Any) -> Any:
        ch = self.runner.predict(obs)
        arm = self.cfg.arms[0]
        self.obs_pos.append(np.array(obs.arms[arm].pos, dtype=np.float64))
        self.obs_tau.append(np.array(obs.arms[arm].tau, dtype=np.float64))
        self.chunks.append(np.array(ch.ref[arm], dtype=np.float64))
        if self.pos_only:
            ref = {a: np.ascontiguousarray(r.copy()) for a, r in ch.ref.items()}
            for r in ref.values():
                r[:, 1:, :] = 0.0
            return dataclasses.replace(ch, fields=["pos"], ref=ref)
        return ch


def trial_figures(pol: LoggedPolicy, trace: dict[str, list]) -> dict[str, float]:
    """Gripper and tracking figures of one closed-loop trial from its chunk log and per-tick trace."""
    chunks = np.stack(pol.chunks) if pol.chunks else np.zeros((0, 1, 3, 1))
    fpos = np.asarray(trace.get("follower_pos", []), dtype=np.float64)
    rpos = np.asarray(trace.get("reference_pos", []), dtype=np.float64)
    out: dict[str, float] = {"chunks": len(pol.chunks)}
    if len(chunks) and "vel" in pol.runner.fields and chunks.shape[1] > 1 and not pol.runner.recurrent:
        # do the predicted velocity rows agree with the predicted angles' own derivative (arm joints)? (Not
        # for a recurrent model: its chunk is one step held, so its angle rows have no derivative.)
        path = np.diff(chunks[:, :, 0, :GRIPPER], axis=1) / (pol.cfg.dt_ns * 1e-9)
        vel = chunks[:, :-1, 1, :GRIPPER]
        ratio = vel.std(axis=(0, 1)) / np.maximum(path.std(axis=(0, 1)), 1e-9)
        corr = [np.corrcoef(vel[..., j].ravel(), path[..., j].ravel())[0, 1] for j in range(path.shape[-1])]
        out["vel_rows_to_path_std"] = float(np.median(ratio))
        out["vel_rows_path_corr"] = float(np.median(corr))
    if len(chunks):
        out["pred_grip_min_rad"] = float(chunks[:, 0, 0, GRIPPER].min())
        out["pred_grip_tau_max_nm"] = float(chunks[:, 0, 2, GRIPPER].max()) if "tau" in pol.runner.fields \
            else math.nan
    if len(fpos):
        out["follower_grip_min_rad"] = float(fpos[:, GRIPPER].min())
    offset = np.asarray(trace.get("ee_object_m", []), dtype=np.float64).reshape(-1, 3)
    if len(offset):  # at the closest approach: how far, and how much of it is to the side and above
        i = int(np.argmin(np.linalg.norm(offset, axis=1)))
        out["ee_object_min_mm"] = float(np.linalg.norm(offset[i]) * 1e3)
        out["ee_object_side_mm"] = float(np.linalg.norm(offset[i, :2]) * 1e3)
        out["ee_object_above_mm"] = float(offset[i, 2] * 1e3)
    if len(rpos) and len(rpos) == len(fpos):
        live = np.isfinite(rpos).all(axis=1)
        if live.any():
            err = np.abs(fpos[live, :GRIPPER] - rpos[live, :GRIPPER]).max(axis=1)
            out["arm_track_err_mrad"] = float(np.median(err) * 1e3)
    return out


def arm_gains_config(source: Path, out: Path, *, kp_scale: float, kf: float | None) -> Path:
    """A copy of the robot config `source` with joints j1-j4 (not the gripper) changed: kp and kd times
    kp_scale (2 = the follower's J_n/2*K_p of the 4ch law at the position law's J_n*K_p), and kf set when
    given (0 = no force channel on the arm joints). Written to `out`; returns it."""
    import re

    from services.arm_driver.control import load_robot_config

    text = source.read_text()
    parts = re.split(r"(?m)^(?=\[)", text)
    cfg = load_robot_config(source)
    arm = {f"[joints.{j}]" for j in cfg.joints[:GRIPPER]}
    g = {j: cfg.gains[i] for i, j in enumerate(cfg.joints)}

    def edit(part: str) -> str:
        head = part.split("\n", 1)[0].strip()
        if head not in arm:
            return part
        gains = g[head[len("[joints."):-1]]
        kf_line = f"kf = {kf if kf is not None else gains.kf!r}\n"
        body = re.sub(r"(?m)^(kp|kd|kf)\s*=.*\n", "", part.split("\n", 1)[1])
        return (f"{head}\nkp = {gains.kp * kp_scale!r}\nkd = {gains.kd * kp_scale!r}\n{kf_line}" + body)

    out.write_text("".join(edit(p) for p in parts))
    load_robot_config(out)  # the result must still be a valid config
    return out


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = (int(v) for v in part.split("-"))
            out.extend(range(lo, hi + 1))
        elif part:
            out.append(int(part))
    if not out:
        raise BiactError(f"--seeds {text!r}: no seeds (e.g. 500-509 or 500,503)")
    return out


def _closed_loop(args: argparse.Namespace) -> int:
    from biact.experiments.evaluate import EvalRig, check_compatible, execution_for, load_runner

    modes = [m.strip() for m in args.exec.split(",") if m.strip()]
    for m in modes:
        if m not in EXEC_MODES:
            raise BiactError(f"--exec {m!r}: allowed {', '.join(EXEC_MODES)}")
    objects = [o.strip() for o in args.objects.split(",") if o.strip()]
    seeds = _seeds(args.seeds)
    jitter = None
    if args.start_jitter_mm is not None:
        from sim.tasks.pick_place import start_jitter_from

        try:  # checked before any checkpoint loads, with the task's own rule
            jitter = start_jitter_from(args.start_jitter_mm * 1e-3)
        except ValueError as e:
            raise BiactError(f"--start-jitter-mm {args.start_jitter_mm:g}: {e}") from None
    records: list[dict[str, Any]] = []
    traces: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    robot_config = str(args.robot_config) if args.robot_config else None
    if args.arm_kp_scale != 1.0 or args.arm_kf is not None:
        import tempfile

        from services.arm_driver.control import load_robot_config

        src = Path(load_robot_config(robot_config or "omx").source)
        tmp = Path(tempfile.mkdtemp(prefix="force_diag_")) / "robot.toml"
        robot_config = str(arm_gains_config(src, tmp, kp_scale=args.arm_kp_scale, kf=args.arm_kf))
        log.info("robot config %s: arm kp, kd x %g, arm kf %s", robot_config, args.arm_kp_scale,
                 "as configured" if args.arm_kf is None else f"{args.arm_kf:g}")
    for ck in args.checkpoint:
        runner = load_runner(Path(ck))
        cfg_chunks = execution_for(runner.meta)
        for mode in modes:
            if mode in ("pos-only", "path-vel") and list(runner.fields) == ["pos"]:
                continue  # already position-only: as-trained is the same thing
            pol = LoggedPolicy(runner, mode)
            # path-vel: the arm driver's own option (ChunkConfig.path_velocity), chunks as they come
            pv = cfg_chunks.path_velocity or mode == "path-vel"
            chunks = dataclasses.replace(cfg_chunks, path_velocity=pv)
            label = f"{runner.cfg.variant}/{mode}"
            for obj in objects:
                rig = EvalRig("pick_place", obj, runner.cfg.arms[0], render_size=tuple(args.render),
                              chunk_cfg=chunks,
                              robot_config=robot_config)
                try:
                    check_compatible(pol, list(rig.joints), rig.cameras, str(ck))
                    for seed in seeds:
                        pol.clear()
                        trace: dict[str, list] = {}
                        r = rig.run_episode(pol, seed, label=label, max_s=args.max_s, trace=trace,
                                            start_jitter_m=jitter)
                        phys = dict(getattr(r, "physics", {}) or {})
                        rec = {"checkpoint": str(ck), "label": label, "object": obj, "seed": seed,
                               "success": r.success, "failure": r.failure, "stages": r.stages, "law": r.law,
                               "peak_grip_n": phys.get("peak_grip_force_n", math.nan),
                               "first_touch_s": phys.get("first_touch_s", math.nan),
                               "held_s": phys.get("held_s", math.nan), "damage": phys.get("damage", ""),
                               **trial_figures(pol, trace)}
                        records.append(rec)
                        traces.setdefault(label, []).append(
                            (np.stack(pol.chunks)[:, 0, :, GRIPPER] if pol.chunks else np.zeros((0, 3)),
                             np.stack(pol.obs_pos)[:, GRIPPER] if pol.obs_pos else np.zeros(0),
                             np.stack(pol.obs_tau)[:, GRIPPER] if pol.obs_tau else np.zeros(0)))
                        log.info("%s %s seed %d: %s %s", label, obj, seed, "ok" if r.success else "--",
                                 r.failure)
                finally:
                    rig.close()
    _print_closed(records)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1, default=float))
        print(f"figures: {args.json}")
    if args.plot:
        _plot(traces, args.plot)
        print(f"plot: {args.plot}")
    return 0


def _print_closed(records: list[dict[str, Any]]) -> None:
    head = (f"{'execution':<26} {'object':<10} {'seed':>5} {'ok':>3} {'failure':<24} {'touch s':>7} "
            f"{'peak N':>7} {'min th^ grip':>12} {'min th grip':>11} {'max tau^':>8} {'arm err mrad':>12} "
            f"{'ee-obj mm':>9} {'side':>5} {'above':>5}")
    print(head)
    print("-" * len(head))
    for r in records:
        g = {k: r.get(k, math.nan) for k in ("pred_grip_min_rad", "follower_grip_min_rad",
                                            "pred_grip_tau_max_nm", "arm_track_err_mrad",
                                            "ee_object_min_mm", "ee_object_side_mm",
                                            "ee_object_above_mm")}
        print(f"{r['label']:<26} {r['object'][:10]:<10} {r['seed']:>5} {'y' if r['success'] else 'n':>3} "
              f"{r['failure'][:24]:<24} {r['first_touch_s']:>7.2f} {r['peak_grip_n']:>7.2f} "
              f"{g['pred_grip_min_rad']:>12.3f} {g['follower_grip_min_rad']:>11.3f} "
              f"{g['pred_grip_tau_max_nm']:>8.3f} {g['arm_track_err_mrad']:>12.2f} "
              f"{g['ee_object_min_mm']:>9.1f} {g['ee_object_side_mm']:>5.1f} {g['ee_object_above_mm']:>5.1f}")
    print("\nper execution (median over trials):")
    for label in dict.fromkeys(r["label"] for r in records):
        rs = [r for r in records if r["label"] == label]
        ok = sum(r["success"] for r in rs)
        touched = sum(r["first_touch_s"] >= 0 for r in rs)
        med = {k: float(np.nanmedian([r.get(k, math.nan) for r in rs]))
               for k in ("peak_grip_n", "pred_grip_min_rad", "follower_grip_min_rad", "arm_track_err_mrad",
                         "ee_object_min_mm", "ee_object_side_mm", "ee_object_above_mm")}
        vr = [r["vel_rows_to_path_std"] for r in rs if "vel_rows_to_path_std" in r]
        if vr:
            print(f"  {label:<26} predicted velocity rows vs the predicted angles' derivative (arm joints, "
                  f"median): std ratio {np.median(vr):.2f}, correlation "
                  f"{np.median([r['vel_rows_path_corr'] for r in rs]):.2f}")
        print(f"  {label:<26} success {ok}/{len(rs)}, touched {touched}/{len(rs)}, peak grip "
              f"{med['peak_grip_n']:.2f} N, min predicted gripper {med['pred_grip_min_rad']:.3f} rad, "
              f"min follower gripper {med['follower_grip_min_rad']:.3f} rad, arm tracking "
              f"{med['arm_track_err_mrad']:.2f} mrad, closest tool centre to object "
              f"{med['ee_object_min_mm']:.1f} mm ({med['ee_object_side_mm']:.1f} to the side, "
              f"{med['ee_object_above_mm']:.1f} above)")


def _plot(traces: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(traces), figsize=(5 * len(traces), 6), squeeze=False, sharey="row")
    for c, (label, runs) in enumerate(traces.items()):
        for n, (pred, fpos, ftau) in enumerate(runs):
            t = np.arange(len(fpos)) * 0.1  # one observation per replan of ACT's execution
            kw = {"alpha": 0.6, "lw": 0.8}
            first = n == 0
            axes[0, c].plot(t, pred[:, 0], color="tab:red", label="predicted leader" if first else None, **kw)
            axes[0, c].plot(t, fpos, color="black", label="follower" if first else None, **kw)
            axes[1, c].plot(t, pred[:, 2], color="tab:red", label="predicted leader" if first else None, **kw)
            axes[1, c].plot(t, ftau, color="black", label="follower (RFOB)" if first else None, **kw)
        axes[0, c].set_title(label, fontsize=9)
        axes[1, c].set_xlabel("observation (every chunk) [s]")
    axes[0, 0].set_ylabel("gripper angle [rad]")
    axes[1, 0].set_ylabel("gripper torque [N*m]")
    axes[0, 0].legend(fontsize=8)
    axes[1, 0].legend(fontsize=8)
    fig.suptitle("gripper in closed loop: row 0 of every chunk vs the follower at the observation",
                 fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ entry

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("check", choices=("openloop", "closedloop"), help="which check (module docstring)")
    parser.add_argument("--checkpoint", nargs="+", required=True, type=Path, help="checkpoint folders")
    parser.add_argument("--episodes", nargs="+", type=Path, default=[],
                        help="openloop: recorded demonstrations (MCAP)")
    parser.add_argument("--stride", type=int, default=5, help="openloop: one observation every N samples")
    parser.add_argument("--grip-nm", type=float, default=0.05,
                        help="openloop: leader gripper torque (N*m) past which a sample counts as grasping")
    parser.add_argument("--exec", default="as-trained,pos-only",
                        help=f"closedloop: execution modes, comma-separated, of {', '.join(EXEC_MODES)}")
    parser.add_argument("--objects", default="foam_ball,softball",
                        help="closedloop: objects, comma-separated")
    parser.add_argument("--seeds", default="500-504", help="closedloop: start seeds, e.g. 500-509")
    parser.add_argument("--max-s", type=float, default=12.0, help="closedloop: sim seconds per trial")
    parser.add_argument("--start-jitter-mm", type=float,
                        help="closedloop: the object's start spread per axis in mm (25: the unimanual "
                        "protocol's; default the task's own)")
    parser.add_argument("--render", type=hw_size, default=(128, 224),
                        help="closedloop: camera render size HxW (the unimanual fast preset's)")
    parser.add_argument("--robot-config", type=Path,
                        help="closedloop: controller config TOML for the rig (default the robot's own)")
    parser.add_argument("--arm-kp-scale", type=float, default=1.0,
                        help="closedloop: multiply kp and kd of joints 1-4 (2: the follower law's position "
                        "loop as stiff as the position law's)")
    parser.add_argument("--arm-kf", type=float,
                        help="closedloop: kf of joints 1-4 (0: no force channel there)")
    parser.add_argument("--json", type=Path, help="write the figures as JSON")
    parser.add_argument("--plot", type=Path, help="closedloop: PNG of the gripper, predicted vs follower")


def run(args: argparse.Namespace) -> int:
    if args.check == "openloop":
        if not args.episodes:
            raise BiactError("openloop needs --episodes")
        return _open_loop(args)
    return _closed_loop(args)


def main(argv: list[str] | None = None) -> int:
    return standalone_main("force_diag", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
