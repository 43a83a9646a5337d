"""`biact serve`: the policy server process. A thin shell: config -> session -> runner (warm-up) -> loop.

    biact serve --checkpoint runs/ckpt --rig omx --connect tcp/127.0.0.1:7447
    biact serve --config serve.toml
    biact serve --config deploy/sim.toml     # a deployment file: its [policy] table and the host's router

serve.toml:
    checkpoint = "runs/ckpt"
    rigs = ["omx"]
    device = "cuda"            # optional: auto | cpu | cuda
    mode = "auto"              # optional inference mode: auto | eager | bf16 | graph | compile |
                               # onnxruntime | openvino | jit (auto: the fastest installed; inference.py)
    replan_s = 0.1             # optional: a new chunk at least this often (rig time; common.chunk_schedule);
                               #   default: the checkpoint's recommendation (its config.json "execution")
    threshold = 0.5            # optional: ...or when fewer than threshold * k rows are left
    lockstep = []              # optional: rigs whose sim world waits for chunks (deployment pace "lockstep")
    max_rate_hz = 0.0          # optional cap (0: as fast as the model allows)
    [transport]                # common.transport.TransportConfig
    mode = "peer"
    connect = ["tcp/127.0.0.1:7447"]

A recurrent checkpoint (`lstm`) is stepped once per chunk, so its schedule must re-plan every step it was
trained at (replan_s = 0.01): a deployment whose [rigs.<rig>.chunks] table says otherwise is refused with the
field to change, because the lockstep world reads the same table.

The logic lives in policy_server.serving; the model in policy_server.runner. Python entry point:
`serve(ServeConfig(...), stop_event)`.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.chunk_schedule import ChunkSchedule, parse_schedule
from common.deployment import host_wake_latency_us, read_deployment, transport_for_host
from common.entry import standalone_main
from common.errors import BiactError, ConfigError
from common.sd_notify import Heartbeat, Notifier
from common.transport import TransportConfig, open_session

log = logging.getLogger("policy_server")


@dataclass
class ServeConfig:
    checkpoint: Path
    rigs: list[str]
    device: str = "auto"
    mode: str = "auto"
    replan_s: float | None = None  # None: the checkpoint's recommended schedule
    threshold: float | None = None
    lockstep: list[str] = field(default_factory=list)
    max_rate_hz: float = 0.0
    max_frame_age_ms: float = 250.0
    threads: int = 0  # torch CPU threads; 0: torch's default, but 1 on a machine with <= 2 cores
    decoders: int = -1  # frame decoder threads; -1: one per camera stream, up to the cores; 0: the loop's
    stall_ms: float = 20.0  # a rig clock stopped this long with its observation unanswered: answer it
    # PM QoS wake-latency hold (common/realtime.hold_wake_latency): an idle CPU that polls instead of
    # halting answers the next observation without a cold wake-up. -1 (None here): leave the kernel's default.
    wake_latency_us: int | None = 0
    transport: TransportConfig = field(default_factory=TransportConfig)
    schedule_source: str = "--replan-s"  # where an explicit schedule came from (named in errors)

    def __post_init__(self) -> None:
        from common.names import check_name
        from policy_server.inference import MODES

        if not self.rigs:
            raise ValueError("rigs: at least one rig to serve")
        for r in self.rigs:
            check_name(r, "rig")
        if self.mode not in MODES:
            raise ValueError(f"mode: {self.mode!r} is not one of {', '.join(MODES)}")
        ChunkSchedule(self.replan_s or 0.1, self.threshold or 0.5)  # raises ValueError naming a bad value
        unknown = [r for r in self.lockstep if r not in self.rigs]
        if unknown:
            raise ValueError(f"lockstep: rigs {unknown} are not served (rigs: {self.rigs})")
        if self.wake_latency_us is not None and self.wake_latency_us < 0:
            self.wake_latency_us = None  # -1 (the only way a TOML file or a flag can say none): do not hold


    def schedule_for(self, meta: dict[str, Any]) -> ChunkSchedule:
        """The chunk schedule to serve a checkpoint (its config.json `meta`) with: the explicit one, else the
        checkpoint's recommendation. A recurrent checkpoint must re-plan at the step it was trained at."""
        rec = meta.get("execution") or {}
        sched = ChunkSchedule(
            replan_s=self.replan_s if self.replan_s is not None else float(rec.get("replan_s", 0.1)),
            threshold=self.threshold if self.threshold is not None else float(rec.get("threshold", 0.5)))
        step_s = int(meta.get("robot", {}).get("dt_ns", 0)) * 1e-9
        if meta.get("recurrent") and abs(sched.replan_s - step_s) > 1e-9:
            raise ConfigError(self.schedule_source, "replan_s",
                              f"{sched.replan_s:g} s: the recurrent {meta.get('variant')} checkpoint "
                              f"{self.checkpoint} is stepped once per chunk and was trained at one step per "
                              f"{step_s:g} s", f"{step_s:g}")
        return sched


