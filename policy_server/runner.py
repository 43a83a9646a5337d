"""PolicyRunner: a checkpoint answering observations in-process, with no Zenoh (sim evaluation, tests, the
demo).

    runner = PolicyRunner("runs/ckpt")                      # verifies the checkpoint, loads, warms up
    chunk = runner.predict(Observation(t_ns, {"main": ArmObservation(pos, vel, tau)}, {"top": rgb, ...}))
    chunk.ref["main"]  # float32 [k, 3, J]: leader pos, vel, tau at t0_ns + i * dt_ns (zeros outside fields)

The Zenoh server wraps the same object, so what sim evaluation runs is exactly what is served.

A recurrent checkpoint (the `lstm` variant) keeps a hidden state per stream (the server's streams are its
rigs): `predict_batch(obs, streams=[...])` steps each stream's state once and `reset(stream)` starts it from
zeros (policy_server.recurrent says when). On a CPU its step runs exported to ONNX Runtime with the hidden
state as an input and an output (policy_server.engines.prepare_step, checked against eager), else eagerly in
fp32; mode="eager" keeps it eager.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from policy_server.checkpoint import load_policy, model_id
from policy_server.configuration_biact import BiActConfig
from policy_server.inference import InferenceEngine
from policy_server.observation import (
    ArmObservation,
    Observation,
    ObservationError,
    check,
    image_stack,
    state_vector,
)
from policy_server.samples import vector_to_rows

log = logging.getLogger(__name__)


@dataclass
class PolicyChunk:
    """One prediction: per arm, k leader references; row i applies at t0_ns + i * dt_ns."""

    obs_t_ns: int
    t0_ns: int
    dt_ns: int
    fields: list[str]  # rows that carry meaning (ActionChunk.fields)
    joints: dict[str, list[str]]  # per arm, bare joint names in ref's column order
    ref: dict[str, np.ndarray]  # per arm, float32 [k, 3, J]
    model: str
    infer_s: float  # wall time of the forward that produced it (shared by a batch)


class PolicyRunner:
    def __init__(
        self,
        checkpoint: str | Path,
        *,
        device: str = "cpu",
        mode: str = "auto",
        warmup_batches: Sequence[int] = (1,),
    ) -> None:
        self.policy, self.meta = load_policy(Path(checkpoint), device="cpu")
        self.cfg: BiActConfig = self.policy.cfg
        self.model_id = model_id(self.meta)
        self.recurrent = bool(getattr(self.policy, "recurrent", False))
        # a recurrent checkpoint is served step by step (_step): its chunk graph would be exported for nothing
        self.engine = InferenceEngine(self.policy, device, "eager" if self.recurrent else mode)
        self.fields = list(self.cfg.out_fields)
        self._hidden: dict[str, tuple[Any, Any]] = {}  # stream -> (h, c), recurrent checkpoints only
        self._step_engine = self._prepare_step(mode) if self.recurrent else None
        self.joints = {a: self.cfg.joints_of(a) for a in self.cfg.arms}
        n_j = {a: len(v) for a, v in self.joints.items()}
        self._slices: dict[str, slice] = {}
        start = 0
        for a in self.cfg.arms:
            self._slices[a] = slice(start, start + n_j[a])
            start += n_j[a]
        h, w = self.cfg.image_size
        t = time.perf_counter()
        self.warm_ms = self.engine.warmup(
            self.cfg.state_dim, (len(self.cfg.cameras), h, w, 3), tuple(warmup_batches)
        )
        log.info(
            "policy %s (%s, k=%d, arms %s, cameras %s at %dx%d) on %s: warm-up %.1f s, forward %.1f ms",
            self.model_id,
            self.cfg.variant,
            self.cfg.chunk_size,
            self.cfg.arms,
            self.cfg.cameras,
            w,
            h,
            self.describe(),
            time.perf_counter() - t,
            self.warm_ms,
        )

    @property
    def engine_mode(self) -> str:
        """Which engine serves the forward: the chunk engine's mode, or a recurrent checkpoint's step's."""
        if not self.recurrent:
            return self.engine.mode
        return "onnxruntime-step" if self._step_engine is not None else "eager-step"

    def describe(self) -> str:
        """What runs, for logs and status (InferenceEngine.describe, or the recurrent step's engine)."""
        if not self.recurrent or self._step_engine is None:
            return self.engine.describe()
        e = self._step_engine
        return (f"recurrent step on onnxruntime {e.version} fp32 on cpu, {e.threads} thread(s), export "
                f"checked over carried steps (max error {e.check_error:.1e} of scale)")

    def check(self, obs: Observation) -> str | None:
        """The reason obs would be rejected, or None."""
        return check(obs, self.cfg)

    def predict(self, obs: Observation, stream: str = "default") -> PolicyChunk:
        """One observation -> one chunk. Raises ObservationError if obs does not match the checkpoint."""
        return self.predict_batch([obs], streams=[stream])[0]

    def reset(self, stream: str | None = None) -> None:
        """A recurrent checkpoint's next step of `stream` (None: of every stream) starts from zeros."""
        if stream is None:
            self._hidden.clear()
        else:
            self._hidden.pop(stream, None)

    def predict_batch(
        self, observations: Sequence[Observation], *, checked: bool = False,
        streams: Sequence[str] | None = None,
    ) -> list[PolicyChunk]:
        """Several observations (e.g. of several rigs) in one forward. checked=True: the caller has just
        run check() on each (the server does, to reject rigs one by one) and the check is not repeated.
        streams: whose hidden state each observation steps (recurrent checkpoints; one observation per
        stream), default one "default" stream."""
        for obs in [] if checked else observations:
            reason = check(obs, self.cfg)
            if reason is not None:
                raise ObservationError(f"observation rejected: {reason}")
        state = np.stack([state_vector(o, self.cfg) for o in observations])
        images = np.stack([image_stack(o, self.cfg) for o in observations])
        t = time.perf_counter()
        if self.recurrent:
            keys = list(streams) if streams is not None else ["default"] * len(observations)
            actions = self._step(state, images, keys)
        else:
            actions = self.engine(state, images)  # [B, k, Da]
        dt_s = time.perf_counter() - t
        rows = vector_to_rows(actions, self.fields, len(self.cfg.joints))  # [B, k, 3, J_total]
        out = []
        for b, obs in enumerate(observations):
            out.append(
                PolicyChunk(
                    obs_t_ns=int(obs.t_ns),
                    t0_ns=int(obs.t_ns) + self.cfg.dt_ns,
                    dt_ns=self.cfg.dt_ns,
                    fields=self.fields,
                    joints=self.joints,
                    ref={a: np.ascontiguousarray(rows[b, :, :, s]) for a, s in self._slices.items()},
                    model=self.model_id,
                    infer_s=dt_s,
                )
            )
        return out


    def _prepare_step(self, mode: str) -> Any:
        """The exported recurrent step (CPU, mode auto or onnxruntime), or None: eager."""
        if self.engine.device.type != "cpu" or mode not in ("auto", "onnxruntime"):
            return None
        from policy_server import engines

        try:
            step = engines.prepare_step(self.policy)
        except Exception as exc:  # noqa: BLE001 - an engine that cannot serve falls back, never fails
            log.log(logging.INFO if isinstance(exc, ImportError) else logging.WARNING,
                    "recurrent step on onnxruntime unavailable (%s: %s); stepping eagerly",
                    type(exc).__name__, exc)
            return None
        log.info("recurrent step on onnxruntime %s, %d thread(s), export checked over carried steps (max "
                 "error %.1e of scale)", step.version, step.threads, step.check_error)
        return step

    def _step(self, state: np.ndarray, images: np.ndarray, streams: list[str]) -> np.ndarray:
        """One recurrent step of each stream -> chunks [B, k, Da] (the step's prediction, held)."""
        import torch

        if len(set(streams)) != len(streams):
            raise ValueError(f"streams {streams}: one observation per stream and step")
        k_rows = self.cfg.chunk_size
        if self._step_engine is not None:
            eng = self._step_engine
            zero = eng.zero_state(1)
            hs = [self._hidden.get(k, zero) for k in streams]
            h0 = np.concatenate([h for h, _ in hs], axis=1)
            c0 = np.concatenate([c for _, c in hs], axis=1)
            s32, im8 = np.ascontiguousarray(state, np.float32), np.ascontiguousarray(images, np.uint8)
            a, h, c = eng(s32, im8, h0, c0)
            for i, k in enumerate(streams):
                self._hidden[k] = (h[:, i:i + 1].copy(), c[:, i:i + 1].copy())
            return np.broadcast_to(a[:, None, :], (a.shape[0], k_rows, a.shape[1])).copy()
        dev = self.engine.device
        with torch.inference_mode():
            s = torch.from_numpy(np.ascontiguousarray(state, dtype=np.float32)).to(dev)
            im = torch.from_numpy(np.ascontiguousarray(images, dtype=np.uint8)).to(dev)
            hidden = None
            if any(k in self._hidden for k in streams):
                zero = self.policy.zero_state(1, dev)
                hs = [self._hidden.get(k, zero) for k in streams]
                hidden = (torch.cat([h for h, _ in hs], dim=1), torch.cat([c for _, c in hs], dim=1))
            a, (h, c) = self.policy.predict_step(s, im, hidden)
            for i, k in enumerate(streams):
                self._hidden[k] = (h[:, i:i + 1].clone(), c[:, i:i + 1].clone())
            return a[:, None, :].expand(-1, k_rows, -1).float().cpu().numpy()


__all__ = ["ArmObservation", "Observation", "ObservationError", "PolicyChunk", "PolicyRunner"]
