"""`python -m services.arm_driver.torque_off --config F --rig R`: torque off on every motor of a rig, after
its arm driver has exited, however it exited.

Why a separate process: the arm driver turns torque off on every exit path it lives through (exceptions,
SIGINT, SIGTERM, estop; hardware/exit_guard.py), but a SIGKILL, the kernel's OOM killer or a segfault in a
native library end it with no code of its own left to run, and the motors keep the last goal current. So
whoever supervises the driver runs this right after it exits: systemd as the unit's ExecStopPost= (which
runs after every stop, a crash or a kill included), `biact up` as the row's post-exit command
(deploy/process_table.py). It opens each arm's buses, writes Torque_Enable = 0 and reads it back; when a bus
will not come up (a motor that no longer answers a ping), it still broadcasts the torque-off write.

Why not the motors' own Bus Watchdog (address 98): on the XM430 it stops the motion when the host goes
quiet, but leaves Torque_Enable at 1 and makes the goal registers read-only until it is cleared (ROBOTIS
e-Manual, Bus Watchdog); it is the fallback for a host that dies as a whole (power, kernel panic), where no
process is left to run this, not the way to end a killed driver's torque.
"""

from __future__ import annotations

import argparse
import logging
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any

from common.entry import standalone_main

log = logging.getLogger("biact.torque_off")

TORQUE_ENABLE = 64
BROADCAST_ID = 254


def _broadcast_off(port: str, baud: int) -> bool:
    """Torque_Enable = 0 to every ID on the port, no status expected (a silent motor still hears it)."""
    import dynamixel_sdk as sdk

    ph = sdk.PortHandler(port)
    try:
        if not (ph.openPort() and ph.setBaudRate(baud)):
            return False
        pk = sdk.PacketHandler(2.0)
        ok = False
        for _ in range(3):
            ok = pk.write1ByteTxOnly(ph, BROADCAST_ID, TORQUE_ENABLE, 0) == sdk.COMM_SUCCESS or ok
        return ok
    finally:
        ph.closePort()


def torque_off(port: str, ids: tuple[int, ...], baud: int) -> str:
    """Torque off on one bus; a one-line account of what was confirmed."""
    from common.motor_bus import BusFault
    from services.arm_driver.hardware.dynamixel_bus import DynamixelBus

    bus = DynamixelBus(port, list(ids), baud=baud)
    try:
        bus.connect()  # connect itself writes Torque_Enable = 0 to every motor first
        bus.disable()  # ... and this reads it back from each one, rewriting where it is still on
        if bus.torque_off_unconfirmed:
            sent = _broadcast_off(port, baud)
            how = "sent" if sent else "FAILED"
            return f"{port}: off, unconfirmed {list(bus.torque_off_unconfirmed)} (broadcast {how})"
        return f"{port}: off, confirmed by {list(ids)}"
    except BusFault as exc:
        sent = _broadcast_off(port, baud)
        return f"{port}: bus did not come up ({exc}); broadcast torque off {'sent' if sent else 'FAILED'}"
    finally:
        bus.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, type=Path, help="the deployment file the driver ran with")
    parser.add_argument("--rig", required=True, help="the rig whose motors to turn off")


def run(args: argparse.Namespace) -> int:
    from services.arm_driver.config import load_driver_config

    cfg = load_driver_config(args.config, args.rig)
    if cfg.rig.backend != "dynamixel":
        log.info("rig %s runs the %s backend: no motors to turn off", args.rig, cfg.rig.backend)
        return 0
    failed = False
    for arm in cfg.rig.arms:
        for port, ids in ((arm.leader_port, arm.leader_ids), (arm.follower_port, arm.follower_ids)):
            line = torque_off(port, ids, arm.baud)
            failed |= "FAILED" in line
            log.info("%s %s", arm.name, line)
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    return standalone_main("python -m services.arm_driver.torque_off", __doc__, add_arguments, run, argv)


# ------------------------------------------------------------------------ measured against the emulator


def torque_after_sigkill(work: Path, settle_s: float = 5.0) -> dict[str, Any]:
    """The check `biact faults` and the tests run: an arm driver on two emulated XM430 buses (ptys) under
    `biact up`, torque on (mode hold), SIGKILL; then every motor's Torque_Enable through the emulators' side
    channel. Returns {"ok": bool, "measured": str}."""
    from common.messages import Command
    from common.transport import TransportConfig, TypedPublisher, open_session
    from deploy.deployment import load_deployment
    from deploy.launcher import Launcher
    from deploy.process_table import expand
    from sim.dynamixel.process import EmulatorProcess

    leader, follower = (11, 12, 13, 14, 15), (1, 2, 3, 4, 5)
    work.mkdir(parents=True, exist_ok=True)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with EmulatorProcess(leader, baud=4_000_000) as lead, EmulatorProcess(follower, baud=4_000_000) as foll:
        cfg = work / "hw.toml"
        cfg.write_text(f"""
[deployment]
clock = "realtime"
[hosts.local]
address = "127.0.0.1"
roles = ["router", "arm"]
[zenoh.routers]
local = "tcp/127.0.0.1:{port}"
[rigs.omx]
host = "local"
robot = "omx"
backend = "dynamixel"
[rigs.omx.arms.main]
leader_port = "{lead.port}"
follower_port = "{foll.port}"
leader_ids = {list(leader)}
follower_ids = {list(follower)}
baud = 4000000
""")
        procs = expand(load_deployment(cfg), "local", str(cfg))
        log_file = open(work / "launcher.log", "w", buffering=1)  # noqa: SIM115 - closed below
        la = Launcher(procs, out=log_file)
        t = threading.Thread(target=la.run, daemon=True)
        t.start()

        def on(emu: EmulatorProcess) -> set[int]:
            return set(emu.call("torque_enabled").values())

        session = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            cmd = TypedPublisher(session, "biact/omx/cmd")
            end = time.monotonic() + 120
            while time.monotonic() < end and not (on(lead) == {1} and on(foll) == {1}):
                cmd.put(Command(rig="omx", mode="hold", reason="torque check"))
                time.sleep(0.5)
            was_on = on(lead) == {1} and on(foll) == {1}
            driver = next(c for c in la.children if c.proc.name == "arm_driver_omx")
            t_kill = time.monotonic()
            if driver.popen is not None:
                driver.popen.send_signal(signal.SIGKILL)
            off_after = None
            while time.monotonic() < t_kill + settle_s:
                if on(lead) == {0} and on(foll) == {0}:
                    off_after = time.monotonic() - t_kill
                    break
                time.sleep(0.02)
            final = {**{f"L{i}": v for i, v in lead.call("torque_enabled").items()},
                     **{f"F{i}": v for i, v in foll.call("torque_enabled").items()}}
        finally:
            session.close()
            la.stopping.set()
            t.join(timeout=60)
            log_file.close()
    if not was_on:
        return {"ok": False, "measured": "torque never came on (the driver did not take the hold command)"}
    if off_after is None:
        return {"ok": False, "measured": f"still on {settle_s:g} s after the kill: {final}"}
    return {"ok": True, "measured": f"on in all 10 motors before; Torque_Enable 0 in all 10 "
            f"{off_after:.2f} s after the SIGKILL"}


if __name__ == "__main__":
    raise SystemExit(main())

