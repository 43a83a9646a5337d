"""A TCP relay that delays what it forwards: the delay and jitter of an impaired link, in user space.

    python -m deploy.link_relay --listen 10.0.0.3:17447 --target 10.0.0.3:7447 --delay-ms 5 --jitter-ms 2

`biact up netns` runs one on the host whose router the other host's router connects to, and points that
connection at it. Why user space: the kernels this project runs on in CI have no `netem` qdisc (tc offers
tbf, htb and pfifo, which shape rate but cannot delay), and a Zenoh link between routers is one TCP (or TLS
over TCP) stream, so delaying the stream's bytes is delaying the link. TLS passes through untouched: the
relay never looks inside, and the routers still authenticate each other end to end.

Each chunk read from one side is released to the other side `delay ± jitter` (uniform) after it arrived,
and never before the chunk read before it (a stream keeps its order, as a link's packets mostly do), in
both directions. Packet loss is not done here: a relay terminates TCP, so loss belongs below it, on the veth
link (iptables' statistic match; deploy/netns.py), where TCP then has to recover from it as on a real link.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import random
import signal
import socket
import threading
import time

log = logging.getLogger("biact.link_relay")

READ_SIZE = 1 << 16


def parse_addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}: expected ADDRESS:PORT")
    return host.strip("[]"), int(port)


class LinkParams:
    """The delay and jitter now (seconds); a control file may change them while the relay runs."""

    def __init__(self, delay_s: float, jitter_s: float, seed: int = 0) -> None:
        self.delay_s, self.jitter_s = delay_s, jitter_s
        self.rng = random.Random(seed)

    def sample(self) -> float:
        j = self.rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s else 0.0
        return max(0.0, self.delay_s + j)


class DelayLine:
    """Release times for a stream's chunks: arrival + delay ± jitter, never earlier than the previous one."""

    def __init__(self, params: LinkParams) -> None:
        self.params = params
        self._last = 0.0

    def release_at(self, arrived: float) -> float:
        self._last = max(self._last, arrived + self.params.sample())
        return self._last


def _shut(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)


def pump(
    src: socket.socket, dst: socket.socket, line: DelayLine, counters: dict[str, int], name: str
) -> None:
    """Forward src -> dst through the delay line; threads, not asyncio: time.sleep waits to the microsecond,
    an event loop's epoll timeout rounds every wait up to the next millisecond."""
    pending: queue.SimpleQueue[tuple[float, bytes] | None] = queue.SimpleQueue()

    def release() -> None:
        while (item := pending.get()) is not None:
            at, data = item
            wait = at - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            try:
                dst.sendall(data)
            except OSError:
                break
            counters[name] += len(data)
        _shut(dst)
        _shut(src)

    sender = threading.Thread(target=release, daemon=True, name=f"relay-{name}-out")
    sender.start()
    try:
        while data := src.recv(READ_SIZE):
            pending.put((line.release_at(time.monotonic()), data))
    except OSError:
        pass
    finally:
        pending.put(None)
        sender.join()


class Relay:
    def __init__(
        self,
        listen: tuple[str, int],
        target: tuple[str, int],
        delay_s: float,
        jitter_s: float,
        seed: int = 0,
        control: str | None = None,
    ) -> None:
        self.listen, self.target = listen, target
        self.params = LinkParams(delay_s, jitter_s, seed)
        self.control = control
        self._control_mtime = 0.0
        self.counters = {"connections": 0, "to_target": 0, "from_target": 0}
        self._server = socket.create_server(listen, reuse_port=False)
        self._server.settimeout(0.2)

    def _connection(self, client: socket.socket) -> None:
        self.counters["connections"] += 1
        try:
            upstream = socket.create_connection(self.target, timeout=5.0)
        except OSError as exc:
            log.warning("target %s:%d unreachable: %s", *self.target, exc)
            client.close()
            return
        upstream.settimeout(None)
        for sock in (client, upstream):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        args = (client, upstream, DelayLine(self.params), self.counters, "to_target")
        up = threading.Thread(target=pump, daemon=True, args=args)
        up.start()
        pump(upstream, client, DelayLine(self.params), self.counters, "from_target")
        up.join()
        client.close()
        upstream.close()

    def _read_control(self) -> None:
        """The control file holds 'DELAY_MS JITTER_MS'; a change applies to the next chunk each way."""
        if not self.control:
            return
        try:
            mtime = os.stat(self.control).st_mtime_ns
            if mtime == self._control_mtime:
                return
            self._control_mtime = mtime
            with open(self.control) as f:
                delay_ms, jitter_ms = (float(v) for v in f.read().split()[:2])
        except (OSError, ValueError) as exc:
            log.warning("control file %s: %s", self.control, exc)
            return
        jitter_ms = min(jitter_ms, delay_ms)
        self.params.delay_s, self.params.jitter_s = delay_ms / 1e3, jitter_ms / 1e3
        log.info("delay now %.1f ms ± %.1f ms", delay_ms, jitter_ms)

    def serve(self, stop: threading.Event) -> None:
        p = self.params
        log.info("relay %s:%d -> %s:%d, delay %.1f ms ± %.1f ms", *self.listen, *self.target,
                 p.delay_s * 1e3, p.jitter_s * 1e3)
        with self._server:
            while not stop.is_set():
                self._read_control()
                try:
                    client, _ = self._server.accept()
                except TimeoutError:
                    continue
                client.settimeout(None)
                threading.Thread(target=self._connection, args=(client,), daemon=True).start()
        log.info("relay stopped: %s", self.counters)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", type=parse_addr, required=True, help="ADDRESS:PORT to accept on")
    parser.add_argument("--target", type=parse_addr, required=True, help="ADDRESS:PORT to forward to")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay added each way (ms)")
    parser.add_argument("--jitter-ms", type=float, default=0.0, help="± uniform jitter around it (ms)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the jitter")
    parser.add_argument(
        "--control",
        default=None,
        help="file holding 'DELAY_MS JITTER_MS', re-read when it changes (tests impair a running "
        "link with it)",
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.link_relay", description=__doc__.split("\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.delay_ms < 0 or args.jitter_ms < 0 or args.jitter_ms > args.delay_ms:
        parser.error("--delay-ms and --jitter-ms must be >= 0, and the jitter no larger than the delay")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    Relay(args.listen, args.target, args.delay_ms / 1e3, args.jitter_ms / 1e3, args.seed, args.control).serve(
        stop
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
