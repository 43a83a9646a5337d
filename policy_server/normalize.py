"""Per-dimension mean/std normalization at the edges of the network (DESIGN.md 8, "Normalization").

Angles (rad), velocities (rad/s) and torques (N*m) differ by orders of magnitude, so each input and output
dimension is standardized with statistics from the training episodes. The std has a floor of 1e-2 (as ACT and
LeRobot do): a joint that never moved in the data (a locked wrist) would otherwise blow up tiny noise into
huge normalized values. The stats live as buffers in the module, hence in model.safetensors, and are also
written to config.json so a person can read them.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

STD_FLOOR = 1e-2


def compute_stats(x: np.ndarray) -> dict[str, list[float]]:
    """Mean and floored std per last dimension of x [N, D] (float64 accumulation, stored as float32
    values)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1, x.shape[-1])
    if x.shape[0] == 0:
        raise ValueError("cannot compute normalization statistics from zero samples")
    mean = x.mean(axis=0)
    std = np.maximum(x.std(axis=0), STD_FLOOR)
    return {"mean": mean.astype(np.float32).tolist(), "std": std.astype(np.float32).tolist()}


class Normalizer(nn.Module):
    """x_norm = (x - mean) / std per last dimension; `unnormalize` is the inverse."""

    def __init__(self, dim: int, stats: dict[str, list[float]] | None = None) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        if stats is not None:
            self.set_stats(stats)

    def set_stats(self, stats: dict[str, list[float]]) -> None:
        mean = torch.tensor(stats["mean"], dtype=torch.float32)
        std = torch.tensor(stats["std"], dtype=torch.float32)
        if mean.shape != self.mean.shape or std.shape != self.std.shape:
            raise ValueError(
                f"normalization stats have {tuple(mean.shape)} dims, the model has {tuple(self.mean.shape)}"
            )
        if not torch.all(std >= STD_FLOOR * 0.999):
            raise ValueError(f"normalization std below the floor {STD_FLOOR}")
        self.mean.copy_(mean)
        self.std.copy_(std)

    def stats(self) -> dict[str, list[float]]:
        return {"mean": self.mean.cpu().tolist(), "std": self.std.cpu().tolist()}

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean
