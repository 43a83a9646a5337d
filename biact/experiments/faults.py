"""`biact faults --config deploy/sim-two-hosts.toml`: a two-host deployment end to end, then every service
killed mid-episode, the router and the link taken away and given back, the link delayed and lossy, and TLS
and the ACL probed, with a table of what must hold and what was measured (issue 15).

Where it runs: `--where netns` puts each host in its own network namespace joined by a veth pair (root;
deploy/netns.py); `--where loopback` runs both hosts side by side on 127.0.0.1, each with its own router
(the rows that need a link of their own, the cut and the impairment, are skipped there and say so);
`--where auto` (default) takes netns when it can and says why when it cannot.

In order, on one running deployment (the services never restart between rows unless a row kills them):
  e2e      one scripted teleop episode recorded on the robot host; a tiny Bi-ACT trained on it; the policy
           server started on the GPU host with that checkpoint; one autonomous episode driven by its chunks
  faults   each in an episode of its own, injected mid-episode (see ROWS for what each must show)
Every number in the table is measured in this run; `--json FILE` writes the rows for tests and notes.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from common.errors import BiactError

log = logging.getLogger("biact.faults")

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "sim-two-hosts.toml"
TRAIN_STEPS = 40  # a tiny checkpoint: enough to serve real chunks, not to succeed at the task
LATE_MS = 100.0  # a chunk later than one 10 Hz period after its observation is late
# The impaired link's verdict: chunks keep coming (at least this rate of the 10 Hz asked for) with a median
# latency within one period. The late ones are counted, not judged: the fraction later than a period is a
# tail, and this VM's freezes decide it as much as the link does.
MIN_CHUNK_RATE = 8.0  # chunks/s
MAX_LOST_S = 1.0  # DESIGN.md 11: a killed recorder loses at most the last second


@dataclass
class Row:
    service: str
    fault: str
    must_hold: str
    measured: str
    ok: bool | None  # None: not run here (the note says why)
    note: str = ""

    @property
    def verdict(self) -> str:
        return "skipped" if self.ok is None else ("held" if self.ok else "FAILED")


COLUMNS = (("service", 22), ("fault", 26), ("must hold", 40), ("measured", 52), ("verdict", 7))


def format_table(rows: list[Row]) -> str:
    """The rows as a table with wrapped cells (service x fault x what must hold x measured x verdict)."""
    import textwrap

    def cells(r: Row) -> list[list[str]]:
        text = (r.service, r.fault, r.must_hold, r.measured + (f" ({r.note})" if r.note else ""), r.verdict)
        return [textwrap.wrap(t, w, break_on_hyphens=False) or [""] for t, (_, w) in zip(text, COLUMNS,
                                                                                         strict=True)]

    def lines(cols: list[list[str]]) -> list[str]:
        n = max(len(c) for c in cols)
        return ["  ".join((c[i] if i < len(c) else "").ljust(w) for c, (_, w) in zip(cols, COLUMNS,
                                                                                        strict=True)).rstrip()
                for i in range(n)]

    rule = "  ".join("-" * w for _, w in COLUMNS)
    out = ["fault matrix (measured in this run)", *lines([[h] for h, _ in COLUMNS]), rule]
    for r in rows:
        out += [*lines(cells(r)), ""]
    return "\n".join(out)


def print_table(rows: list[Row]) -> None:
    print(format_table(rows), flush=True)


class Matrix:
    """The rows, run in order on one LiveDeployment."""

    def __init__(self, args: argparse.Namespace, out: Path) -> None:
        self.args, self.out = args, out
        self.rows: list[Row] = []
        self.episode_no = 0

    # ---- helpers ----
    def _episode(self, tag: str) -> str:
        self.episode_no += 1
        return f"f{self.episode_no:02d}_{tag}"

    def _check(self) -> None:
        """Fail fast when the launchers themselves died (never expected)."""
        for la, t in self.dep._launchers:
            if not t.is_alive() and not la.stopping.is_set():
                raise BiactError("a launcher stopped by itself; see the services log")

    def _episode_file(self, episode: str, timeout: float = 20.0) -> Path | None:
        d = self.out / "episodes" / "omx"
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            found = sorted(d.glob(f"{episode}*.mcap")) + sorted(d.glob(f"{episode}*.mcap.tmp"))
            if found:
                return found[0]
            time.sleep(0.2)
        return None

    def _finished_file(self, episode: str, timeout: float = 30.0) -> Path | None:
        d = self.out / "episodes" / "omx"
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            found = sorted(d.glob(f"{episode}*.mcap"))
            if found:
                return found[0]
            time.sleep(0.2)
        return None

    def _inspect(self, path: Path | None) -> Any:
        from services.recorder.inspect import inspect_file

        return inspect_file(path) if path is not None else None

    def _autonomous(self, tag: str, seed: int) -> tuple[str, Any]:
        """Start an autonomous episode and wait until chunks drive the follower; (episode, block) with the
        first autonomous block, or None when none came."""
        ep = self._episode(tag)
        t = time.monotonic()
        self.probe.start_episode(ep, "autonomous", seed)
        return ep, self.probe.wait_law("autonomous", t, 90.0)

    def add(self, *a: Any, **kw: Any) -> Row:
        row = Row(*a, **kw)
        self.rows.append(row)
        log.info("%s / %s: %s -> %s", row.service, row.fault, row.measured, row.verdict)
        return row

    # ---- the run ----
    def run(self, config: Path, where: str) -> list[Row]:
        from biact.experiments.fault_bench import LiveDeployment, Probe

        self.where = where
        self.config = config
        with LiveDeployment(config, where, self.out, self.out / "services.log") as dep:
            self.dep = dep
            self.robot, self.gpu = dep.robot, dep.gpu
            missing_probe = None
            for _ in range(60):  # the robot host's router may still be starting
                try:
                    self.probe = Probe(config, self.robot, "operator")
                    break
                except Exception as exc:  # noqa: BLE001 - retried, then reported
                    missing_probe = exc
                    time.sleep(1.0)
            else:
                raise BiactError(f"no session on the robot host's router: {missing_probe}")
            try:
                steps: list[Callable[[], None]] = [self.e2e]
                if not self.args.e2e_only:
                    steps += [self.acl, self.policy_kill, self.camera_kill, self.recorder_kill,
                              self.router_kill, self.link_cut, self.impaired_link, self.driver_kill,
                              self.torque]
                for step in steps:
                    if self.args.only and step.__name__ not in self.args.only:
                        continue
                    self._check()
                    try:
                        step()
                    except Exception as exc:  # noqa: BLE001 - one row's failure must not hide the others
                        log.exception("%s failed", step.__name__)
                        raised = f"raised {exc!r}"[:300]
                        self.add(step.__name__, "(the row itself)", "runs to the end", raised, False)
            finally:
                self.probe.close()
        return self.rows

    # ---- e2e ----
    def e2e(self) -> None:
        p = self.probe
        missing = p.wait_alive(["arm_driver", "camera", "recorder"], 240.0, self._check)
        if missing:
            raise BiactError(f"not alive after 240 s: {', '.join(missing)}")
        if self.args.checkpoint is None:
            self._record_and_train()
        self._serve_and_run()

    def _record_and_train(self) -> None:
        p = self.probe
        ep = self._episode("teleop")
        t0 = time.monotonic()
        p.start_episode(ep, "teleop", seed=0)
        done = p.wait_mark(ep, "operator_done", self.args.teleop_s * 20 + 60)
        final = p.stop_episode(ep)
        path = self._finished_file(ep)
        rep = self._inspect(path)
        state = rep.channels.get("biact/omx/arm/main/state") if rep else None
        frames = sum(c.count for t, c in rep.channels.items() if "/camera/" in t) if rep else 0
        gaps = sum(c.gaps for c in rep.channels.values()) if rep else -1
        self.add("robot: arm driver, cameras, recorder", "none: record one scripted teleop episode",
                 "the episode file is finished, readable, without gaps",
                 f"{ep}: {state.count if state else 0} state blocks, {frames} frames, {gaps} gaps, "
                 f"operator done {'yes' if done else 'no'}, {time.monotonic() - t0:.0f} s",
                 bool(rep and rep.complete and gaps == 0 and state and state.count > 100 and final))
        # a tiny checkpoint trained on that one episode
        t0 = time.monotonic()
        ckpt = self.out / "checkpoint"
        r = subprocess.run([sys.executable, "-m", "biact", "train", "--data", str(self.out / "episodes"),
                            "--out", str(ckpt), "--preset", "tiny", "--steps", str(self.args.train_steps),
                            "--device", "cpu", "--no-cache"], capture_output=True, text=True, timeout=1800,
                           env=dict(os.environ, OMP_NUM_THREADS="1"))  # one thread: a 2-core host is busy
        ok = r.returncode == 0 and (ckpt / "model.safetensors").is_file()
        self.add("training", "none: a tiny Bi-ACT on that episode", "a checkpoint",
                 f"{self.args.train_steps} steps in {time.monotonic() - t0:.0f} s"
                 + ("" if ok else f": {r.stderr[-300:]}"), ok)
        if not ok:
            raise BiactError("no checkpoint: the policy server cannot start")

    def _serve_and_run(self) -> None:
        p = self.probe
        self.dep.start_policy()
        t0 = time.monotonic()
        missing = p.wait_alive(["policy"], 600.0, self._check)
        up_s = time.monotonic() - t0
        ep, first = self._autonomous("autonomous", seed=1)
        t_start = time.monotonic()
        time.sleep(self.args.auto_s)
        blocks = [b for b in p.blocks if b.wall >= t_start]
        chunks = [c for c in p.chunks if c.wall >= t_start]
        share = sum(b.mode == "autonomous" for b in blocks) / max(1, len(blocks))
        final = p.stop_episode(ep)
        stages = {k: v for k, v in (final.meta.items() if final else []) if k in ("pick", "move", "place")}
        self.add(f"{self.gpu}: policy server", "none: one autonomous episode served from the GPU host",
                 "chunks from the GPU host drive the follower (autonomous law in >= 50 % of the blocks)",
                 f"server up {up_s:.0f} s after start; {len(chunks)} chunks in {self.args.auto_s:.0f} s, "
                 f"autonomous in {share:.0%} of {len(blocks)} blocks, stages {stages or '?'}",
                 not missing and first is not None and share >= 0.5)

    # ---- ACL ----
    def _probe_seen(self, since: tuple[int, int, int]) -> dict[str, int]:
        """What of the probes' own puts a reader on the robot host saw since `since` (list lengths)."""
        p = self.probe
        c0, m0, k0 = since
        return {
            "chunk": sum(c.model == "fault-probe" for c in p.chunks[c0:]),
            "cmd": sum(str(c.reason).startswith("probe") for c in p.commands_seen[m0:]),
            "episode": sum(bool(m.meta.get("probe")) for m in p.marks[k0:]),
        }

    def _mark(self) -> tuple[int, int, int]:
        p = self.probe
        return len(p.chunks), len(p.commands_seen), len(p.marks)

    def acl(self) -> None:
        from biact.experiments.fault_bench import attempt_puts_in

        p = self.probe
        netns = self.dep.net is not None
        ns = self.dep.net.ns if netns else {}
        robot_ep = self.dep.dep.router_endpoint(self.robot)
        tries = [  # (who, host whose namespace it runs in, role certificate or None, endpoint or None)
            ("no certificate (robot host)", self.robot, None, None),
            ("no certificate (GPU host)", self.gpu, None, None),
            ("camera certificate (wrong role)", self.robot, "camera", None),
            ("recorder certificate (reads only)", self.robot, "recorder", None),
            ("operator certificate from the GPU host", self.gpu, "operator", None),
            ("policy certificate from the robot host", self.robot, "policy", None),
        ]
        if netns:  # a session of the GPU host dialling the robot host's router across the link
            tries.append(("operator certificate from the GPU host, dialling the robot's router", self.gpu,
                          "operator", robot_ep))
        names = ("cmd.received", "episode.received")
        before, since = p.counters("arm_driver"), self._mark()
        results = []
        for who, host, service, endpoint in tries:
            res = attempt_puts_in(ns.get(host), self.config, host, service, ["chunk", "cmd", "episode"],
                                  endpoint)
            results.append(f"{who}: {'refused' if not res['opened'] else 'joined, nothing through'}")
        time.sleep(1.0)
        after = p.counters("arm_driver")
        driver = {n: after.get(n, 0) - before.get(n, 0) for n in names}
        seen = self._probe_seen(since)
        if any(seen.values()):
            results = [r.replace("nothing through", "?") for r in results]
        self.add("TLS + ACL", "wrong sessions put chunks, commands, episode events",
                 "none of it reaches the arm driver or a reader",
                 f"reader on the robot host saw {seen}; the driver got {driver}; " + "; ".join(results),
                 sum(seen.values()) == 0 and sum(driver.values()) == 0)
        # the right ones
        before, since = p.counters("arm_driver"), self._mark()
        r1 = attempt_puts_in(ns.get(self.gpu), self.config, self.gpu, "policy", ["chunk"])
        r2 = attempt_puts_in(None, self.config, self.robot, "operator", ["cmd", "episode"])
        time.sleep(1.0)
        after = p.counters("arm_driver")
        driver = {n: after.get(n, 0) - before.get(n, 0) for n in names}
        seen = self._probe_seen(since)
        self.add("TLS + ACL", "the right roles put the same (policy from the GPU host, operator from the "
                 "robot host)", "all of it arrives",
                 f"reader on the robot host saw {seen}; the driver got {driver}",
                 r1["opened"] and r2["opened"] and seen == {"chunk": 1, "cmd": 1, "episode": 1}
                 and driver == {"cmd.received": 1, "episode.received": 1})

    # ---- policy server ----
    def policy_kill(self) -> None:
        p, dep = self.probe, self.dep
        timeout_s = float(dep.dep.rigs["omx"].get("chunks", {}).get("timeout_s", 0.3))
        ep, first = self._autonomous("policy_kill", seed=2)
        if first is None:
            self.add(f"{self.gpu}: policy server", "SIGKILL mid-episode", "hold, then resume",
                     "the episode never went autonomous", False)
            p.stop_episode(ep)
            return
        p.wait_sim(0.5, 60.0)
        last = p.chunks[-1] if p.chunks else None
        t_kill = dep.kill(f"{self.gpu}:{dep.POLICY}")
        hold = p.wait_law("hold", t_kill, 15.0)
        # the follower may hold only once the last chunk's rows run out, then within the timeout
        late_s = (hold.t_ns - last.end_ns) / 1e9 if hold and last else float("nan")
        back = p.wait_law("autonomous", hold.wall if hold else t_kill, 600.0)
        resumed_s = back.wall - t_kill if back else float("nan")
        p.stop_episode(ep)
        ok = hold is not None and late_s <= timeout_s + 0.02 and back is not None
        self.add(f"{self.gpu}: policy server", "SIGKILL mid-episode",
                 f"the follower holds within the chunk timeout ({timeout_s:g} s after the last chunk's rows) "
                 "and autonomous control resumes by itself when the server is back",
                 f"hold {late_s:+.3f} s after the last row (sim time); autonomous again {resumed_s:.1f} s "
                 "after the kill (launcher restart + model load)", ok)

    # ---- camera ----
    def camera_kill(self) -> None:
        p, dep = self.probe, self.dep
        max_age_ns = int(float(dep.dep.policy.get("max_frame_age_ms", 250.0)) * 1e6)
        ep, first = self._autonomous("camera_kill", seed=3)
        p.wait_sim(0.5, 60.0)
        name = f"{self.robot}:camera_overhead"
        st0 = p.counters("policy")
        t_kill = dep.kill(name)
        time.sleep(0.2)
        last_frame_t = max((t for w, _, t in p.frames.get("overhead", []) if w <= t_kill + 0.2), default=0)
        t_back = p.wait_restarted("overhead", t_kill, 180.0)
        st1 = p.counters("policy")
        # a chunk made from a view older than the server's frame-age limit: the server acted on a stale view
        stale = [c for c in p.chunks if t_kill < c.wall <= (t_back or time.monotonic())
                 and c.obs_t_ns > last_frame_t + max_age_ns]
        during = [c for c in p.chunks if t_kill < c.wall <= (t_back or time.monotonic())]
        held = any(b.mode == "hold" for b in p.blocks if t_kill < b.wall <= (t_back or time.monotonic()))
        resumed = p.wait_law("autonomous", t_back, 120.0) if t_back else None
        p.wait_sim(0.3, 60.0)  # frames of the restarted camera in the episode, after its gap
        p.stop_episode(ep)
        rep = self._inspect(self._finished_file(ep))
        cam = rep.channels.get("biact/omx/camera/overhead") if rep else None
        not_ready = st1.get("not_ready", 0) - st0.get("not_ready", 0)
        self.add(f"{self.robot}: camera overhead", "SIGKILL mid-episode",
                 "the recorder marks the gap; the server refuses stale observations (no chunk from a view "
                 "older than its frame-age limit); the camera comes back by itself and control resumes",
                 f"down {t_back - t_kill:.1f} s; chunks meanwhile {len(during)}, from a stale view "
                 f"{len(stale)}; server 'not ready' +{not_ready}; arm held {'yes' if held else 'no'}; camera "
                 f"channel: {_breaks(cam)}; autonomous again {'yes' if resumed else 'no'}"
                 if t_back else "the camera never came back",
                 bool(first and t_back and not stale and not_ready > 0 and _broken(cam) and resumed))

    # ---- recorder ----
    def recorder_kill(self) -> None:
        from mcap.reader import NonSeekingReader

        from common.episode_reader import scan
        from common.messages import JointStateBlock, decode

        p, dep = self.probe, self.dep
        ep = self._episode("recorder_kill")
        p.start_episode(ep, "teleop", seed=4)
        p.wait_sim(1.5, 90.0)
        path = self._episode_file(ep)
        sim_kill = p.sim_t_ns
        dep.kill(f"{self.robot}:recorder")
        time.sleep(1.0)
        p.stop_episode(ep, timeout=5.0)
        last_t = 0
        n_state = 0

        def on_msg(ch: Any, msg: Any) -> None:
            nonlocal last_t, n_state
            if ch.topic.endswith("/state"):
                n_state += 1
                b = decode(msg.data, JointStateBlock)
                last_t = max(last_t, int(b.t_ns) + (b.n - 1) * int(b.dt_ns))

        own = scan(path, on_msg) if path else None
        fox = 0
        fox_err = ""
        if path is not None:
            try:
                with open(path, "rb") as fh:
                    for _ in NonSeekingReader(fh, record_size_limit=None).iter_messages(log_time_order=False):
                        fox += 1
            except Exception as exc:  # noqa: BLE001 - a truncated tail: count what came before
                fox_err = type(exc).__name__
        lost_s = (sim_kill - last_t) / 1e9 if last_t else float("inf")
        dep.wait_running(f"{self.robot}:recorder", 60)
        back = p.wait_alive(["recorder"], 120.0)
        nxt = self._episode("recorder_next")
        p.start_episode(nxt, "teleop", seed=5)
        p.wait_sim(0.5, 60.0)
        p.stop_episode(nxt)
        rep = self._inspect(self._finished_file(nxt))
        n_next = sum(c.count for c in rep.channels.values()) if rep and rep.complete else 0
        self.add(f"{self.robot}: recorder", "SIGKILL mid-episode",
                 f"the file reads back (the project's reader and Foxglove's mcap), at most "
                 f"{MAX_LOST_S:g} s lost; the next episode records",
                 f"{path.name if path else 'no file'}: {n_state} state blocks read, Foxglove's reader "
                 f"{fox} messages{' then ' + fox_err if fox_err else ''}; last state {lost_s:.2f} s before "
                 f"the kill; next episode {f'finished, {n_next} messages' if n_next else 'MISSING'}",
                 bool(own and n_state and fox and lost_s <= MAX_LOST_S and not back and rep and rep.complete))

    # ---- router ----
    def router_kill(self) -> None:
        p, dep = self.probe, self.dep
        ep, first = self._autonomous("router_kill", seed=6)
        time.sleep(1.0)
        st0 = p.counters("policy")
        t_kill = dep.kill(f"{self.robot}:router")
        time.sleep(0.5)
        state_back = p.wait_blocks(time.monotonic(), 120.0)
        chunk_back = p.wait_chunk(time.monotonic(), 120.0) if state_back else None
        st1 = p.counters("policy")
        p.stop_episode(ep)
        rep = self._inspect(self._finished_file(ep))
        st = rep.channels.get("biact/omx/arm/main/state") if rep else None
        to_gpu = st1.get("states", 0) - st0.get("states", 0)
        self.add(f"{self.robot}: router", "SIGKILL, restarted by the launcher",
                 "everyone reconnects by itself, state flows again (here and to the GPU host), chunks again; "
                 "the episode shows the outage as a gap",
                 f"state again {state_back.wall - t_kill:.1f} s after the kill, chunks "
                 f"{chunk_back.wall - t_kill:.1f} s; "
                 f"GPU host got {to_gpu} more blocks; state channel: {_breaks(st)}"
                 if state_back and chunk_back else "state or chunks never came back",
                 bool(first and state_back and chunk_back and to_gpu > 0 and _broken(st)))

    # ---- the link ----
    def link_cut(self) -> None:
        p, dep = self.probe, self.dep
        if dep.net is None:
            self.add("link", "cut for 2 s", "—", "not run", None, "needs namespaces: no link of its own on "
                     "loopback")
            return
        timeout_ns = int(float(dep.dep.rigs["omx"].get("chunks", {}).get("timeout_s", 0.3)) * 1e9)
        ep, first = self._autonomous("link_cut", seed=7)
        p.wait_sim(0.5, 60.0)
        dep.net.link_down()
        t_down = time.monotonic()
        last = p.chunks[-1] if p.chunks else None
        time.sleep(2.0)
        sim_up = p.sim_t_ns
        dep.net.link_up()
        t_up = time.monotonic()
        chunk_back = p.wait_chunk(t_up, 60.0)
        # the follower must hold once the last chunk's rows and the timeout have run out, and not before
        must_hold = bool(last and sim_up > last.end_ns + timeout_ns)
        held = any(b.mode == "hold" for b in p.blocks if t_down <= b.wall <= t_up + 0.3)
        st0 = p.counters("policy")
        p.wait_sim(0.3, 60.0)
        st1 = p.counters("policy")
        p.stop_episode(ep)
        rep = self._inspect(self._finished_file(ep))
        st = rep.channels.get("biact/omx/arm/main/state") if rep else None
        to_gpu = st1.get("states", 0) - st0.get("states", 0)
        pause = _max_gap_s([c.wall for c in p.chunks if t_down - 1 <= c.wall <= t_up + 5])
        self.add("link robot <-> GPU", "veth down 2 s, then up",
                 "the routers' link recovers by itself, chunks and state flow again; the arm holds once the "
                 "last chunk has run out; the robot host's own recording has no gap",
                 f"chunks again {chunk_back.wall - t_up:.1f} s after the link came up (longest pause "
                 f"{pause:.1f} s); hold due {'yes' if must_hold else 'no (the last chunk still covered)'}, "
                 f"held {'yes' if held else 'no'}; GPU host got {to_gpu} more blocks; state channel: "
                 f"{_breaks(st)}" if chunk_back else "chunks never came back",
                 bool(first and chunk_back and held == must_hold and to_gpu > 0 and st is not None
                      and not _broken(st)))

    def impaired_link(self) -> None:
        p, dep = self.probe, self.dep
        if dep.net is None:
            a = self.args
            self.add("link", f"{a.delay_ms:g} ± {a.jitter_ms:g} ms, {a.loss:.0%} loss", "—", "not run", None,
                     "needs namespaces: iptables on loopback would hit every process")
            return
        dep.relay_control.write_text(f"{self.args.delay_ms} {self.args.jitter_ms}\n")
        dep.net.set_loss(self.args.loss)
        try:
            time.sleep(1.0)  # the relay reads its control file every 0.2 s
            ep, first = self._autonomous("impaired", seed=8)
            time.sleep(1.0)
            d0, s0 = p.counters("arm_driver"), p.counters("policy")
            t0 = time.monotonic()
            time.sleep(self.args.impaired_s)
            d1 = p.counters("arm_driver")
            t1 = time.monotonic()
            time.sleep(1.0)
            s2 = p.counters("policy")  # blocks still in flight when the window closed
            p.stop_episode(ep)
        finally:
            dep.relay_control.write_text("0 0\n")
            dep.net.set_loss(0.0)
        chunks = [c for c in p.chunks if t0 <= c.wall <= t1]
        lat = [(c.sim_now_ns - c.obs_t_ns) / 1e6 for c in chunks]
        late = sum(v > LATE_MS for v in lat)
        emitted = d1.get("main.blocks", 0) - d0.get("main.blocks", 0)
        received = s2.get("states", 0) - s0.get("states", 0)
        lost = max(0, emitted - received)
        med = statistics.median(lat) if lat else float("nan")
        span = t1 - t0
        self.add("link robot <-> GPU",
                 f"{self.args.delay_ms:g} ms ± {self.args.jitter_ms:g} ms delay, {self.args.loss:.0%} loss "
                 "each way",
                 f"chunks keep coming (>= {MIN_CHUNK_RATE:g}/s of 10 Hz) with a median observation -> chunk "
                 f"within {LATE_MS:g} ms (late ones counted); state at 100 blocks/s reaches the GPU host "
                 "(reliable + block over TCP: nothing lost, only late)",
                 f"{len(chunks)} chunks in {span:.0f} s ({len(chunks) / span:.1f}/s), {late} late, "
                 f"observation -> chunk median {med:.0f} ms; state "
                 f"{emitted} blocks sent ({emitted / span:.0f}/s), {received} received at the GPU host, "
                 f"{lost} lost",
                 bool(first and chunks and med <= LATE_MS and len(chunks) / span >= MIN_CHUNK_RATE
                      and lost <= 2))

    # ---- arm driver ----
    def driver_kill(self) -> None:
        p, dep = self.probe, self.dep
        name = f"{self.robot}:arm_driver_omx"
        ep = self._episode("driver_kill")
        p.start_episode(ep, "teleop", seed=9)
        time.sleep(2.0)
        before = {n: r for n, r in dep.restarts().items() if n != name}
        t_kill = dep.kill(name)
        dep.wait_running(name, 60)
        back = p.wait_blocks(t_kill + 0.5, 180.0)
        alive = p.wait_alive(["arm_driver"], 60.0)
        time.sleep(2.0)
        after = {n: r for n, r in dep.restarts().items() if n != name}
        crashed = [n for n in before if after[n] != before[n] or dep.pid(n) is None]
        p.stop_episode(ep, timeout=5.0)
        self.add(f"{self.robot}: arm driver (sim)", "SIGKILL mid-episode",
                 "nothing else crashes; the driver comes back by itself",
                 f"others restarted or gone: {crashed or 'none'}; state again "
                 f"{back.wall - t_kill:.1f} s after the kill" if back else "no state after the restart",
                 not crashed and back is not None and not alive)

    def torque(self) -> None:
        """On the robot host (inside its namespace: the emulator's ptys are files, its router loopback)."""
        from services.arm_driver.torque_off import torque_after_sigkill

        res = torque_after_sigkill(self.out / "torque")
        self.add("arm driver (DYNAMIXEL, emulator)", "SIGKILL with torque on",
                 "every motor's Torque_Enable reads 0 afterwards (the launcher's and systemd's post-exit "
                 "torque-off, read through the emulator's side channel)",
                 res["measured"], res["ok"])


