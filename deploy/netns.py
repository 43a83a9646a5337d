"""`biact up netns --config F`: a two-host deployment on one machine, each host in its own Linux network
namespace (its own interfaces, addresses, routes, loopback and ports), joined by a veth pair that carries
the addresses the deployment file gives its hosts. Each host's router and services run inside its
namespace under one launcher (deploy/launcher.py: prefixed logs `<host>:<process>`, restarts, clean stop).

The link can be impaired from the command line, with what this project's CI kernels have (they have no
`netem` qdisc; `tc` offers only rate shapers):
- loss: iptables' `statistic` match drops that fraction of the packets arriving on each end of the veth
  pair (so each direction loses it); TCP under the Zenoh link has to recover from it, as on a real link;
- delay and jitter: a user-space relay (deploy/link_relay.py) in the second host's namespace, through which
  the first host's router reaches the second's (the second one then connects to nobody, so there is
  exactly one, impaired, router-to-router link).
`make setup` installs iptables (Debian's package) where it is missing.

Namespaces are named `biact<pid>-<host>`: everything this run made is removed on every way out (normal end,
an error, Ctrl-C, SIGTERM, SIGHUP), and what a run killed with SIGKILL left behind is removed by the next run
(its pid is gone). Where namespaces cannot be made (not root, no `ip`), it says so in one line and exits
non-zero.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

from common.deployment import split_endpoint
from common.errors import BiactError, ConfigError
from deploy.deployment import Deployment, load_deployment
from deploy.launcher import Launcher, command_line, select
from deploy.process_table import Process, ProcessRow, expand

log = logging.getLogger("biact.netns")

NS_PREFIX = "biact"
IFACE = "biact0"  # the veth end's name inside each namespace
_NS_RE = re.compile(rf"^{NS_PREFIX}(\d+)-([a-z][a-z0-9_]*)$")
RELAY_PORT_OFFSET = 1  # the relay listens on the second host's address, router port + this


class NetnsUnavailable(BiactError):
    """Namespaces cannot be made here (not root, no `ip`, no kernel support)."""


@dataclass(frozen=True)
class Impairment:
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0  # fraction of packets dropped on arrival at each end, 0..1

    def __post_init__(self) -> None:
        if self.delay_ms < 0 or self.jitter_ms < 0 or self.jitter_ms > self.delay_ms:
            raise BiactError(
                f"--delay-ms {self.delay_ms:g} --jitter-ms {self.jitter_ms:g}: both must be >= 0 "
                "and the jitter no larger than the delay"
            )
        if not 0.0 <= self.loss < 1.0:
            raise BiactError(f"--loss {self.loss:g}: a fraction in [0, 1), e.g. 0.01 for 1 %")

    @property
    def delayed(self) -> bool:
        return self.delay_ms > 0

    def __str__(self) -> str:
        parts = []
        if self.delayed:
            parts.append(f"delay {self.delay_ms:g} ms ± {self.jitter_ms:g} ms (user-space relay)")
        if self.loss:
            parts.append(f"loss {self.loss * 100:g} % each way (iptables statistic)")
        return ", ".join(parts) or "none"


def _run(argv: list[str], *, check: bool = True) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        msg = (r.stderr or r.stdout).strip().splitlines()
        raise BiactError(f"{' '.join(argv)}: {msg[0] if msg else f'exit {r.returncode}'}")
    return r


def exec_prefix(ns: str) -> list[str]:
    return ["ip", "netns", "exec", ns]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_namespace(ns: str) -> None:
    """SIGKILL whatever still runs in ns, then delete it (the veth end inside goes with it)."""
    me = str(os.getpid())  # a tool that joined the namespace itself (biact faults) leaves it by exiting

    def others() -> list[str]:
        return [p for p in _run(["ip", "netns", "pids", ns], check=False).stdout.split() if p != me]

    for pid in others():
        with contextlib.suppress(ProcessLookupError, ValueError, PermissionError):
            os.kill(int(pid), signal.SIGKILL)
    for _ in range(50):  # a process being killed still holds the namespace for a moment
        if not others():
            break
        time.sleep(0.05)
    _run(["ip", "netns", "del", ns], check=False)


def reap_stale() -> list[str]:
    """Delete the namespaces of earlier runs whose process is gone (a run that was SIGKILLed)."""
    r = _run(["ip", "netns", "list"], check=False)
    gone = []
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = _NS_RE.match(name)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            _kill_namespace(name)
            gone.append(name)
    return gone


_PROBED: list[str | None] = []  # the probe's answer, once per process: None (namespaces work) or why not


def check_available() -> None:
    """Raise NetnsUnavailable with the reason in one line when this machine cannot make namespaces: not
    Linux, no `ip`, not root, or a kernel or container that refuses (a probe namespace is made and removed
    once per process)."""
    if sys.platform != "linux":
        raise NetnsUnavailable(f"network namespaces are Linux only (this is {sys.platform})")
    if shutil.which("ip") is None:
        raise NetnsUnavailable("no `ip` command (iproute2) on PATH")
    if os.geteuid() != 0:
        raise NetnsUnavailable("making network namespaces needs root (run as root, or in a root container)")
    if not _PROBED:
        probe = f"{NS_PREFIX}{os.getpid()}-probe"
        r = _run(["ip", "netns", "add", probe], check=False)
        _PROBED.append(None if r.returncode == 0 else f"ip netns add: {(r.stderr or r.stdout).strip()}")
        if r.returncode == 0:
            _run(["ip", "netns", "del", probe], check=False)
    if _PROBED[0] is not None:
        raise NetnsUnavailable(_PROBED[0])


def host_address(dep: Deployment, host: str) -> str:
    addr = dep.hosts[host].address
    try:
        ip = ipaddress.IPv4Address(addr)
    except ValueError:
        raise ConfigError(
            str(dep.path),
            f"hosts.{host}.address",
            f"got {addr!r}",
            "an IPv4 address (the namespace's veth end gets it)",
        ) from None
    if ip.is_loopback or ip.is_unspecified or ip.is_multicast:
        raise ConfigError(
            str(dep.path),
            f"hosts.{host}.address",
            f"got {addr!r}",
            "a unicast address that is not loopback, e.g. 10.0.0.2",
        )
    return addr


class HostNetwork:
    """Two namespaces joined by a veth pair, with each host's address; removed by close()."""

    def __init__(self, dep: Deployment, tag: int | None = None) -> None:
        if len(dep.hosts) != 2:
            raise ConfigError(
                str(dep.path),
                "hosts",
                f"{len(dep.hosts)} host(s): `biact up netns` joins exactly two namespaces with one veth pair",
                "two [hosts.*] tables",
            )
        self.dep = dep
        self.hosts = list(dep.hosts)
        self.tag = os.getpid() if tag is None else tag
        self.addresses = {h: host_address(dep, h) for h in self.hosts}
        if len(set(self.addresses.values())) != 2:
            raise ConfigError(str(dep.path), "hosts", "both hosts have the same address", "two addresses")
        self.ns = {h: f"{NS_PREFIX}{self.tag}-{h}" for h in self.hosts}
        self.made: list[str] = []
        self.loss = 0.0

    def open(self) -> HostNetwork:
        check_available()
        stale = reap_stale()
        if stale:
            log.info("removed namespaces left by a killed run: %s", ", ".join(stale))
        try:
            for h in self.hosts:
                r = _run(["ip", "netns", "add", self.ns[h]], check=False)
                if r.returncode != 0:
                    raise NetnsUnavailable(f"ip netns add {self.ns[h]}: {(r.stderr or r.stdout).strip()}")
                self.made.append(self.ns[h])
                _run(["ip", "-n", self.ns[h], "link", "set", "lo", "up"])
            a, b = self.hosts
            tmp_a, tmp_b = f"bva{self.tag}"[:15], f"bvb{self.tag}"[:15]
            _run(["ip", "link", "add", tmp_a, "type", "veth", "peer", "name", tmp_b])
            for h, tmp in ((a, tmp_a), (b, tmp_b)):
                _run(["ip", "link", "set", tmp, "netns", self.ns[h]])
                _run(["ip", "-n", self.ns[h], "link", "set", tmp, "name", IFACE])
                _run(["ip", "-n", self.ns[h], "addr", "add", f"{self.addresses[h]}/32", "dev", IFACE])
            self.link_up()
        except BaseException:
            self.close()
            raise
        return self

    def other(self, host: str) -> str:
        return next(h for h in self.hosts if h != host)

    def link_up(self) -> None:
        """Both veth ends up, and each a host route to the other (routes go when a link goes down)."""
        for h in self.hosts:
            _run(["ip", "-n", self.ns[h], "link", "set", IFACE, "up"])
        for h in self.hosts:
            _run(
                [
                    "ip",
                    "-n",
                    self.ns[h],
                    "route",
                    "replace",
                    f"{self.addresses[self.other(h)]}/32",
                    "dev",
                    IFACE,
                ]
            )

    def link_down(self) -> None:
        for h in self.hosts:
            _run(["ip", "-n", self.ns[h], "link", "set", IFACE, "down"])

    def set_loss(self, fraction: float) -> None:
        """Drop `fraction` of the packets arriving at each end of the link (0 removes the rule)."""
        if fraction and shutil.which("iptables") is None:
            raise BiactError("--loss needs iptables (Debian: apt-get install iptables; `make setup` does it)")
        for h in self.hosts:
            if self.loss:
                _run(
                    [*exec_prefix(self.ns[h]), "iptables", "-w", "-D", "INPUT", *self._loss_rule(self.loss)],
                    check=False,
                )
            if fraction:
                _run([*exec_prefix(self.ns[h]), "iptables", "-w", "-A", "INPUT", *self._loss_rule(fraction)])
        self.loss = fraction

    @staticmethod
    def _loss_rule(fraction: float) -> list[str]:
        return [
            "-i",
            IFACE,
            "-m",
            "statistic",
            "--mode",
            "random",
            "--probability",
            f"{fraction:.6f}",
            "-j",
            "DROP",
        ]

    def close(self) -> list[str]:
        removed = []
        for ns in reversed(self.made):
            _kill_namespace(ns)
            removed.append(ns)
        self.made.clear()
        return removed

    def __enter__(self) -> HostNetwork:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


