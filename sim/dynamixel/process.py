"""Run a DxlEmulator in a child process, so its Python work does not share the GIL with the bus under test
(the benchmark), and talk to it through a pipe: `emu.call("register", 3, "Torque_Enable")`, `emu.stats()`,
`emu.cpu_s()`."""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import os
import time
from collections.abc import Iterable
from multiprocessing.connection import Connection
from typing import Any


def _child(conn: Connection, ids: list[int], kwargs: dict[str, Any], nice: int) -> None:
    from .emulator import DxlEmulator

    if nice:
        os.nice(nice)  # before the serving thread starts: threads inherit it
    emu = DxlEmulator(ids, **kwargs).start()
    conn.send(emu.port)
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "__stop__":
                break
            name, args = msg
            try:
                if name == "stats":
                    conn.send(("ok", dataclasses.asdict(emu.stats)))
                elif name == "cpu_s":  # this process's CPU time (all threads): what the emulator costs a host
                    conn.send(("ok", time.process_time()))
                else:
                    conn.send(("ok", getattr(emu, name)(*args)))
            except Exception as e:  # report, keep serving
                conn.send(("error", repr(e)))
    except EOFError:
        pass
    finally:
        emu.stop()


class EmulatorProcess:
    """`with EmulatorProcess([1, 2, 3], baud=4_000_000, wire_timing=True) as emu: DynamixelBus(emu.port,
    ...)`"""

    def __init__(self, ids: Iterable[int], *, nice: int = 0, **kwargs: Any) -> None:
        """kwargs: DxlEmulator's. nice: the child's niceness increment; a benchmark gives the host under test
        the CPU first, as motors on a real bus never take it from the host."""
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child, args=(child, list(ids), kwargs, nice), daemon=True,
                                 name="dxl-emulator")
        self._proc.start()
        if not self._conn.poll(30.0):
            self._proc.kill()
            raise RuntimeError("DYNAMIXEL emulator process did not start")
        self.port: str = self._conn.recv()

    def call(self, method: str, *args: Any) -> Any:
        self._conn.send((method, args))
        status, value = self._conn.recv()
        if status != "ok":
            raise RuntimeError(f"emulator {method}{args}: {value}")
        return value

    def stats(self) -> dict[str, Any]:
        return self.call("stats")

    def cpu_s(self) -> float:
        """CPU seconds the emulator's process has used so far (its serving thread and everything else)."""
        return self.call("cpu_s")

    def close(self) -> None:
        if self._proc.is_alive():
            with contextlib.suppress(OSError):
                self._conn.send(("__stop__",))
            self._proc.join(timeout=3.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
