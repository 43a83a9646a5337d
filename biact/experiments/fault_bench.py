"""The running two-host deployment that `biact faults` works on, and the probes that watch it.

- `derive_deployment`: a copy of a two-host deployment file for one run: certificates, episodes and the
  checkpoint under the run's folder; on loopback both hosts on 127.0.0.1, each router on a port of its own.
- `LiveDeployment`: every host's processes under one launcher (deploy/launcher.py), in their network
  namespaces (deploy/netns.py, the link through the impairment relay) or side by side on loopback; the policy
  server under a second launcher, started once there is a checkpoint. This process then moves its own
  network namespace into the robot host's, so its Zenoh sessions join that host's router exactly as its
  services do (over loopback, with a certificate of their role).
- `Probe`: a session of one role on one host that keeps what it hears (state blocks with their mode, chunks,
  the sim clock, episode marks) and drives episodes as the operator console does.
- `attempt_puts`: a session of some role (or of no certificate at all) trying to put chunks, commands and
  episode events; `python -m biact.experiments.fault_bench` runs it in another host's namespace.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from common import keys
from common.errors import BiactError

RIG, ARM = "omx", "main"
OMX_JOINTS = ["j1", "j2", "j3", "j4", "gripper"]
CLONE_NEWNET = 0x40000000


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def enter_netns(ns: str) -> None:
    """Move the calling thread (and every thread it starts afterwards) into network namespace ns. Call it
    before the first Zenoh session: Zenoh's runtime threads keep the namespace they were created in."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/var/run/netns/{ns}", os.O_RDONLY)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns into {ns}: {os.strerror(err)}")
    finally:
        os.close(fd)


def derive_deployment(src: Path, out: Path, where: str, checkpoint: Path | None = None
                      ) -> tuple[Path, dict[str, Any]]:
    """out/deployment.toml: src with the run's certificates, episodes and checkpoint; on loopback every host
    on 127.0.0.1 with a router port of its own. Returns the path and the parsed file."""
    from deploy.toml_write import dumps

    raw = tomllib.loads(src.read_text())
    if len(raw.get("hosts", {})) != 2:
        raise BiactError(f"{src}: `biact faults` needs a two-host deployment (robot and gpu host)")
    z = raw.setdefault("zenoh", {})
    if z.get("tls", {}).get("enabled", False):
        z["tls"]["cert_dir"] = str(out / "certs")
        z["tls"]["ca"] = str(out / "certs" / "ca.pem")
    raw.setdefault("recorder", {})["dir"] = str(out / "episodes")
    raw.setdefault("policy", {})["checkpoint"] = str(checkpoint or out / "checkpoint")
    if where == "loopback":
        for host, table in raw["hosts"].items():
            table["address"] = "127.0.0.1"
            proto = z["routers"][host].split("/", 1)[0]
            z["routers"][host] = f"{proto}/127.0.0.1:{_free_port()}"
    path = out / "deployment.toml"
    path.write_text(f"# Written by `biact faults` from {src} ({where}).\n" + dumps(raw))
    return path, raw


def host_roles(raw: dict[str, Any]) -> tuple[str, str]:
    """(robot host, gpu host): the host of the rig's arm driver, and the one of the policy server."""
    robot = str(raw["rigs"][RIG]["host"])
    gpu = str(raw["policy"]["host"])
    if robot == gpu:
        raise BiactError("the robot and the policy server are on one host: `biact faults` needs two")
    return robot, gpu