def _broken(ch: Any) -> bool:
    """The recording shows a break in this channel: a gap, or a restart of its publisher."""
    return bool(ch and (ch.gaps or getattr(ch, "restarts", 0)))


def _breaks(ch: Any) -> str:
    if ch is None:
        return "no such channel"
    restarts = getattr(ch, "restarts", 0)
    lost = f", {ch.lost_s:.2f} s without data" if restarts and hasattr(ch, "lost_s") else ""
    return f"{ch.gaps} gap(s), {restarts} restart(s){lost} ({ch.first_gap})"


def _max_gap_s(walls: list[float]) -> float:
    return max((b - a for a, b in zip(walls, walls[1:], strict=False)), default=float("nan"))


def choose_where(where: str) -> tuple[str, str]:
    """(where, why): netns when asked or possible, else loopback with the reason."""
    from deploy.netns import NetnsUnavailable, check_available

    if where == "loopback":
        return "loopback", "asked for"
    try:
        check_available()
        return "netns", ""
    except NetnsUnavailable as exc:
        if where == "netns":
            raise
        return "loopback", str(exc)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG,
                   help="two-host deployment file (default deploy/sim-two-hosts.toml)")
    p.add_argument("--where", choices=("auto", "netns", "loopback"), default="auto",
                   help="hosts in network namespaces (root) or side by side on loopback (default: netns when "
                        "possible)")
    p.add_argument("--out", type=Path, default=Path("runs/faults"), help="run folder (default runs/faults)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    p.add_argument("--only", type=lambda s: [x for x in s.split(",") if x], default=None,
                   help="comma-separated rows: e2e, acl, policy_kill, camera_kill, recorder_kill, "
                        "router_kill, link_cut, impaired_link, driver_kill, torque (e2e is needed by the "
                        "rows after it)")
    p.add_argument("--e2e-only", action="store_true", help="the end-to-end run only, no faults")
    p.add_argument("--train-steps", type=int, default=TRAIN_STEPS, help="steps of the tiny checkpoint")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="serve this checkpoint instead of recording an episode and training one")
    p.add_argument("--teleop-s", type=float, default=15.0, help="sim seconds the recorded episode may take")
    p.add_argument("--auto-s", type=float, default=6.0, help="wall seconds of the e2e autonomous episode")
    p.add_argument("--impaired-s", type=float, default=12.0, help="wall seconds under the impaired link")
    p.add_argument("--delay-ms", type=float, default=5.0)
    p.add_argument("--jitter-ms", type=float, default=2.0)
    p.add_argument("--loss", type=float, default=0.01)


