"""`biact up [sim | netns | --config F --host H]`: the development launcher (DESIGN.md 9).

`biact up netns --config F` starts both hosts of a two-host file, each in its own network namespace
(deploy/netns.py), under one launcher.

Starts a host's processes from deploy/process_table.py as children, each in its own session, with its output
prefixed by its name. A child that exits unexpectedly is restarted with exponential backoff (reset once it
has run a while). Children that speak sd_notify get a private NOTIFY_SOCKET, so the launcher sees READY=1
and the WATCHDOG=1 heartbeats exactly as systemd would, and restarts a child whose heartbeat goes stale.
Ctrl-C (or SIGTERM) stops everything cleanly: SIGINT to each child in reverse start order, a grace period,
then SIGKILL.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import BiactError
from deploy.deployment import SIM_DEPLOYMENT, load_deployment
from deploy.process_table import Process, expand

log = logging.getLogger("biact.up")

BACKOFF_START_S = 1.0
BACKOFF_MAX_S = 30.0
HEALTHY_AFTER_S = 30.0  # a child that ran this long gets its backoff reset
STOP_GRACE_S = 5.0


def resolve(argv: tuple[str, ...]) -> list[str]:
    """'biact ...' and 'python ...' run with this install's interpreter."""
    if argv[0] == "biact":
        return [sys.executable, "-m", "biact", *argv[1:]]
    if argv[0] == "python":
        return [sys.executable, *argv[1:]]
    return list(argv)


def command_line(p: Process) -> list[str]:
    return resolve(p.argv)


POST_EXIT_TIMEOUT_S = 20.0


@dataclass
class Child:
    proc: Process
    popen: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = BACKOFF_START_S
    next_start: float = 0.0
    notify_path: str | None = None
    notify_sock: socket.socket | None = None
    ready: bool = False
    last_heartbeat: float = 0.0
    pump: threading.Thread | None = field(default=None, repr=False)


