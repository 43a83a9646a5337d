"""Stage 1: the demonstrations, through the real recording path.

`biact up` starts the loopback sim deployment as `biact demo` does (biact.demo.write_deployment): a Zenoh
router, the sim arm driver (MuJoCo world, 1 kHz 4-channel bilateral loop, the scripted operator's hand on
the leader), the two sim camera services and the recorder, as separate processes talking over Zenoh. This
stage is an operator console: it sends each episode's start (meta: seed, object) on biact/<rig>/episode,
watches the driver's marks, and ends the episode with a stop when it succeeded or a discard when it did not
(the recorder deletes a discarded file, as a person would drop a botched take). The recorder writes one MCAP
file per kept episode into DIR/demos.

Resume: DIR/demos.jsonl lists every attempted (object, seed) and whether it was kept. A restarted run skips
them and goes on with the next seed; a file left by an episode that was in flight when the run stopped (no
ledger line) is deleted and its seed recorded again.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from biact.demo import LiveDeployment, RigClient, _free_port, _mcap_paths, write_deployment
from biact.experiments.unimanual.presets import DEMO_OBJECTS, Preset
from biact.experiments.unimanual.protocol import Ledger
from common.errors import BiactError
from common.messages import EpisodeEvent

log = logging.getLogger("biact.unimanual")

TAIL_S = 0.3  # sim seconds after the operator's last move, so the object comes to rest before scoring
MAX_ATTEMPTS = 3  # per kept demonstration: a scripted operator that fails more than this is a broken world


class _Console(RigClient):
    """The operator console of the recording stage (biact.demo.RigClient plus discard)."""

    def wait_mark(self, dep: LiveDeployment, episode: str, keys: tuple[str, ...], until_sim_s: float,
                  wall_s: float) -> str | None:
        """The first of `keys` marked for `episode`, or None when sim time passed until_sim_s."""
        deadline = time.monotonic() + wall_s
        while True:
            dep.check()
            for k in keys:
                if self._find_mark(episode, k) is not None:
                    return k
            if self.sim_time_s() >= until_sim_s:
                return None
            if time.monotonic() > deadline:
                raise BiactError(f"episode {episode}: sim time did not advance; see {dep.log_path}")
            time.sleep(0.02)

    def send(self, event: str, episode: str, meta: dict[str, Any] | None = None) -> None:
        self.events.put(EpisodeEvent(rig=self.rig, event=event, episode=episode, task=self.task,
                                     meta=meta or {}))

    def final(self, dep: LiveDeployment, episode: str, timeout_s: float = 15.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            dep.check()
            m = self._find_mark(episode, "final")
            if m is not None:
                return dict(m.meta)
            time.sleep(0.05)
        raise BiactError(f"episode {episode}: the arm driver sent no final mark; see {dep.log_path}")


def kept_demos(out: Path) -> dict[str, list[dict[str, Any]]]:
    """The kept demonstrations per object, from the ledger, whose files exist."""
    kept: dict[str, list[dict[str, Any]]] = {o: [] for o in DEMO_OBJECTS}
    for r in Ledger(out / "demos.jsonl"):
        if r.get("kept") and Path(r.get("file", "")).is_file():
            kept.setdefault(r["object"], []).append(r)
    return kept


def record_demos(out: Path, preset: Preset, *, say: Any = print) -> list[dict[str, Any]]:
    """Record what is missing of preset.demos_per_object kept demonstrations per training object."""
    ledger = Ledger(out / "demos.jsonl")
    done = ledger.read()
    kept = kept_demos(out)
    need = {o: preset.demos_per_object - len(kept[o]) for o in DEMO_OBJECTS}
    if all(v <= 0 for v in need.values()):
        say(f"demonstrations: {sum(len(v) for v in kept.values())} recorded, nothing to do")
        return [r for o in DEMO_OBJECTS for r in kept[o]]
    tried = {(r["object"], int(r["seed"])) for r in done}
    rec_dir = out / "demos"
    rec_dir.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    cfg = write_deployment(out / "deploy_record.toml", port=port, recorder_dir=rec_dir.resolve(),
                           checkpoint=None, pace="realtime", operator="scripted",
                           camera_fps=preset.camera_fps, camera_size=preset.camera_size)
    from tqdm import tqdm

    total = sum(max(0, v) for v in need.values())
    say(f"demonstrations: recording {total} through `biact up` (router, sim arm driver, 2 cameras at "
        f"{preset.camera_size[1]}x{preset.camera_size[0]} {preset.camera_fps} Hz, recorder) in real time; "
        f"services log {out / 'services_record.log'}")
    bar = tqdm(total=total, unit="demo", desc="record", dynamic_ncols=True)
    t0 = time.monotonic()
    with LiveDeployment(cfg, out / "services_record.log") as dep:
        client = _Console(f"tcp/127.0.0.1:{port}")
        try:
            client.wait_alive(["arm_driver", "camera", "recorder"], dep)
            for obj in DEMO_OBJECTS:
                kept[obj] += takes_until_kept(
                    obj, need[obj], len(kept[obj]), {s for o, s in tried if o == obj},
                    lambda seed, obj=obj: _record_one(client, dep, rec_dir, obj, seed, preset),
                    max_seeds=MAX_ATTEMPTS * preset.demos_per_object, ledger=ledger, bar=bar, say=say,
                    log_path=dep.log_path)
            time.sleep(1.0)  # the recorder lingers after the last stop for the final mark
        finally:
            client.close()
            bar.close()
    say(f"demonstrations recorded in {(time.monotonic() - t0) / 60:.1f} min")
    return [r for o in DEMO_OBJECTS for r in kept[o]]


def _record_one(client: _Console, dep: LiveDeployment, rec_dir: Path, obj: str, seed: int,
                preset: Preset) -> dict[str, Any]:
    rec = record_episode(client, dep, rec_dir, f"{obj}_seed{seed:04d}",
                         {"seed": seed, "object": obj, "mode": "teleop", "source": "unimanual",
                          "start_jitter_m": preset.start_jitter_m},
                         max_s=preset.demo_max_s, last_stage="place", stage_names=("pick", "move", "place"))
    return {"object": obj, "seed": seed, "start_jitter_m": preset.start_jitter_m, **rec}


def takes_until_kept(what: str, need: int, have: int, tried: set[int], take: Callable[[int], dict[str, Any]],
                     *, max_seeds: int, ledger: Ledger, bar: Any, say: Callable[[str], None],
                     log_path: Path) -> list[dict[str, Any]]:
    """Scripted takes on seeds 0, 1, ... (the ledger's `tried` ones skipped) until `need` more are kept, each
    written to the ledger as it ends; the kept records. A scripted operator that keeps fewer than that in
    `max_seeds` seeds means a broken world, not bad luck: it raises, naming the services log."""
    new: list[dict[str, Any]] = []
    seed = 0
    while len(new) < need:
        if seed >= max_seeds:
            raise BiactError(f"{what}: only {have + len(new)} of {have + need} scripted demonstrations "
                             f"succeeded in {seed} seeds; see {log_path}")
        if seed not in tried:
            rec = take(seed)
            ledger.append(rec)
            tried.add(seed)
            if rec["kept"]:
                new.append(rec)
                bar.update(1)
            report_take(rec, bar, say)
        seed += 1
    return new


def report_take(rec: dict[str, Any], bar: Any, say: Callable[[str], None]) -> None:
    """One line per recorded take, kept or discarded and why, above the progress bar and in the run log."""
    why = f", {rec['failure']}" if rec["failure"] else ""
    line = (f"  {rec['episode']}: {'kept' if rec['kept'] else 'discarded'} "
            f"({rec['sim_s']:.1f} s sim in {rec['wall_s']:.1f} s{why})")
    bar.write(line)
    if hasattr(say, "quiet"):
        say.quiet(line)


def record_episode(client: _Console, dep: LiveDeployment, rec_dir: Path, name: str, meta: dict[str, Any], *,
                   max_s: float, last_stage: str, stage_names: tuple[str, ...]) -> dict[str, Any]:
    """One scripted demonstration through the live services: start `name` with `meta`, wait for the
    operator to finish (plus TAIL_S) or a failure, then stop it when `last_stage` latched and nothing failed
    (the recorder finishes the file) or discard it (the recorder deletes it). Returns its ledger record
    (episode, kept, file, sim_s, wall_s, failure, stages)."""
    for stale in rec_dir.glob(f"{name}*.mcap*"):  # in flight when an earlier run stopped
        stale.unlink()
    t_wall = time.monotonic()
    t_start = client.sim_time_s()
    client.send("start", name, meta)
    end = client.wait_mark(dep, name, ("operator_done", "failed"), t_start + max_s, wall_s=60.0 * max_s)
    if end == "operator_done":
        t_done = client.sim_time_s()
        client.wait_mark(dep, name, ("failed",), t_done + TAIL_S, wall_s=60.0)
    failed = client._find_mark(name, "failed")
    placed = client._find_mark(name, last_stage) is not None and failed is None
    client.send("stop" if placed else "discard", name)
    final = client.final(dep, name)
    path = ""
    if placed:
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and name not in _mcap_paths(rec_dir):
            time.sleep(0.1)
        path = _mcap_paths(rec_dir).get(name, "")
        if not path:
            raise BiactError(f"episode {name}: the recorder wrote no file; see {dep.log_path}")
    kept = bool(placed and final.get("success"))
    if path and not kept:
        Path(path).unlink(missing_ok=True)
        path = ""
    return {"episode": name, "kept": kept, "file": path,
            "sim_s": int(final.get("ticks", 0)) / 1000.0, "wall_s": time.monotonic() - t_wall,
            "failure": "" if failed is None else str(failed.meta.get("reason", "failed")),
            "stages": {k: int(final.get(k, 0)) for k in stage_names},
            "physics": {k[len("physics."):]: v for k, v in final.items() if k.startswith("physics.")}}