def _device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise BiactError(f"device {name}: CUDA is not available on this machine")
    return name


def serve(cfg: ServeConfig, stop: threading.Event, ready: threading.Event | None = None) -> None:
    """Run the server until stop is set. Loads and warms the model BEFORE declaring liveliness."""
    import os

    from policy_server.runner import PolicyRunner
    from policy_server.serving import PolicyServer

    device = _device(cfg.device)
    held = False
    if cfg.wake_latency_us is not None:
        from common.realtime import hold_wake_latency

        held = bool(hold_wake_latency(cfg.wake_latency_us))
        if held:
            log.info("holding the CPU wake-up latency at %d µs (PM QoS) while serving", cfg.wake_latency_us)
    if cfg.threads > 0:
        import torch

        torch.set_num_threads(cfg.threads)
    elif device == "cpu":
        import torch

        if (os.cpu_count() or 1) <= 2 and "OMP_NUM_THREADS" not in os.environ and torch.get_num_threads() > 1:
            # a small machine also runs the arm driver's 1 kHz loop: leave it a core (--threads overrides)
            torch.set_num_threads(1)
            log.info("CPU inference on 1 thread (this machine has %d cores)", os.cpu_count())
    from policy_server.checkpoint import read_config

    schedule = cfg.schedule_for(read_config(cfg.checkpoint))  # before the warm-up: a bad table fails fast
    runner = PolicyRunner(
        cfg.checkpoint,
        device=device,
        mode=cfg.mode,
        warmup_batches=tuple(sorted({1, len(cfg.rigs)})),
    )
    with open_session(cfg.transport) as session:
        server = PolicyServer(
            runner,
            session,
            list(cfg.rigs),
            schedule=schedule,
            lockstep=cfg.lockstep,
            max_rate_hz=cfg.max_rate_hz,
            max_frame_age_ms=cfg.max_frame_age_ms,
            stall_ms=cfg.stall_ms,
            decoders=None if cfg.decoders < 0 else cfg.decoders,
        )
        import torch

        server.settings.update({
            "torch_threads": float(torch.get_num_threads()),
            # -1: the kernel's own idle states (no hold asked for, or the hold refused)
            "wake_latency_us": float(cfg.wake_latency_us) if held and cfg.wake_latency_us is not None
            else -1.0,
            "nice": float(os.getpriority(os.PRIO_PROCESS, 0)),
            "cpu_count": float(os.cpu_count() or 1),
        })
        notifier = Notifier()
        heartbeat = Heartbeat(notifier, lambda: not stop.is_set())  # the process and its loop are alive
        try:
            server.start()
            if ready is not None:
                ready.set()
            notifier.ready()  # systemd Type=notify / `biact up`: model warm, subscribed, token declared
            heartbeat.start()
            server.run(stop)
        finally:
            heartbeat.stop()
            server.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="serve.toml (see module docs); flags below override it")
    p.add_argument("--checkpoint", type=Path, help="checkpoint folder written by `biact train`")
    p.add_argument("--rig", action="append", dest="rigs", help="rig to serve (repeat for several)")
    p.add_argument("--device", help="auto, cpu, cuda (default auto)")
    p.add_argument("--mode", help="inference mode: auto, eager, bf16, graph, compile, onnxruntime, openvino, "
                   "jit (default auto: graph on CUDA, the fastest installed exported engine on CPU)")
    p.add_argument("--replan-s", type=float,
                   help="a new chunk at least this often, in rig time (default: the checkpoint's "
                        "recommendation, 0.1 for Bi-ACT, 0.01 for the recurrent lstm; common.chunk_schedule)")
    p.add_argument("--threshold", type=float,
                   help="...or when rows left < threshold * k (default: the checkpoint's, 0.5)")
    p.add_argument("--lockstep", action="store_true",
                   help="the rigs' sim worlds wait for chunks (pace lockstep): answer the instant they pause")
    p.add_argument("--max-rate-hz", type=float, help="cap on inferences per second per rig (default none)")
    p.add_argument(
        "--threads",
        type=int,
        help="torch CPU threads (default torch's; 1 is often faster on a busy 2-core machine)",
    )
    p.add_argument(
        "--decoders",
        type=int,
        help="frame decoder threads (default -1: one per camera stream up to the core count; 0: decode on "
        "the inference loop's thread when an observation is assembled)",
    )
    p.add_argument(
        "--wake-latency-us",
        type=int,
        help="hold the CPUs' wake-up latency at this many µs while serving (PM QoS; default 0 where "
        "permitted, -1: leave the kernel's default)",
    )
    t = p.add_argument_group("transport (without --config)")
    t.add_argument(
        "--zenoh-mode", default="peer", choices=["peer", "client"], help="zenoh mode (default peer)"
    )
    t.add_argument(
        "--listen", action="append", default=[], help="zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447"
    )
    t.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to")


POLICY_KEYS = (
    "host",
    "checkpoint",
    "device",
    "rigs",
    "mode",
    "max_rate_hz",
    "max_frame_age_ms",
    "stall_ms",
    "threads",
    "decoders",
)


def from_deployment(raw: dict[str, Any], file: str) -> ServeConfig:
    """ServeConfig from a deployment file's [policy] table (deploy/sim.toml), joining the network as every
    service does: a peer connecting to its host's router, with the `policy` certificate when TLS is on."""
    pol = raw.get("policy")
    if not isinstance(pol, dict):
        raise ConfigError(file, "policy", "missing table: the deployment names no policy server")
    unknown = sorted(set(pol) - set(POLICY_KEYS))
    if unknown:
        raise ConfigError(file, f"policy.{unknown[0]}", "unknown key", ", ".join(POLICY_KEYS))
    if not pol.get("checkpoint"):
        raise ConfigError(file, "policy.checkpoint", "empty: name the checkpoint folder to serve")
    host = pol.get("host", "")
    if host not in raw.get("hosts", {}):
        raise ConfigError(
            file, "policy.host", f"unknown host {host!r}", ", ".join(raw.get("hosts", {})) or "none"
        )
    transport = transport_for_host(raw, host, file, "policy")
    kw = {k: pol[k] for k in POLICY_KEYS[2:] if k in pol}
    kw.setdefault("rigs", list(raw.get("rigs", {})))  # none named: every rig of the deployment
    # The chunk schedule and the pace are the rig's (the arm driver reads the same tables): one source, so a
    # lockstep world and its server can never disagree on when a chunk is due.
    served = kw.get("rigs", [])
    rigs_raw = raw.get("rigs", {})
    schedules = {}
    for r in served if isinstance(served, list) else []:
        if r in rigs_raw:
            schedules[r] = parse_schedule(rigs_raw[r].get("chunks", {}), file, f"rigs.{r}.chunks")
    if len(set(schedules.values())) > 1:
        raise ConfigError(file, "rigs.<rig>.chunks.replan_s",
                          f"the rigs one policy server serves need one chunk schedule, got {schedules}")
    if schedules:
        sched = next(iter(schedules.values()))
        kw["replan_s"], kw["threshold"] = sched.replan_s, sched.threshold
        kw["schedule_source"] = f"{file}: rigs.{next(iter(schedules))}.chunks"
    kw["lockstep"] = [r for r in schedules if rigs_raw[r].get("pace") == "lockstep"]
    try:
        return ServeConfig(checkpoint=Path(pol["checkpoint"]), transport=transport,
                           wake_latency_us=host_wake_latency_us(raw, host, file), **kw)
    except (TypeError, ValueError) as exc:
        raise ConfigError(file, "policy", str(exc)) from None


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    over = {
        k: v
        for k, v in (
            ("checkpoint", args.checkpoint),
            ("rigs", args.rigs),
            ("device", args.device),
            ("mode", args.mode),
            ("replan_s", args.replan_s),
            ("threshold", args.threshold),
            ("max_rate_hz", args.max_rate_hz),
            ("threads", args.threads),
            ("decoders", args.decoders),
            ("wake_latency_us", args.wake_latency_us),  # -1 becomes None in ServeConfig
        )
        if v is not None
    }
    if args.config is not None:
        from dataclasses import replace

        from common.config import load_config

        dep = read_deployment(args.config)
        cfg = (
            from_deployment(dep, str(args.config))
            if dep is not None
            else load_config(args.config, ServeConfig)
        )
        try:
            return replace(cfg, **over)
        except ValueError as exc:
            raise ConfigError(str(args.config), "<command line>", str(exc)) from None
    if args.lockstep:
        if args.config is not None:
            raise BiactError("--lockstep: with --config, the deployment's rigs.<rig>.pace says it")
        over["lockstep"] = list(args.rigs or [])
    if "checkpoint" not in over or "rigs" not in over:
        raise BiactError("give --config FILE, or --checkpoint CKPT and at least one --rig R")
    try:
        over["transport"] = TransportConfig(mode=args.zenoh_mode, listen=args.listen, connect=args.connect)
        return ServeConfig(**over)
    except ValueError as exc:
        raise BiactError(f"serve: {exc}") from None


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    serve(cfg, stop)
    log.info("policy server stopped")
    return 0


def main(argv: list[str] | None = None) -> int:
    return standalone_main("biact serve", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
