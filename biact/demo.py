"""`biact demo`: the whole Bi-ACT loop on the loopback sim deployment, end to end, with real services.

    1. collect  `biact up` starts a Zenoh router, the sim arm driver (MuJoCo world, 1 kHz 4-channel bilateral
                loop, scripted operator on the leader), the sim cameras and the recorder. Each teleoperated
                episode is started and stopped with EpisodeEvents, exactly as the operator console does, and
                the recorder writes one MCAP file per episode.
    2. train    a tiny Bi-ACT on those MCAP files (the dataset reads them back, DABI gives 10 phases each).
    3. evaluate `biact up` again, now with the policy server serving the checkpoint and the world in lockstep
                (it waits for chunks, so the CPU's slowness does not change the outcome). A new 1 s chunk
                answers every 0.1 s pause and the arm driver averages the overlapping ones (ACT's temporal
                ensembling, ENSEMBLE_M). Each autonomous episode is scored by the task, stage by stage.
    4. summary  episodes and their MCAP paths, the loss curve, and the stage success of both phases.

Everything talks over real Zenoh on loopback; nothing is faked. The numbers it prints are what happened.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common import keys
from common.entry import hw_size
from common.errors import BiactError
from common.messages import Clock, Command, EpisodeEvent
from common.transport import TransportConfig, TypedPublisher, TypedSubscriber, alive_now, open_session

log = logging.getLogger("biact.demo")

RIG = "omx"
ARM = "main"
STAGES = ("pick", "move", "place")
# ACT's temporal ensembling in the arm driver's chunk executor: every chunk that covers now is averaged with
# weights exp(-m*i), oldest first. The lockstep world pauses every 0.1 s of sim time and the policy server
# answers each pause, so a new 100-row chunk arrives every 10 rows and about ten overlap; m = 0.1 per chunk
# is ACT's 0.01 per step. Without it the plain takeover blend only ever executes the first 10 rows of each
# plan, the ones that lag most, and the demo's policy fails (docs/choices.md).
ENSEMBLE_M = 0.1
# sim seconds an autonomous episode holds at home between the scene's reset and the switch to autonomous
# (RigClient.run_episode says why); the world runs unpaced while it holds, so this costs little wall time
HOLD_BEFORE_AUTONOMOUS_S = 0.3


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    p.add_argument("--object", default="foam_ball", help="object of the pick-place task (default foam_ball)")
    p.add_argument("--episodes", type=int, default=20, help="teleoperated demonstrations to record")
    p.add_argument("--eval-episodes", type=int, default=5, help="autonomous episodes to score")
    p.add_argument("--train-steps", type=int, default=3000, help="optimizer steps of the tiny Bi-ACT")
    p.add_argument("--eval-seconds", type=float, default=14.0, help="sim seconds per autonomous episode")
    p.add_argument("--camera-fps", type=int, default=30, help="sim camera rate (the paper's cameras: 100)")
    p.add_argument(
        "--camera-size", type=hw_size, default="180x320", help="HxW the sim cameras render (default 180x320)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (others follow)")
    p.add_argument("--quick", action="store_true", help="a 2-episode, 150-step smoke run (a few minutes)")
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="evaluate this checkpoint only (skip recording and training)",
    )


# ---------------------------------------------------------------- deployment file


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_deployment(
    path: Path,
    *,
    port: int,
    recorder_dir: Path | None,
    checkpoint: Path | None,
    pace: str,
    operator: str,
    camera_fps: int,
    camera_size: tuple[int, int],
    robot: str = "omx",
    rig: str = RIG,
    task: str = "pick_place",
    arms: tuple[str, ...] = (ARM,),
    camera_names: tuple[str, ...] = ("overhead", "gripper"),
) -> Path:
    """A one-host loopback deployment like deploy/sim.toml, with the demo's settings. The defaults are the
    demo's OpenMANIPULATOR-X rig; `biact experiment bimanual` writes ALPHA-alpha's (robot "alpha", arms left
    and right, its task and four cameras)."""
    h, w = camera_size
    roles = (
        ["router", "arm", "camera"]
        + (["recorder"] if recorder_dir else [])
        + (["policy"] if checkpoint else [])
    )
    cameras = "".join(
        f"""