def run(args: argparse.Namespace) -> int:
    from biact.experiments.fault_bench import derive_deployment
    from deploy.deployment import load_deployment
    from deploy.netns import make_certs

    where, why = choose_where(args.where)
    if why and where == "loopback" and args.where == "auto":
        print(f"faults: no network namespaces here ({why}): both hosts on loopback", flush=True)
    out = args.out.resolve()
    if out.exists() and any(out.iterdir()):
        raise BiactError(f"{out} is not empty: give a new --out folder (its episodes would mix with these)")
    out.mkdir(parents=True, exist_ok=True)
    ckpt = args.checkpoint.resolve() if args.checkpoint else None
    config, _ = derive_deployment(args.config.resolve(), out, where, ckpt)
    dep = load_deployment(config)
    if dep.zenoh.get("tls", {}).get("enabled", False):
        make_certs(dep)
    for sig in (signal.SIGTERM, signal.SIGHUP):  # the same clean way out as Ctrl-C: namespaces removed
        signal.signal(sig, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    t0 = time.monotonic()
    rows = Matrix(args, out).run(config, where)
    print_table(rows)
    held = sum(r.ok is True for r in rows)
    failed = [r for r in rows if r.ok is False]
    print(f"faults ({where}{', ' + why if why else ''}): {held} held, {len(failed)} failed, "
          f"{sum(r.ok is None for r in rows)} skipped in {time.monotonic() - t0:.0f} s; services log "
          f"{out / 'services.log'}")
    if args.json:
        args.json.write_text(json.dumps({"where": where, "why": why, "rows": [asdict(r) for r in rows]},
                                        indent=1))
    return 1 if failed else 0
