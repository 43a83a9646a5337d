"""Synthetic but physically plausible Episode100 objects, for unit tests and benchmarks only (never for claims
about task success).

Each episode is a smooth reach: the leader's joints follow a minimum-jerk move from a home pose to a target
that depends on the episode, the follower tracks the leader with a 20 ms lag (bilateral tracking), velocities
are the time derivatives, and the torques are gravity-like (cos of the shoulder angle) plus a contact term
while the gripper is closed, scaled by a per-episode object mass. One camera shows a bright square at the
target position, another moves with the arm, so the images carry the information the policy needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.timing import ROW_NS

try:  # the real contract type, once policy_server.dataset lands; same fields either way
    from policy_server.dataset import Episode100  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - depends on the order the team's commits land

    @dataclass
    class Episode100:  # type: ignore[no-redef]
        name: str
        source: Path
        phase: int
        t_ns: np.ndarray
        arms: list[str]
        joints: list[str]
        follower: np.ndarray
        leader: np.ndarray
        images: dict[str, np.ndarray]
        frame_index: dict[str, np.ndarray]
        meta: dict[str, Any] = field(default_factory=dict)


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def make_episode(
    index: int,
    *,
    arms: tuple[str, ...] = ("main",),
    joints_per_arm: int = 5,
    steps: int = 80,
    cameras: tuple[str, ...] = ("top", "wrist"),
    image_size: tuple[int, int] = (32, 56),
    seed: int = 0,
) -> Episode100:
    """One synthetic episode at 100 Hz (see module docstring)."""
    rng = np.random.default_rng(seed * 1000 + index)
    dt = 0.01
    t = np.arange(steps) * dt
    jt = joints_per_arm * len(arms)
    home = rng.uniform(-0.2, 0.2, jt)
    target = home + rng.uniform(-0.8, 0.8, jt)
    s = _min_jerk(t / (t[-1] * 0.8))
    lead_pos = home[None] + (target - home)[None] * s[:, None]
    lag = 2  # follower 20 ms behind the leader
    fol_pos = np.concatenate([np.repeat(lead_pos[:1], lag, 0), lead_pos[:-lag]]) + rng.normal(
        0, 1e-3, (steps, jt)
    )
    mass = rng.uniform(0.05, 0.2)
    closed = (s > 0.6).astype(float)

    def torque(pos: np.ndarray) -> np.ndarray:
        tau = 0.3 * np.cos(pos) * (1 + mass)
        tau[:, joints_per_arm - 1 :: joints_per_arm] += 0.5 * closed[:, None] * mass * 10  # gripper squeeze
        return tau

    leader = np.stack([lead_pos, np.gradient(lead_pos, dt, axis=0), -torque(lead_pos)], axis=1)
    follower = np.stack([fol_pos, np.gradient(fol_pos, dt, axis=0), torque(fol_pos)], axis=1)
    h, w = image_size
    images, frame_index = {}, {}
    for ci, cam in enumerate(cameras):
        frames = np.full((steps, h, w, 3), 30, dtype=np.uint8)
        for i in range(steps):
            u = target[0] if ci == 0 else fol_pos[i, 0]
            v = target[1] if ci == 0 else fol_pos[i, 1]
            cx = int(np.clip((u + 1.2) / 2.4, 0, 1) * (w - 8))
            cy = int(np.clip((v + 1.2) / 2.4, 0, 1) * (h - 8))
            frames[i, cy : cy + 8, cx : cx + 8] = (230, 200 - 40 * ci, 40 + 60 * ci)
        images[cam] = frames
        frame_index[cam] = np.arange(steps, dtype=np.int64)
    joints = [
        f"{a}/j{j + 1}" if j < joints_per_arm - 1 else f"{a}/gripper"
        for a in arms
        for j in range(joints_per_arm)
    ]
    return Episode100(
        name=f"synthetic_{index:03d}",
        source=Path(f"synthetic_{index:03d}.mcap"),
        phase=0,
        t_ns=(np.arange(steps, dtype=np.int64) * ROW_NS),
        arms=list(arms),
        joints=joints,
        follower=follower.astype(np.float32),
        leader=leader.astype(np.float32),
        images=images,
        frame_index=frame_index,
        meta={"synthetic": True, "mass": float(mass)},
    )


def make_episodes(n: int, **kw: Any) -> list[Episode100]:
    return [make_episode(i, **kw) for i in range(n)]