def relay_port(dep: Deployment, host: str) -> int:
    _, _, port = split_endpoint(dep.router_endpoint(host) or "", str(dep.path), f"zenoh.routers.{host}")
    return port + RELAY_PORT_OFFSET


def processes(
    dep: Deployment, config: str, net: HostNetwork, impairment: Impairment, relay_control: str | None = None
) -> list[Process]:
    """Every host's processes, each run inside its host's namespace and named `<host>:<process>`; with a
    delay (or a relay_control file, whose delay can change while it runs), the relay, and the first host's
    router pointed at it (the second one connects to nobody)."""
    relayed = impairment.delayed or relay_control is not None
    first, second = net.hosts
    out: list[Process] = []
    for h in net.hosts:
        if dep.router_endpoint(h) is None:
            raise ConfigError(
                str(dep.path),
                f"zenoh.routers.{h}",
                "missing: each host of a netns deployment "
                "needs its router (services reach the other host through it)",
            )
        for p in expand(dep, h, config):
            argv = command_line(p)
            if p.row.name == "router" and relayed:
                via = (
                    f"tls/{net.addresses[second]}"
                    if dep.router_endpoint(second).startswith("tls/")
                    else f"tcp/{net.addresses[second]}"
                )
                target = f"{via}:{relay_port(dep, second)}" if h == first else "none"
                argv += ["--connect", target]
            out.append(replace(p, name=f"{h}:{p.name}", argv=(*exec_prefix(net.ns[h]), *argv)))
    if relayed:
        _, _, port = split_endpoint(dep.router_endpoint(second) or "", str(dep.path), "zenoh.routers")
        addr = net.addresses[second]
        argv = (
            *exec_prefix(net.ns[second]),
            sys.executable,
            "-m",
            "deploy.link_relay",
            "--listen",
            f"{addr}:{relay_port(dep, second)}",
            "--target",
            f"{addr}:{port}",
            "--delay-ms",
            f"{impairment.delay_ms:g}",
            "--jitter-ms",
            f"{impairment.jitter_ms:g}",
        )
        if relay_control is not None:
            argv += ("--control", relay_control)
        row = ProcessRow("link_relay", argv, role="link")
        out.insert(0, Process(f"{second}:link_relay", row, argv, None, (), None, False, ()))
    return out


