"""Helpers for the recording tests: realistic publishers of state blocks and camera frames over real Zenoh,
the recorder as a real subprocess, and the deterministic 1 kHz signals the dataset test checks values against.

Fixtures (function-scoped):
- signals           signal(tick, arm_index, side) -> np.ndarray [n, 3, J] (pos, vel, tau) the publisher sends
- state_publisher   StatePublisher class: 100 blocks/s per arm of 10 samples each, first_tick continuous
- frame_publisher   FramePublisher class: JPEG frames at a rate with consecutive seq
- recorder_proc     start_recorder(port, out_dir, *extra) -> Popen of `python -m services.recorder.main`
- jpeg              a real encoded JPEG (noise + gradient, ~20 KB at 320x180)
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from common import keys
from common.messages import ArmSignals, CameraFrame, JointStateBlock
from common.transport import TypedPublisher
from tests.conftest import die_with_test

REPO = Path(__file__).resolve().parents[2]
JOINTS = ["j1", "j2", "j3", "j4", "gripper"]
T0_NS = 1_700_000_000_000_000_000


def signal_values(ticks: np.ndarray, arm: int, side: int) -> np.ndarray:
    """[n, 3, J] pos/vel/tau at the given ticks: smooth, distinct per arm, side, joint and row."""
    t = ticks[:, None].astype(np.float64) * 1e-3
    j = np.arange(len(JOINTS))[None, :]
    pos = np.sin(t * (1 + j) + arm) + 0.1 * side
    vel = np.cos(t * (1 + j) + arm) * (1 + j)
    tau = 0.01 * ticks[:, None] + j + 10 * arm + 100 * side
    return np.stack([pos, vel, tau], axis=1)


def make_block(rig: str, arm: str, arm_idx: int, first_tick: int, n: int = 10) -> JointStateBlock:
    ticks = np.arange(first_tick, first_tick + n)
    sides = []
    for side in (0, 1):  # 0 follower, 1 leader
        v = signal_values(ticks, arm_idx, side)
        sides.append(
            ArmSignals(pos=v[:, 0], vel=v[:, 1], tau=v[:, 2], i_cmd=v[:, 2] * 0.5, i_meas=v[:, 2] * 0.4)
        )
    return JointStateBlock(
        t_ns=T0_NS + first_tick * 1_000_000,
        rig=rig,
        arm=arm,
        joints=list(JOINTS),
        first_tick=first_tick,
        n=n,
        mode="teleop",
        follower=sides[0],
        leader=sides[1],
    )


class StatePublisher(threading.Thread):
    """Publishes state blocks for each arm at 100 blocks/s, paced to wall time (like the arm driver)."""

    def __init__(self, session: Any, rig: str, arms: tuple[str, ...], first_tick: int = 5_003) -> None:
        super().__init__(daemon=True)
        self.rig, self.arms = rig, arms
        self.pubs = [TypedPublisher(session, keys.state(rig, a)) for a in arms]
        self.tick = first_tick
        self.first_tick = first_tick
        self.blocks = 0  # per arm
        self.stop_flag = threading.Event()

    def run(self) -> None:
        nxt = time.monotonic()
        while not self.stop_flag.is_set():
            for i, (arm, pub) in enumerate(zip(self.arms, self.pubs, strict=True)):
                pub.put(make_block(self.rig, arm, i, self.tick))
            self.tick += 10
            self.blocks += 1
            nxt += 0.01
            d = nxt - time.monotonic()
            if d > 0:
                time.sleep(d)

    def stop(self) -> None:
        self.stop_flag.set()
        self.join(5)


class FramePublisher(threading.Thread):
    """Publishes one camera's JPEG frames at rate_hz; t_ns on the same clock as the state blocks."""

    def __init__(
        self, session: Any, rig: str, camera: str, jpeg: bytes, rate_hz: float, clock: Callable[[], int]
    ) -> None:
        super().__init__(daemon=True)
        self.rig, self.camera, self.jpeg, self.rate = rig, camera, jpeg, rate_hz
        self.pub = TypedPublisher(session, keys.camera(rig, camera))
        self.clock = clock
        self.frames = 0
        self.first_t_ns: int | None = None
        self.stop_flag = threading.Event()

    def run(self) -> None:
        nxt = time.monotonic()
        while not self.stop_flag.is_set():
            t_ns = self.clock()
            if self.first_t_ns is None:
                self.first_t_ns = t_ns
            self.pub.put(
                CameraFrame(
                    t_ns=t_ns,
                    rig=self.rig,
                    camera=self.camera,
                    encoding="jpeg",
                    width=320,
                    height=180,
                    data=self.jpeg,
                )
            )
            self.frames += 1
            nxt += 1.0 / self.rate
            d = nxt - time.monotonic()
            if d > 0:
                time.sleep(d)

    def stop(self) -> None:
        self.stop_flag.set()
        self.join(5)


def _jpeg() -> bytes:
    rng = np.random.default_rng(0)
    img = np.clip(rng.normal(128, 40, (180, 320, 3)) + np.linspace(0, 80, 320)[None, :, None], 0, 255)
    ok, enc = cv2.imencode(".jpg", img.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return enc.tobytes()


@pytest.fixture
def jpeg() -> bytes:
    return _jpeg()


@pytest.fixture
def signals() -> Callable[[np.ndarray, int, int], np.ndarray]:
    return signal_values


@pytest.fixture
def state_publisher() -> type[StatePublisher]:
    return StatePublisher


@pytest.fixture
def frame_publisher() -> type[FramePublisher]:
    return FramePublisher


@pytest.fixture
def block_factory() -> Callable[..., JointStateBlock]:
    return make_block


@pytest.fixture
def recorder_proc() -> Iterator[Callable[..., subprocess.Popen]]:
    procs: list[subprocess.Popen] = []

    def start(port: int, out_dir: Path, *extra: str) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # A log file, not a pipe: a pipe nobody reads fills up and blocks the recorder.
        log = open(Path(out_dir).parent / f"recorder-{port}.log", "w")  # noqa: SIM115 - closed by the OS
        cmd = [
            sys.executable,
            "-m",
            "services.recorder.main",
            "--out",
            str(out_dir),
            "--rig",
            "r1",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            *extra,
        ]
        p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
                             preexec_fn=die_with_test)
        p.log_path = log.name  # type: ignore[attr-defined]
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
