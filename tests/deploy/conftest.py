"""Fixtures of the deployment tests: certificates, a running `biact up` (real router and services as child
processes), and what a process listens on (read from /proc, as `ss -ltnp` does).

- cert_dir -> Path                   a CA and a certificate per service role (module scope), for localhost
- make_certs(out, names, san) -> Path  the same from deploy/make_certs.sh, for other names or addresses
- listening(pid) -> [(addr, port)]   the TCP sockets process pid listens on
- live_up(config, *args) -> LiveUp   `biact up --config F` as a child: .wait_for(regex), .pid_of(name),
                                     .stop() (SIGINT, the launcher's clean stop), .text (all output so far);
                                     stopped after the test (up_module: after the module)
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.conftest import die_with_test

REPO = Path(__file__).resolve().parents[2]
ALL_ROLES_CERTS = ("router", "arm_driver", "policy", "operator", "recorder", "camera")


def _make_certs(out: Path, names: tuple[str, ...] = ALL_ROLES_CERTS, san: str | None = None) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("needs openssl for the certificates (make setup installs it)")
    env = dict(os.environ)
    if san:
        env["SAN"] = san
    subprocess.run([str(REPO / "deploy" / "make_certs.sh"), str(out), *names], check=True,
                   capture_output=True, timeout=120, env=env)
    return out


@pytest.fixture(scope="module")
def cert_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CA and a certificate per service role (CN = role), valid for localhost / 127.0.0.1."""
    return _make_certs(tmp_path_factory.mktemp("certs") / "certs")


@pytest.fixture(scope="module")
def make_certs() -> Callable[..., Path]:
    return _make_certs


def _listen_inodes(pid: int) -> set[int]:
    out: set[int] = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        m = re.fullmatch(r"socket:\[(\d+)\]", target)
        if m:
            out.add(int(m.group(1)))
    return out


def _hex_addr(text: str) -> str:
    if len(text) == 8:  # IPv4, little-endian
        return socket.inet_ntop(socket.AF_INET, bytes.fromhex(text)[::-1])
    raw = bytes.fromhex(text)  # IPv6: four little-endian 32-bit words
    return socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))


def listening_sockets(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN state that process pid holds."""
    inodes = _listen_inodes(pid)
    out: list[tuple[str, int]] = []
    for table in (f"/proc/{pid}/net/tcp", f"/proc/{pid}/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if cols[3] != "0A" or int(cols[9]) not in inodes:  # 0A = LISTEN
                continue
            addr, port = cols[1].split(":")
            out.append((_hex_addr(addr), int(port, 16)))
    return out


@pytest.fixture
def listening() -> Callable[[int], list[tuple[str, int]]]:
    return listening_sockets


class LiveUp:
    """`biact up` (or any launcher command line) as a child process with its output collected by a thread."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen(
            argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
            preexec_fn=die_with_test,
            env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})),
        )
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @classmethod
    def up(cls, config: Path, *extra: str) -> LiveUp:
        return cls([sys.executable, "-m", "biact", "up", "--config", str(config), *extra])

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in iter(self.proc.stdout.readline, b""):
            with self._lock:
                self.lines.append(raw.decode(errors="replace"))

    @property
    def text(self) -> str:
        with self._lock:
            return "".join(self.lines)

    def wait_for(self, pattern: str, timeout: float = 90.0, after: int = 0) -> re.Match[str]:
        """The first match of regex `pattern` in the output (from line `after`); fails the test on timeout
        or when the launcher exits first."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                text = "".join(self.lines[after:])
            m = re.search(pattern, text)
            if m:
                return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        pytest.fail(f"no {pattern!r} in the launcher's output:\n{self.text[-4000:]}")

    def pid_of(self, name: str, after: int = 0) -> int:
        return int(self.wait_for(rf"started {re.escape(name)} \(pid (\d+)\)", after=after).group(1))

    def stop(self, timeout: float = 40.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._reader.join(timeout=5)
        return int(self.proc.returncode)


def _launchers() -> Iterator[Callable[..., LiveUp]]:
    started: list[LiveUp] = []

    def start(config: Path, *extra: str) -> LiveUp:
        up = LiveUp.up(config, *extra)
        started.append(up)
        return up

    yield start
    for up in started:
        up.stop()


@pytest.fixture
def live_up() -> Iterator[Callable[..., LiveUp]]:
    """Start `biact up --config F [args]`; every launcher started is stopped after the test."""
    yield from _launchers()


@pytest.fixture(scope="module")
def up_module() -> Iterator[Callable[..., LiveUp]]:
    """live_up for module-scoped fixtures: stopped after the module's last test."""
    yield from _launchers()