@contextlib.contextmanager
def deployment_in_namespaces(
    config: str | Path,
    impairment: Impairment = Impairment(),
    *,
    only: str | None = None,
    skip: str | None = None,
    relay_control: str | None = None,
    out=None,
) -> Iterator[tuple[HostNetwork, Launcher]]:
    """The namespaces with the link (and its loss) set up, and a Launcher of every host's processes, not yet
    running (call .run() or run it in a thread); everything is removed when the block exits."""
    dep = load_deployment(config)
    net = HostNetwork(dep)
    with net:
        if impairment.loss:
            net.set_loss(impairment.loss)
        procs = select(processes(dep, str(config), net, impairment, relay_control), only, skip)
        yield net, Launcher(procs, out=out)


def cert_names(dep: Deployment) -> list[str]:
    from deploy.router import RIGHTS, ROUTER_NAME

    roles = {r for h in dep.hosts.values() for r in h.roles}
    return [ROUTER_NAME] + sorted({RIGHTS[r].service for r in roles if r in RIGHTS})


def missing_certs(dep: Deployment) -> list[str]:
    tls = dep.zenoh.get("tls", {})
    if not tls.get("enabled", False):
        return []
    cert_dir = Path(tls.get("cert_dir", "deploy/certs"))
    files = [Path(tls.get("ca", cert_dir / "ca.pem"))]
    files += [cert_dir / f"{n}{ext}" for n in cert_names(dep) for ext in (".pem", ".key")]
    return [str(f) for f in files if not f.is_file()]