[cameras.{name}]
rig = "{rig}"
host = "local"
device = "sim"
width = {w}
height = {h}
fps = {camera_fps}
"""
        for name in camera_names
    )
    arm_tables = "".join(f"[rigs.{rig}.arms.{a}]\n" for a in arms)
    path.write_text(
        f"""# Written by `biact demo`: the loopback sim deployment for one phase of the demo.
[deployment]
name = "demo"
clock = "sim"

[hosts.local]
address = "127.0.0.1"
roles = {json.dumps(roles)}

[zenoh]
multicast_scouting = false
[zenoh.routers]
local = "tcp/127.0.0.1:{port}"

[rigs.{rig}]
host = "local"
robot = "{robot}"
backend = "sim"
task = "{task}"
pace = "{pace}"
operator = "{operator}"
world_rate_hz = {camera_fps}
[rigs.{rig}.chunks]
timeout_s = 0.3
blend_s = 0.05
ensemble_m = {ENSEMBLE_M}
{arm_tables}{cameras}
[policy]
host = "local"
checkpoint = "{checkpoint or ""}"
device = "cpu"
rigs = ["{rig}"]

[recorder]
host = "local"
dir = "{recorder_dir or ""}"
"""
    )
    return path


# ---------------------------------------------------------------- running services


class LiveDeployment:
    """`biact up --config FILE` as a child process; its prefixed logs go to a file. Stopped with SIGINT (the
    launcher's clean-stop path), then SIGKILL if it hangs."""

    def __init__(self, config: Path, log_path: Path) -> None:
        self.config, self.log_path = config, log_path
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> LiveDeployment:
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "biact", "up", "--config", str(self.config)],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        return self

    def check(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            raise BiactError(f"the deployment stopped (exit {self.proc.returncode}); see {self.log_path}")

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()


@dataclass
class EpisodeResult:
    episode: str
    mode: str
    seed: int
    stages: dict[str, int] = field(default_factory=dict)
    sim_s: float = 0.0
    wall_s: float = 0.0
    mcap: str = ""

    @property
    def success(self) -> bool:
        return bool(self.stages.get("success"))


class RigClient:
    """The demo's own Zenoh peer: sends episode events like the operator console and listens to the marks
    and the sim clock."""

    def __init__(self, endpoint: str, rig: str = RIG, task: str = "pick_place") -> None:
        self.rig, self.task = rig, task
        self.session = open_session(TransportConfig(connect=[endpoint]))
        self.events = TypedPublisher(self.session, keys.episode(rig))
        self.commands = TypedPublisher(self.session, keys.cmd(rig))
        self._marks: list[EpisodeEvent] = []
        self._lock = threading.Lock()
        self.marks_sub = TypedSubscriber(
            self.session, keys.episode(rig), EpisodeEvent, on_message=self._on_mark
        )
        self._sim_t_ns = 0
        self.clock = TypedSubscriber(self.session, keys.clock(rig), Clock, on_message=self._on_clock)

    def _on_clock(self, msg: Clock, key: str) -> None:
        self._sim_t_ns = msg.t_ns

    def _on_mark(self, ev: EpisodeEvent, key: str) -> None:
        if ev.event == "mark":
            with self._lock:
                self._marks.append(ev)

    def sim_time_s(self) -> float:
        return self._sim_t_ns / 1e9

    def wait_alive(self, services: list[str], deployment: LiveDeployment, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        missing = services
        while time.monotonic() < deadline:
            deployment.check()
            missing = [s for s in services if not alive_now(self.session, keys.alive(self.rig, s))]
            if not missing:
                return
            time.sleep(0.5)
        raise BiactError(f"services not alive after {timeout_s:.0f} s: {', '.join(missing)}")

    def _find_mark(self, episode: str, key: str) -> EpisodeEvent | None:
        """The first mark of `episode` that carries `key` ({operator_done: 1}, {final: 1}, {failed: 1}) or
        names it as the stage that latched ({stage: "place", tick})."""
        with self._lock:
            for m in self._marks:
                if m.episode == episode and (key in m.meta or m.meta.get("stage") == key):
                    return m
            return None

    def run_episode(
        self,
        deployment: LiveDeployment,
        episode: str,
        mode: str,
        seed: int,
        obj: str,
        *,
        until: str,
        max_sim_s: float,
        stop_on_failure: bool = False,
    ) -> EpisodeResult:
        """Start an episode, wait for the mark `until` (or a failure mark, with stop_on_failure, or max_sim_s
        of sim time), stop, read the final.

        An autonomous episode starts in two steps, as an operator runs one on the rig: the start event resets
        the scene with the arm holding its home pose, and a Command switches the arm to autonomous
        HOLD_BEFORE_AUTONOMOUS_S of sim time later; max_sim_s counts from that switch. Why: entering
        autonomous in the same tick as the reset made the lockstep world's first pause answerable by the
        state block that went out just before the reset, so the policy server's first chunk was planned
        from the previous episode's pose and images, and with ensembling that chunk (the oldest, the
        heaviest) steered the first second (seen in the chunk stream: row 0 at j1 = 0.2 rad while the arm
        stood at home, j1 = 0). After the hold, every observation the policy answers shows this episode."""
        t_wall = time.monotonic()
        autonomous = mode == "autonomous"
        self.events.put(
            EpisodeEvent(
                rig=self.rig,
                event="start",
                episode=episode,
                task=self.task,
                meta={"seed": seed, "object": obj, "mode": "hold" if autonomous else mode},
            )
        )
        if autonomous:
            t_sent = self.sim_time_s()
            while self.sim_time_s() < t_sent + HOLD_BEFORE_AUTONOMOUS_S:
                deployment.check()
                if time.monotonic() - t_wall > 60:
                    raise BiactError(f"episode {episode}: sim time stands still; see {deployment.log_path}")
                time.sleep(0.01)
            self.commands.put(Command(rig=self.rig, mode="autonomous", reason=f"demo episode {episode}"))
        t_start = None
        while True:
            deployment.check()
            now = self.sim_time_s()
            if t_start is None and now > 0:
                t_start = now
            if self._find_mark(episode, until) is not None:
                break
            if stop_on_failure and self._find_mark(episode, "failed") is not None:
                break  # the task latched a failure (e.g. a drop outside the place area): nothing can follow
            if t_start is not None and now - t_start >= max_sim_s:
                break
            if time.monotonic() - t_wall > 20 * max_sim_s + 60:
                raise BiactError(f"episode {episode}: sim time did not advance; see {deployment.log_path}")
            time.sleep(0.05)
        time.sleep(0.3)  # let the object settle in the place area before scoring
        self.events.put(EpisodeEvent(rig=self.rig, event="stop", episode=episode, task=self.task, meta={}))
        deadline = time.monotonic() + 15
        final = None
        while final is None and time.monotonic() < deadline:
            final = self._find_mark(episode, "final")
            time.sleep(0.05)
        if final is None:
            raise BiactError(
                f"episode {episode}: the arm driver sent no final mark; see {deployment.log_path}"
            )
        stages = {k: int(v) for k, v in final.meta.items() if isinstance(v, int | float) and k != "ticks"}
        return EpisodeResult(
            episode, mode, seed, stages, int(final.meta.get("ticks", 0)) / 1000.0, time.monotonic() - t_wall
        )

    def close(self) -> None:
        self.session.close()


# ---------------------------------------------------------------- phases


def _print_episode(r: EpisodeResult) -> None:
    marks = " ".join(f"{s}:{'ok' if r.stages.get(s) else '--'}" for s in STAGES)
    print(
        f"  {r.episode:<14} {r.mode:<10} seed {r.seed:<5} {marks}  "
        f"{r.sim_s:5.1f} s sim / {r.wall_s:5.1f} s wall",
        flush=True,
    )


def _mcap_paths(recorder_dir: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for index in recorder_dir.rglob("index.jsonl"):
        for line in index.read_text().splitlines():
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue
            if entry.get("file") and entry.get("status") != "failed":
                out[str(entry.get("episode"))] = str(index.parent / entry["file"])
    return out


def collect(args: argparse.Namespace, out: Path, episodes: int) -> list[EpisodeResult]:
    port = _free_port()
    rec_dir = out / "episodes"
    cfg = write_deployment(
        out / "deploy_collect.toml",
        port=port,
        recorder_dir=rec_dir,
        checkpoint=None,
        pace="realtime",
        operator="scripted",
        camera_fps=args.camera_fps,
        camera_size=args.camera_size,
    )
    results: list[EpisodeResult] = []
    with LiveDeployment(cfg, out / "services_collect.log") as dep:
        client = RigClient(f"tcp/127.0.0.1:{port}")
        try:
            client.wait_alive(["arm_driver", "camera", "recorder"], dep)
            for i in range(episodes):
                r = client.run_episode(
                    dep,
                    f"demo_{i:03d}",
                    "teleop",
                    args.seed + i,
                    args.object,
                    until="operator_done",
                    max_sim_s=30.0,
                )
                results.append(r)
                _print_episode(r)
            time.sleep(1.0)  # the recorder lingers briefly after a stop for the final marks
        finally:
            client.close()
    paths = _mcap_paths(rec_dir)
    for r in results:
        r.mcap = paths.get(r.episode, "")
    return results


def train_policy(args: argparse.Namespace, out: Path, steps: int) -> Path:
    from policy_server.train import TrainConfig, train

    ckpt = out / "checkpoint"
    train(
        TrainConfig(
            data=out / "episodes",
            out=ckpt,
            variant="biact",
            preset="tiny",
            steps=steps,
            seed=args.seed,
            device="cpu",
        )
    )
    return ckpt


def evaluate(args: argparse.Namespace, out: Path, ckpt: Path, episodes: int) -> list[EpisodeResult]:
    port = _free_port()
    cfg = write_deployment(
        out / "deploy_eval.toml",
        port=port,
        recorder_dir=None,
        checkpoint=ckpt.resolve(),
        pace="lockstep",
        # "scripted" only for the start state: the sim backend resets a scripted episode to the operator's
        # home pose (sim.operators.reset_episode), where every demonstration began; with "none" the arm starts
        # at the model's zero pose, which the policy never saw. The hand acts on the
        # leader in teleop only (SimBackend._drive_leader), so in autonomous mode it does nothing: the
        # follower moves on the policy's chunks alone, and the policy sees only the follower's state and the
        # two camera images; from the zero pose it fails most episodes (docs/choices.md).
        operator="scripted",
        camera_fps=args.camera_fps,
        camera_size=args.camera_size,
    )
    results: list[EpisodeResult] = []
    with LiveDeployment(cfg, out / "services_eval.log") as dep:
        client = RigClient(f"tcp/127.0.0.1:{port}")
        try:
            client.wait_alive(["arm_driver", "camera", "policy"], dep, timeout_s=240.0)
            for i in range(episodes):
                r = client.run_episode(
                    dep,
                    f"auto_{i:03d}",
                    "autonomous",
                    args.seed + 1000 + i,
                    args.object,
                    until="place",
                    max_sim_s=args.eval_seconds,
                    stop_on_failure=True,
                )
                results.append(r)
                _print_episode(r)
        finally:
            client.close()
    return results


def _rates(results: list[EpisodeResult]) -> dict[str, float]:
    n = max(1, len(results))
    return {s: sum(bool(r.stages.get(s)) for r in results) / n for s in (*STAGES, "success")}


def _plot(teleop: list[EpisodeResult], auto: list[EpisodeResult], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    labels = ["Pick #1", "Move #2", "Place #3"]
    for k, (name, res) in enumerate((("scripted teleop", teleop), ("Bi-ACT (tiny) autonomous", auto))):
        rates = _rates(res)
        xs = [i + (k - 0.5) * 0.38 for i in range(3)]
        ax.bar(xs, [100 * rates[s] for s in STAGES], width=0.36, label=f"{name} (n={len(res)})")
    ax.set_xticks(range(3), labels)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("biact demo: stage success")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    episodes, steps, eval_eps = args.episodes, args.train_steps, args.eval_episodes
    if args.quick:
        episodes, steps, eval_eps = 2, 150, 1
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    # A rough wall-time hint for the user, in seconds per item on a 2-core machine (teleop is paced to real
    # time; training and autonomous episodes depend on the CPU); the real times are printed as they run.
    est = 30 + episodes * 9.5 + steps * 0.175 + eval_eps * (args.eval_seconds * 0.5 + 3) + 20
    print(
        f"biact demo: the whole loop on the loopback sim deployment (output in {out}/)\n"
        f"  1. record {episodes} scripted bilateral teleop episodes of '{args.object}' pick-place to MCAP\n"
        f"     (arm driver at 1 kHz, {args.camera_fps} Hz sim cameras, recorder; all over Zenoh)\n"
        f"  2. train a tiny Bi-ACT for {steps} steps on those episodes (CPU)\n"
        f"  3. run {eval_eps} autonomous episodes: policy server -> chunks -> arm driver, scored by stage\n"
        f"  expected duration on a 2-core machine: about {est / 60:.0f} min",
        flush=True,
    )
    t0 = time.monotonic()
    teleop: list[EpisodeResult] = []
    if args.checkpoint is None:
        print("\n[1/3] recording demonstrations", flush=True)
        teleop = collect(args, out, episodes)
        if not any(r.mcap for r in teleop):
            raise BiactError(f"no episode was recorded; see {out / 'services_collect.log'}")
        print(f"\n[2/3] training tiny Bi-ACT ({steps} steps)", flush=True)
        ckpt = train_policy(args, out, steps)
    else:
        ckpt = args.checkpoint
        if not (ckpt / "config.json").is_file():
            raise BiactError(f"--checkpoint {ckpt}: not a checkpoint folder (no config.json)")
    print(f"\n[3/3] autonomous evaluation ({eval_eps} episodes, lockstep)", flush=True)
    auto = evaluate(args, out, ckpt, eval_eps)
    _plot(teleop, auto, out / "success.png")
    summary = {
        "object": args.object,
        "teleop": [r.__dict__ for r in teleop],
        "autonomous": [r.__dict__ for r in auto],
        "teleop_rates": _rates(teleop),
        "autonomous_rates": _rates(auto),
        "checkpoint": str(ckpt),
        "wall_s": round(time.monotonic() - t0, 1),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print("\nsummary")
    print("  recorded episodes:")
    for r in teleop:
        print(f"    {r.episode}: {r.mcap or '(not recorded)'}")
    print(f"  checkpoint:   {ckpt}")
    print(f"  loss curve:   {ckpt / 'loss_curve.png'}")
    print(f"  success plot: {out / 'success.png'}")
    print(f"  {'phase':<32}{'Pick #1':>9}{'Move #2':>9}{'Place #3':>9}")
    for name, res in (("scripted teleop", teleop), ("Bi-ACT tiny, autonomous", auto)):
        rates = _rates(res)
        cells = "".join(f"{100 * rates[s]:8.0f}%" for s in STAGES)
        print(f"  {name + f' (n={len(res)})':<32}{cells}")
    print(f"  total wall time: {summary['wall_s'] / 60:.1f} min")
    return 0