class LiveDeployment:
    """A two-host deployment running under launchers (see the module docstring); `with` stops everything
    and removes the namespaces."""

    POLICY = "policy_server"

    def __init__(self, config: Path, where: str, out: Path, log_path: Path) -> None:
        from deploy.deployment import load_deployment

        self.config, self.where, self.out = config, where, out
        self.dep = load_deployment(config)
        self.robot, self.gpu = host_roles(self.dep.raw)
        self.log = open(log_path, "a", buffering=1)  # noqa: SIM115 - closed in __exit__
        self.relay_control = out / "relay_control"
        self.relay_control.write_text("0 0\n")
        self.net: Any = None
        self._ctx: Any = None
        self._launchers: list[tuple[Any, threading.Thread]] = []

    # ---- processes ----
    def _all_processes(self) -> list[Any]:
        from deploy.launcher import command_line
        from deploy.netns import processes
        from deploy.process_table import expand

        if self.net is not None:
            return processes(self.dep, str(self.config), self.net, _no_impairment(), str(self.relay_control))
        out = []
        for h in self.dep.hosts:
            for p in expand(self.dep, h, str(self.config)):
                out.append(replace(p, name=f"{h}:{p.name}", argv=tuple(command_line(p))))
        return out

    def _launch(self, procs: list[Any]) -> Any:
        from deploy.launcher import Launcher

        la = Launcher(procs, out=self.log)
        t = threading.Thread(target=la.run, name="launcher", daemon=True)
        t.start()
        self._launchers.append((la, t))
        return la

    def __enter__(self) -> LiveDeployment:
        try:
            if self.where == "netns":
                from deploy.netns import HostNetwork

                self.net = HostNetwork(self.dep).open()
                enter_netns(self.net.ns[self.robot])
            procs = self._all_processes()
            self.main = self._launch([p for p in procs if p.name != f"{self.gpu}:{self.POLICY}"])
        except BaseException:
            self.__exit__(None, None, None)  # never leave namespaces behind a failed start
            raise
        return self

    def start_policy(self) -> None:
        procs = [p for p in self._all_processes() if p.name == f"{self.gpu}:{self.POLICY}"]
        if not procs:
            raise BiactError(f"{self.config}: the gpu host {self.gpu!r} runs no policy server")
        self._launch(procs)

    def children(self) -> dict[str, Any]:
        return {c.proc.name: c for la, _ in self._launchers for c in la.children}

    def pid(self, name: str) -> int | None:
        c = self.children()[name]
        return c.popen.pid if c.popen is not None and c.popen.poll() is None else None

    def kill(self, name: str, sig: int = signal.SIGKILL) -> float:
        """Signal the process group of child `name`; the monotonic time it was sent."""
        c = self.children()[name]
        if c.popen is None or c.popen.poll() is not None:
            raise BiactError(f"{name} is not running")
        t = time.monotonic()
        os.killpg(c.popen.pid, sig)
        return t

    def restarts(self) -> dict[str, int]:
        return {n: c.restarts for n, c in self.children().items()}

    def wait_running(self, name: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.pid(name) is not None:
                return True
            time.sleep(0.1)
        return False

    def __exit__(self, *exc: object) -> None:
        for la, _ in reversed(self._launchers):
            la.stopping.set()
        for _, t in reversed(self._launchers):
            t.join(timeout=60)
        if self.net is not None:
            self.net.close()
        self.log.close()


def _no_impairment() -> Any:
    from deploy.netns import Impairment

    return Impairment()


# ------------------------------------------------------------------------------------------------ probes


@dataclass
class BlockSeen:
    wall: float  # time.monotonic() at receipt
    t_ns: int  # sample 0's time (the sim clock in sim)
    mode: str  # the law the pair ran
    first_tick: int
    n: int


@dataclass
class ChunkSeen:
    wall: float
    sim_now_ns: int  # the newest sim clock seen when it arrived
    obs_t_ns: int
    t0_ns: int
    end_ns: int  # the time of its last row
    model: str  # "fault-probe" for the probes' own chunks


class Probe:
    """A session of `service`'s role on `host`, joined as that service joins (transport_for_host)."""

    def __init__(self, config: Path, host: str, service: str = "operator") -> None:
        from common.deployment import transport_for_host
        from common.messages import ActionChunk, CameraFrame, Clock, Command, EpisodeEvent, JointStateBlock
        from common.transport import TypedPublisher, TypedSubscriber, open_session

        raw = tomllib.loads(config.read_text())
        self.session = open_session(transport_for_host(raw, host, str(config), service))
        self.blocks: list[BlockSeen] = []
        self.chunks: list[ChunkSeen] = []
        self.marks: list[Any] = []
        self.commands_seen: list[Any] = []
        self.frames: dict[str, list[tuple[float, int, int]]] = {}  # camera -> (wall, seq, t_ns) per frame
        self.sim_t_ns = 0
        self._lock = threading.Lock()
        self.events = TypedPublisher(self.session, keys.episode(RIG))
        self.commands = TypedPublisher(self.session, keys.cmd(RIG))
        self._Command, self._Event = Command, EpisodeEvent
        self._subs = [
            TypedSubscriber(self.session, keys.state(RIG, ARM), JointStateBlock, on_message=self._on_block),
            TypedSubscriber(self.session, keys.chunk(RIG, ARM), ActionChunk, on_message=self._on_chunk),
            TypedSubscriber(self.session, keys.clock(RIG), Clock, on_message=self._on_clock),
            TypedSubscriber(self.session, keys.episode(RIG), EpisodeEvent, on_message=self._on_event),
            TypedSubscriber(self.session, keys.cmd(RIG), Command,
                            on_message=lambda m, k: self.commands_seen.append(m)),
            TypedSubscriber(self.session, f"biact/{RIG}/camera/*", CameraFrame, on_message=self._on_frame),
        ]

    def _on_block(self, m: Any, key: str) -> None:
        self.blocks.append(BlockSeen(time.monotonic(), int(m.t_ns), str(m.mode), int(m.first_tick), int(m.n)))

    def _on_chunk(self, m: Any, key: str) -> None:
        k = int(m.ref.shape[0])
        end = int(m.t0_ns) + (k - 1) * int(m.dt_ns)
        self.chunks.append(ChunkSeen(time.monotonic(), self.sim_t_ns, int(m.obs_t_ns), int(m.t0_ns), end,
                                     str(m.model)))

    def _on_frame(self, m: Any, key: str) -> None:
        self.frames.setdefault(str(m.camera), []).append((time.monotonic(), int(m.seq), int(m.t_ns)))

    def _on_clock(self, m: Any, key: str) -> None:
        self.sim_t_ns = int(m.t_ns)

    def _on_event(self, m: Any, key: str) -> None:
        if m.event == "mark":
            with self._lock:
                self.marks.append(m)

    # ---- presence and status ----
    def alive(self, service: str) -> bool:
        from common.transport import alive_now

        return bool(alive_now(self.session, keys.alive(RIG, service), timeout=2.0))

    def wait_alive(self, services: list[str], timeout: float, check: Any = None) -> list[str]:
        """The services still missing after timeout (empty: all alive)."""
        end = time.monotonic() + timeout
        missing = list(services)
        while time.monotonic() < end:
            if check is not None:
                check()
            missing = [s for s in services if not self.alive(s)]
            if not missing:
                return []
            time.sleep(0.5)
        return missing

    def status(self, service: str, timeout: float = 3.0) -> Any:
        from common.transport import query_status

        found = query_status(self.session, keys.status(RIG, service), timeout=timeout)
        return found[0] if found else None

    def counters(self, service: str, tries: int = 5) -> dict[str, int]:
        for _ in range(tries):
            st = self.status(service)
            if st is not None:
                return dict(st.counters)
            time.sleep(0.3)
        return {}

    # ---- episodes ----
    def start_episode(self, name: str, mode: str, seed: int, obj: str = "foam_ball") -> None:
        meta = {"seed": seed, "object": obj, "mode": "hold" if mode == "autonomous" else mode}
        self.events.put(self._Event(rig=RIG, event="start", episode=name, task="pick_place", meta=meta))
        if mode == "autonomous":
            t = self.sim_t_ns
            end = time.monotonic() + 30
            while self.sim_t_ns < t + 300_000_000 and time.monotonic() < end:  # 0.3 s at home (biact demo)
                time.sleep(0.01)
            self.commands.put(self._Command(rig=RIG, mode="autonomous", reason=f"faults {name}"))

    def stop_episode(self, name: str, timeout: float = 20.0) -> Any:
        """Stop it; the arm driver's final mark (None when none came)."""
        self.events.put(self._Event(rig=RIG, event="stop", episode=name, task="pick_place", meta={}))
        return self.wait_mark(name, "final", timeout)

    def wait_mark(self, episode: str, key: str, timeout: float) -> Any:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                for m in self.marks:
                    if m.episode == episode and (key in m.meta or m.meta.get("stage") == key):
                        return m
            time.sleep(0.05)
        return None

    def wait_law(self, law: str, after: float, timeout: float) -> BlockSeen | None:
        """The first state block received after `after` (monotonic) whose pair ran `law`."""
        end = time.monotonic() + timeout
        i = 0
        while time.monotonic() < end:
            blocks = self.blocks
            for b in blocks[i:]:
                if b.wall >= after and b.mode == law:
                    return b
            i = max(0, len(blocks) - 1)
            time.sleep(0.02)
        return None

    def wait_blocks(self, after: float, timeout: float) -> BlockSeen | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.blocks and self.blocks[-1].wall > after:
                return next(b for b in self.blocks if b.wall > after)
            time.sleep(0.02)
        return None

    def wait_restarted(self, camera: str, after: float, timeout: float) -> float | None:
        """Wall time of the first frame of a restarted `camera` received after `after` (monotonic): its seq
        starts again below the highest one seen before."""
        top = max((q for w, q, _ in self.frames.get(camera, []) if w <= after), default=-1)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for w, q, _ in self.frames.get(camera, []):
                if w > after and q < top:
                    return w
            time.sleep(0.05)
        return None

    def wait_sim(self, seconds: float, timeout: float) -> bool:
        """Wait until the sim clock has advanced by `seconds` (the world may run slower than real time)."""
        start = self.sim_t_ns
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.sim_t_ns - start >= seconds * 1e9:
                return True
            time.sleep(0.02)
        return False

    def wait_chunk(self, after: float, timeout: float) -> ChunkSeen | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.chunks and self.chunks[-1].wall > after:
                return next(c for c in self.chunks if c.wall > after)
            time.sleep(0.02)
        return None

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


# ------------------------------------------------------------------------------ hostile and legitimate puts


def probe_chunk() -> Any:
    from common.messages import ActionChunk

    now = time.time_ns()
    return ActionChunk(rig=RIG, arm=ARM, joints=OMX_JOINTS, model="fault-probe", obs_t_ns=now, t0_ns=now,
                       ref=np.zeros((10, 3, len(OMX_JOINTS))))


def attempt_puts(config: Path, host: str, service: str | None, what: list[str],
                 endpoint: str | None = None) -> dict[str, Any]:
    """Join host `host` as `service` (None: a plain TCP client with no certificate, on `endpoint` or the
    host's router port) and put each of `what` (chunk, cmd, episode). Returns {"opened", "error"}."""
    from common.deployment import local_router_endpoint, transport_for_host
    from common.messages import Command, EpisodeEvent, encode
    from common.transport import TransportConfig, open_session

    raw = tomllib.loads(config.read_text())
    try:
        if service is None:
            router = raw["zenoh"]["routers"][host]
            ep = endpoint or local_router_endpoint(router, str(config), "zenoh.routers")
            plain = "tcp/" + ep.split("/", 1)[1]
            cfg = TransportConfig(mode="client", connect=[plain], extra={"connect/timeout_ms": 3000})
        else:
            cfg = transport_for_host(raw, host, str(config), service)
            if endpoint is not None:
                cfg.connect = [endpoint]
        session = open_session(cfg)
    except Exception as exc:  # noqa: BLE001 - a refused session is a result here
        return {"opened": False, "error": str(exc).splitlines()[0][:200]}
    payload = {
        "chunk": (keys.chunk(RIG, ARM), lambda: encode(probe_chunk())),
        "cmd": (keys.cmd(RIG), lambda: encode(Command(rig=RIG, mode="hold", reason=f"probe {service}"))),
        "episode": (keys.episode(RIG), lambda: encode(EpisodeEvent(rig=RIG, event="mark", episode="probe",
                                                                    task="probe", meta={"probe": 1}))),
    }
    try:
        time.sleep(1.0)  # the client's declarations reach the router first
        for w in what:
            key, data = payload[w]
            session.put(key, data())
        time.sleep(0.5)  # let the puts leave before the session closes
    finally:
        session.close()
    return {"opened": True, "error": None}


def attempt_puts_in(ns: str | None, config: Path, host: str, service: str | None, what: list[str],
                    endpoint: str | None = None) -> dict[str, Any]:
    """attempt_puts in network namespace ns (a child process there), or here when ns is None."""
    if ns is None:
        return attempt_puts(config, host, service, what, endpoint)
    argv = ["ip", "netns", "exec", ns, sys.executable, "-m", "biact.experiments.fault_bench",
            "--config", str(config), "--host", host, "--what", ",".join(what)]
    if service is not None:
        argv += ["--service", service]
    if endpoint is not None:
        argv += ["--endpoint", endpoint]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode != 0 or not lines:
        return {"opened": False, "error": f"probe exit {r.returncode}: {(r.stderr or r.stdout)[-300:]}"}
    return json.loads(lines[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m biact.experiments.fault_bench",
                                description="put chunks, commands or episode events as one role (a probe)")
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--host", required=True)
    p.add_argument("--service", default=None, help="the role's certificate; none: a plain client")
    p.add_argument("--what", default="chunk,cmd,episode")
    p.add_argument("--endpoint", default=None)
    a = p.parse_args(argv)
    with contextlib.redirect_stdout(sys.stderr):
        result = attempt_puts(a.config, a.host, a.service, [w for w in a.what.split(",") if w], a.endpoint)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