def make_certs(dep: Deployment) -> None:
    """The CA and every role's certificate in the file's cert_dir, valid for loopback and every host's
    address (deploy/make_certs.sh)."""
    tls = dep.zenoh.get("tls", {})
    cert_dir = Path(tls.get("cert_dir", "deploy/certs"))
    san = ",".join(["DNS:localhost", "IP:127.0.0.1"] + [f"IP:{h.address}" for h in dep.hosts.values()])
    script = Path(__file__).with_name("make_certs.sh")
    r = subprocess.run(
        [str(script), str(cert_dir), *cert_names(dep)],
        env=dict(os.environ, SAN=san),
        capture_output=True,
        text=True,
        timeout=120,
    )
    if r.returncode != 0:
        raise BiactError(f"{script}: {(r.stderr or r.stdout).strip()}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("netns (with `biact up netns`)")
    g.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay added to the link (ms)")
    g.add_argument("--jitter-ms", type=float, default=0.0, help="± uniform jitter around the delay (ms)")
    g.add_argument(
        "--loss",
        type=float,
        default=0.0,
        help="fraction of packets dropped on arrival at each end of the link, e.g. 0.01",
    )
    g.add_argument(
        "--make-certs",
        action="store_true",
        help="with TLS on: make the CA and role certificates in the file's cert_dir first (valid "
        "for loopback and both host addresses)",
    )


def run(args: argparse.Namespace) -> int:
    if not args.config:
        raise BiactError("biact up netns needs --config FILE with two hosts (e.g. deploy/sim-two-hosts.toml)")
    if args.host:
        raise BiactError("biact up netns starts every host of the file: drop --host")
    impairment = Impairment(args.delay_ms, args.jitter_ms, args.loss)
    dep = load_deployment(args.config)
    if args.dry_run:
        net = HostNetwork(dep, tag=0)
        for p in select(processes(dep, args.config, net, impairment), args.only, args.skip):
            print(f"{p.name}: {' '.join(p.argv)}")
        return 0
    check_available()  # before anything else: one line, and nothing made
    if args.make_certs and dep.zenoh.get("tls", {}).get("enabled", False):
        make_certs(dep)
    missing = missing_certs(dep)
    if missing:
        raise BiactError(
            f"TLS is on but {len(missing)} certificate file(s) are missing ({missing[0]} ...): "
            "add --make-certs, or run deploy/make_certs.sh with SAN naming both host addresses"
        )
    running: list[Launcher] = []

    def _stop(signum, frame) -> None:  # Ctrl-C, SIGTERM, SIGHUP: one clean stop path, even mid-setup
        if running:
            running[0].stopping.set()
        else:
            raise KeyboardInterrupt  # while namespaces are being made: unwinds through their cleanup

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _stop)
    with deployment_in_namespaces(args.config, impairment, only=args.only, skip=args.skip) as (net, launcher):
        running.append(launcher)
        print(
            f"netns: {', '.join(f'{h} {net.addresses[h]} in {net.ns[h]}' for h in net.hosts)}; "
            f"link {IFACE}: {impairment}",
            flush=True,
        )
        try:
            launcher.run(args.duration)
        finally:
            removed = net.close()
            print(f"netns: removed {', '.join(removed)}", flush=True)
    return 0
