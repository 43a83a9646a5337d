"""Stage 1 per task: the demonstrations, through the real recording path.

`biact up` starts a loopback sim deployment of ALPHA-alpha (biact.demo.write_deployment with robot "alpha",
arms left and right, the task): a Zenoh router, the sim arm driver running both leader/follower pairs in its
1 kHz loop with the scripted two-handed operator on the leaders (sim.operators.bimanual), four sim camera
services (overhead, side, left_gripper, right_gripper) and the recorder, as separate processes over Zenoh.
This stage is the operator console (biact.experiments.unimanual.record): it starts each episode with its
seed, waits for the operator to finish, and stops a successful take (the recorder finishes its MCAP file)
or discards a failed one (the recorder deletes it).

Resume: DIR/<task>/demos.jsonl lists every attempted seed and whether it was kept; a restarted run goes on
with the next seed (a file of an episode in flight when the run stopped is deleted and that seed recorded
again).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from biact.demo import LiveDeployment, _free_port, write_deployment
from biact.experiments.bimanual.presets import BimanualPreset
from biact.experiments.unimanual.protocol import Ledger
from biact.experiments.unimanual.record import _Console, record_episode, takes_until_kept
from common.errors import BiactError

RIG = "alpha"
ARMS = ("left", "right")
CAMERAS = ("overhead", "side", "left_gripper", "right_gripper")  # sim.robots.alpha's four, as the paper's
MAX_ATTEMPTS = 3  # seeds per kept demonstration before the scripted operator counts as broken


def _wait_frames(client: _Console, dep: LiveDeployment, cameras: tuple[str, ...],
                 timeout_s: float = 120.0) -> None:
    """Until every camera service has published a frame: the liveliness token says one camera process is
    up, and the four start side by side, so the first take would otherwise begin with some of them dark."""
    from common import keys
    from common.messages import CameraFrame
    from common.transport import TypedSubscriber

    seen: set[str] = set()
    subs = [TypedSubscriber(client.session, keys.camera(client.rig, c), CameraFrame,
                            on_message=lambda m, k: seen.add(m.camera)) for c in cameras]
    try:
        deadline = time.monotonic() + timeout_s
        while set(cameras) - seen:
            dep.check()
            if time.monotonic() > deadline:
                raise BiactError(f"cameras {sorted(set(cameras) - seen)} sent no frame in {timeout_s:.0f} s; "
                                 f"see {dep.log_path}")
            time.sleep(0.1)
    finally:
        for s in subs:
            s.undeclare()


def task_dir(out: Path, task: str) -> Path:
    return out / task


def kept_demos(out: Path, task: str) -> list[dict[str, Any]]:
    """The task's kept demonstrations, from its ledger, whose files exist."""
    return [r for r in Ledger(task_dir(out, task) / "demos.jsonl")
            if r.get("kept") and Path(r.get("file", "")).is_file()]


def record_demos(out: Path, task: str, preset: BimanualPreset, *, say: Any = print) -> list[dict[str, Any]]:
    """Record what is missing of preset.demos_per_task kept demonstrations of `task`."""
    from sim.tasks import TASKS, make_task

    folder = task_dir(out, task)
    ledger = Ledger(folder / "demos.jsonl")
    kept = kept_demos(out, task)
    need = preset.demos_per_task - len(kept)
    if need <= 0:
        say(f"{task}: {len(kept)} demonstrations recorded, nothing to do")
        return kept
    if TASKS.get(task, ("", "", ""))[2] != "alpha":
        raise BiactError(f"{task}: not an ALPHA-alpha task")
    stage_names = tuple(make_task(task, pairs=ARMS).stage_names)
    tried = {int(r["seed"]) for r in ledger.read()}
    rec_dir = folder / "demos"
    rec_dir.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    cfg = write_deployment(folder / "deploy_record.toml", port=port, recorder_dir=rec_dir.resolve(),
                           checkpoint=None, pace="realtime", operator="scripted",
                           camera_fps=preset.camera_fps, camera_size=preset.camera_size, robot="alpha",
                           rig=RIG, task=task, arms=ARMS, camera_names=CAMERAS)
    from tqdm import tqdm

    h, w = preset.camera_size
    say(f"{task}: recording {need} demonstrations through `biact up` (router, the sim arm driver with both "
        f"ALPHA-alpha pairs at 1 kHz, {len(CAMERAS)} cameras at {w}x{h} {preset.camera_fps} Hz, recorder) "
        f"in real time; services log {folder / 'services_record.log'}")
    bar = tqdm(total=need, unit="demo", desc=f"record {task}", dynamic_ncols=True)
    t0 = time.monotonic()
    with LiveDeployment(cfg, folder / "services_record.log") as dep:
        client = _Console(f"tcp/127.0.0.1:{port}", rig=RIG, task=task)
        try:
            client.wait_alive(["arm_driver", "camera", "recorder"], dep)
            _wait_frames(client, dep, CAMERAS)
            kept += takes_until_kept(
                task, need, len(kept), tried,
                lambda seed: {"task": task, "seed": seed,
                              **record_episode(client, dep, rec_dir, f"{task}_seed{seed:04d}",
                                               {"seed": seed, "mode": "teleop", "source": "bimanual"},
                                               max_s=preset.demo_max_s, last_stage=stage_names[-1],
                                               stage_names=stage_names)},
                max_seeds=MAX_ATTEMPTS * preset.demos_per_task, ledger=ledger, bar=bar, say=say,
                log_path=dep.log_path)
            time.sleep(1.0)  # the recorder lingers after the last stop for the final mark
        finally:
            client.close()
            bar.close()
    say(f"{task}: demonstrations recorded in {(time.monotonic() - t0) / 60:.1f} min")
    return kept
