"""The observation a policy answers, its checks against a checkpoint, and its conversion to model input.

Observation contract (shared by the Zenoh server and in-process sim evaluation):
    t_ns      int: the time the observation describes (deployment clock)
    arms      {arm: ArmObservation(pos, vel, tau)}: the FOLLOWER's state at t_ns, each float [J] in the
              checkpoint's joint order for that arm (rad, rad/s, N*m)
    images    {camera: uint8 [H, W, 3] RGB}: any size with the checkpoint's aspect ratio; resized here

`check()` returns the reason an observation must not reach the model (wrong arms, joint count, non-finite
values, missing cameras, wrong image shape), or None. The server counts rejections and shows the last reason
in status; the runner raises ObservationError.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.errors import BiactError
from policy_server.configuration_biact import BiActConfig
from policy_server.variants import ALL_FIELDS

ASPECT_TOLERANCE = 0.03  # relative: 640x360 feeding a 112x64 model is fine, 640x480 is not


class ObservationError(BiactError):
    """An observation does not match the checkpoint; never fed to the model."""


@dataclass
class ArmObservation:
    pos: np.ndarray
    vel: np.ndarray
    tau: np.ndarray


@dataclass
class Observation:
    t_ns: int
    arms: dict[str, ArmObservation]
    images: dict[str, np.ndarray] = field(default_factory=dict)


def check(obs: Observation, cfg: BiActConfig) -> str | None:
    """Why obs cannot be fed to a model with config cfg, or None if it can."""
    missing = [a for a in cfg.arms if a not in obs.arms]
    if missing:
        return f"arms {missing} missing (model needs {cfg.arms}, got {sorted(obs.arms)})"
    for arm in cfg.arms:
        j = len(cfg.joints_of(arm))
        a = obs.arms[arm]
        for f in ALL_FIELDS:
            v = np.asarray(getattr(a, f))
            if v.shape != (j,):
                return f"arm {arm!r} {f}: shape {list(v.shape)}, model needs [{j}]"
            if f in cfg.in_fields and not np.all(np.isfinite(v)):
                return f"arm {arm!r} {f}: non-finite values"
    missing = [c for c in cfg.cameras if c not in obs.images]
    if missing:
        return f"cameras {missing} missing (model needs {cfg.cameras}, got {sorted(obs.images)})"
    want = cfg.image_size[1] / cfg.image_size[0]
    for cam in cfg.cameras:
        img = obs.images[cam]
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            desc = f"{img.dtype} {list(img.shape)}" if isinstance(img, np.ndarray) else type(img).__name__
            return f"camera {cam!r}: expected uint8 [H, W, 3], got {desc}"
        got = img.shape[1] / img.shape[0]
        if abs(got - want) / want > ASPECT_TOLERANCE:
            return (
                f"camera {cam!r}: {img.shape[1]}x{img.shape[0]} has aspect {got:.3f}, model "
                f"{cfg.image_size[1]}x{cfg.image_size[0]} needs {want:.3f}"
            )
    return None


def state_vector(obs: Observation, cfg: BiActConfig) -> np.ndarray:
    """The model's state input [Ds], field-major over the concatenated arms (samples.rows_to_vector order)."""
    return np.concatenate(
        [
            np.concatenate([np.asarray(getattr(obs.arms[a], f), dtype=np.float32) for a in cfg.arms])
            for f in cfg.in_fields
        ]
    )


def image_stack(obs: Observation, cfg: BiActConfig) -> np.ndarray:
    """uint8 [N, H, W, 3] in the model's camera order and size."""
    h, w = cfg.image_size
    if not cfg.cameras:
        return np.zeros((0, h, w, 3), dtype=np.uint8)
    out = np.empty((len(cfg.cameras), h, w, 3), dtype=np.uint8)
    for i, cam in enumerate(cfg.cameras):
        img = obs.images[cam]
        if img.shape[:2] == (h, w):
            out[i] = img
        else:
            import cv2

            out[i] = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return out