class Launcher:
    def __init__(self, procs: list[Process], *, width: int | None = None, out=None) -> None:
        self.children = [Child(p) for p in procs]
        self.width = width or max((len(p.name) for p in procs), default=8)
        self.out = out or sys.stdout
        self._out_lock = threading.Lock()
        self._tmp = tempfile.mkdtemp(prefix="biact-up-")
        self.stopping = threading.Event()

    # ---- output ----
    def _emit(self, name: str, line: str) -> None:
        with self._out_lock:
            self.out.write(f"{name:>{self.width}} | {line}")
            if not line.endswith("\n"):
                self.out.write("\n")
            self.out.flush()

    def _pump(self, child: Child, stream) -> None:
        for raw in iter(stream.readline, b""):
            self._emit(child.proc.name, raw.decode(errors="replace"))
        stream.close()

    # ---- lifecycle of one child ----
    def _start(self, c: Child) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("NOTIFY_SOCKET", None)
        if c.proc.notify:
            if c.notify_sock is None:
                c.notify_path = os.path.join(self._tmp, f"{len(self.children)}-{id(c)}.sock")
                c.notify_sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                c.notify_sock.bind(c.notify_path)
                c.notify_sock.setblocking(False)
            env["NOTIFY_SOCKET"] = c.notify_path
            if c.proc.watchdog_s:
                env["WATCHDOG_USEC"] = str(int(c.proc.watchdog_s * 1e6))
        argv = command_line(c.proc)
        c.popen = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
        c.started_at = time.monotonic()
        c.ready, c.last_heartbeat = False, c.started_at
        c.pump = threading.Thread(
            target=self._pump, args=(c, c.popen.stdout), daemon=True, name=f"log-{c.proc.name}"
        )
        c.pump.start()
        self._emit("up", f"started {c.proc.name} (pid {c.popen.pid}): {' '.join(argv)}")

    def _poll_notify(self, c: Child) -> None:
        while c.notify_sock is not None:
            try:
                data = c.notify_sock.recv(4096)
            except (BlockingIOError, OSError):
                return
            for item in data.decode(errors="replace").split("\n"):
                if item == "READY=1" and not c.ready:
                    c.ready = True
                    self._emit("up", f"{c.proc.name} ready")
                if item in ("READY=1", "WATCHDOG=1"):
                    c.last_heartbeat = time.monotonic()

    def _signal(self, c: Child, sig: int) -> None:
        if c.popen is not None and c.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.popen.pid, sig)

    def _supervise(self, c: Child, now: float) -> None:
        if c.popen is None:
            if now >= c.next_start:
                self._start(c)
            return
        self._poll_notify(c)
        code = c.popen.poll()
        if code is None:
            if now - c.started_at > HEALTHY_AFTER_S:
                c.backoff_s = BACKOFF_START_S
            wd = c.proc.watchdog_s
            if c.ready and wd and now - c.last_heartbeat > 2 * wd:
                self._emit(
                    "up", f"{c.proc.name}: watchdog stale for {now - c.last_heartbeat:.1f} s, restarting"
                )
                self._signal(c, signal.SIGKILL)
            return
        if c.pump is not None:
            c.pump.join(timeout=1.0)
        c.popen = None
        self._post_exit(c, code)
        c.restarts += 1
        c.next_start = now + c.backoff_s
        self._emit("up", f"{c.proc.name} exited with {code}; restart {c.restarts} in {c.backoff_s:.0f} s")
        c.backoff_s = min(BACKOFF_MAX_S, c.backoff_s * 2)

    def _post_exit(self, c: Child, code: int) -> None:
        """The row's post-exit command (torque off after an arm driver), whatever ended the child."""
        if not c.proc.post_exit:
            return
        argv = resolve(c.proc.post_exit)
        self._emit("up", f"{c.proc.name} exited ({code}): running {' '.join(argv)}")
        try:
            r = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               stdin=subprocess.DEVNULL, timeout=POST_EXIT_TIMEOUT_S)
            for line in r.stdout.decode(errors="replace").splitlines():
                self._emit(c.proc.name, line)
            if r.returncode != 0:
                self._emit("up", f"{c.proc.name}: post-exit command failed with {r.returncode}")
        except (OSError, subprocess.TimeoutExpired) as exc:
            self._emit("up", f"{c.proc.name}: post-exit command failed: {exc}")

    # ---- whole deployment ----
    def run(self, duration_s: float | None = None) -> int:
        deadline = None if duration_s is None else time.monotonic() + duration_s
        try:
            for c in self.children:
                self._start(c)
            while not self.stopping.is_set():
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                for c in self.children:
                    self._supervise(c, now)
                self.stopping.wait(0.1)
        finally:
            self.stop()
        return 0

    def stop(self) -> None:
        running = [c for c in reversed(self.children) if c.popen is not None and c.popen.poll() is None]
        for c in running:
            self._emit("up", f"stopping {c.proc.name} (SIGINT)")
            self._signal(c, signal.SIGINT)
        end = time.monotonic() + STOP_GRACE_S
        for c in running:
            try:
                c.popen.wait(timeout=max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._emit("up", f"{c.proc.name} ignored SIGINT for {STOP_GRACE_S:.0f} s: SIGKILL")
                self._signal(c, signal.SIGKILL)
                c.popen.wait()
            self._post_exit(c, c.popen.returncode)
        for c in self.children:
            if c.pump is not None:
                c.pump.join(timeout=1.0)
            if c.notify_sock is not None:
                c.notify_sock.close()
                c.notify_sock = None
                with contextlib.suppress(OSError):
                    os.unlink(c.notify_path)
        with contextlib.suppress(OSError):
            os.rmdir(self._tmp)
        self._emit("up", "all stopped")


def select(procs: list[Process], only: str | None, skip: str | None) -> list[Process]:
    names = {p.name for p in procs}
    for opt, value in (("--only", only), ("--skip", skip)):
        unknown = [n for n in (value or "").split(",") if n and n not in names]
        if unknown:
            raise BiactError(f"{opt}: no process {unknown} on this host (have: {', '.join(sorted(names))})")
    if only:
        keep = set(only.split(","))
        procs = [p for p in procs if p.name in keep]
    if skip:
        drop = set(skip.split(","))
        procs = [p for p in procs if p.name not in drop]
    return procs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "target", nargs="?", choices=["sim", "netns"],
        help="'sim': the loopback deployment deploy/sim.toml; 'netns': both hosts of --config in their own "
             "network namespaces joined by a veth pair (root; see the netns options)",
    )
    parser.add_argument("--config", default=None, help="deployment TOML (default: deploy/sim.toml)")
    parser.add_argument(
        "--host", default=None, help="host of the deployment to start (default: its first host)"
    )
    parser.add_argument(
        "--only", default=None, help="comma-separated process names to start (others skipped)"
    )
    parser.add_argument("--skip", default=None, help="comma-separated process names not to start")
    parser.add_argument(
        "--duration", type=float, default=None, help="stop everything after this many seconds"
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="print the processes and their commands, start none"
    )
    from deploy import netns

    netns.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.target == "netns":
        from deploy import netns

        return netns.run(args)
    if args.delay_ms or args.jitter_ms or args.loss or args.make_certs:
        raise BiactError("--delay-ms, --jitter-ms, --loss and --make-certs go with `biact up netns`")
    config = Path(args.config) if args.config else SIM_DEPLOYMENT
    if args.target == "sim" and args.config:
        raise BiactError(
            "'biact up sim' uses deploy/sim.toml; use --config F --host H for another deployment"
        )
    dep = load_deployment(config)
    host = args.host or next(iter(dep.hosts))
    procs = select(expand(dep, host, str(config)), args.only, args.skip)
    if args.dry_run:
        for p in procs:
            rt = f" fifo:{p.rt_priority} cpus:{list(p.cores)}" if p.rt_priority else ""
            post = f" (after exit: {' '.join(resolve(p.post_exit))})" if p.post_exit else ""
            print(f"{p.name}: {' '.join(command_line(p))}{rt}{post}")
        return 0
    if not procs:
        raise BiactError(f"host {host!r} of {config} runs no processes")
    launcher = Launcher(procs)

    def _stop(signum, frame) -> None:  # Ctrl-C or SIGTERM: one clean stop path
        launcher.stopping.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    return launcher.run(args.duration)
