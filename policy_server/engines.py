"""Exported CPU inference engines for a loaded policy: ONNX Runtime, OpenVINO and frozen TorchScript.

Each engine runs the whole of `predict_chunk` (state normalization, uint8 -> ImageNet-normalized float,
backbone, transformer, unnormalization) as one graph, exported from a copy of the policy whose frozen batch
norms are folded into the convolutions (backbone.fold_frozen_bn). Same call as InferenceEngine:
    state float32 [B, Ds], images uint8 [B, N, H, W, 3]  ->  actions float32 [B, k, Da]
with the batch size free.

Why these and in this order (CPU_ORDER): measured side by side by `biact bench policy` (its README table). A
dense fp32 forward is bound by the CPU's FMA throughput, so what an engine can win is what eager loses around
the arithmetic: the batch-norm multiply-adds over full feature maps (folded away here), memory-format
reorders, per-op dispatch, and threads that spin while waiting (ONNX Runtime is told not to: on a shared CPU
spinning steals the core the 1 kHz arm loop needs).

`prepare(name, policy, ...)` builds one and checks it against eager on a probe input (ExportMismatch when the
outputs differ by more than EXPORT_TOLERANCE); the caller falls back to the next engine.

A recurrent policy (the `lstm` variant) steps once per control step and carries its hidden state, so its
chunk graph (one step from zeros) is not what serving runs. `prepare_step(policy)` exports its step instead,
    state [B, Ds], images uint8 [B, N, H, W, 3], h, c [layers, B, hidden]  ->  action [B, Da], h, c
to ONNX Runtime, checked against eager over several carried steps. Why: served at 100 Hz, the eager step (the
backbone on every frame) takes most of the 10 ms it has on a CPU; the exported graph a fraction of it
(`biact bench policy` prints both).
"""

from __future__ import annotations

import copy
import importlib.util
import logging
import os
import tempfile

import numpy as np
import torch

log = logging.getLogger(__name__)

# fastest first on a CPU (see the module docstring); eager is the baseline and the last resort
CPU_ORDER = ("onnxruntime", "openvino", "jit")
# Largest |exported - eager| allowed, relative to the largest |eager| output of the probe. Both are fp32; the
# exported graph sums convolutions and matmuls in other orders and folds the batch norm into the weights, so
# each output moves by a few float32 ulps of the values it was summed from (about 1e-6 relative after the ~20
# layers, as the bench prints). 1e-4 leaves that a wide margin and still catches any real export error (a
# wrong layout, a dropped normalization, a constant traced from the wrong input: all far above 1e-3).
EXPORT_TOLERANCE = 1e-4


class ExportMismatch(RuntimeError):
    """An exported engine's outputs differ from eager's beyond EXPORT_TOLERANCE."""


def available(name: str) -> bool:
    """Whether the engine's runtime is installed here (torch's TorchScript always is)."""
    module = {"onnxruntime": "onnxruntime", "openvino": "openvino"}.get(name)
    return module is None or importlib.util.find_spec(module) is not None


class _Chunk(torch.nn.Module):
    """predict_chunk as a module with two tensor inputs: what gets exported."""

    def __init__(self, policy: torch.nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, state: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        return self.policy.predict_chunk(state, images)


class _Step(torch.nn.Module):
    """A recurrent policy's predict_step with its hidden state as explicit inputs and outputs."""

    def __init__(self, policy: torch.nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, state: torch.Tensor, images: torch.Tensor, h: torch.Tensor,
                c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        action, (h, c) = self.policy.predict_step(state, images, (h, c))
        return action, h, c


def _frozen_copy(policy: torch.nn.Module) -> torch.nn.Module:
    """A frozen eval copy of policy with its backbone's batch norms folded into the convolutions."""
    from policy_server.backbone import fold_frozen_bn

    p = copy.deepcopy(policy).cpu().eval()
    if getattr(p, "backbone", None) is not None:
        fold_frozen_bn(p.backbone)
    for prm in p.parameters():
        prm.requires_grad_(False)
    return p


def exportable_copy(policy: torch.nn.Module) -> torch.nn.Module:
    """predict_chunk of a frozen, batch-norm-folded copy of policy, as a module to export."""
    return _Chunk(_frozen_copy(policy)).eval()


def _probe(policy: torch.nn.Module, batch: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic probe input of the policy's sizes: random state, random pixels."""
    cfg = policy.cfg
    rng = np.random.default_rng(0)
    state = rng.normal(size=(batch, cfg.state_dim)).astype(np.float32)
    h, w = cfg.image_size
    images = rng.integers(0, 256, size=(batch, len(cfg.cameras), h, w, 3), dtype=np.uint8)
    return state, images


def _export_onnx(module: torch.nn.Module, state: np.ndarray, images: np.ndarray, path: str) -> None:
    _export_graph(module, {"state": state, "images": images}, {"actions": 0}, path, batch_axis={})


def _export_graph(module: torch.nn.Module, inputs: dict[str, np.ndarray], outputs: dict[str, int], path: str,
                  batch_axis: dict[str, int]) -> None:
    """Export module(*inputs) to ONNX with a free batch size: outputs and batch_axis name the axis of each
    output and input that is the batch (inputs not named: axis 0)."""
    import warnings

    with warnings.catch_warnings(), torch.no_grad():
        # the TorchScript-based exporter: it traces the plain fp32 graph without the dynamo exporter's extra
        # packages (onnxscript); its deprecation notice says nothing about this use
        warnings.simplefilter("ignore")
        axes = ({n: {batch_axis.get(n, 0): "batch"} for n in inputs}
                | {n: {a: "batch"} for n, a in outputs.items()})
        torch.onnx.export(module, tuple(torch.from_numpy(v) for v in inputs.values()), path,
                          input_names=list(inputs), output_names=list(outputs), opset_version=17,
                          dynamic_axes=axes, dynamo=False)


def _ort_session(path: str, threads: int):  # noqa: ANN202
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


class OnnxRuntimeEngine:
    name = "onnxruntime"

    def __init__(self, module: torch.nn.Module, threads: int, probe: tuple[np.ndarray, np.ndarray]) -> None:
        import onnxruntime as ort

        with tempfile.TemporaryDirectory(prefix="biact-onnx-") as d:
            path = os.path.join(d, "policy.onnx")
            _export_onnx(module, *probe, path)
            self.session = _ort_session(path, threads)
        self.version = ort.__version__

    def __call__(self, state: np.ndarray, images: np.ndarray) -> np.ndarray:
        return self.session.run(None, {"state": state, "images": images})[0]


class OnnxRuntimeStepEngine:
    """A recurrent policy's step on ONNX Runtime (module docstring): (state, images, h, c) -> (action, h, c),
    numpy in and out; h and c are [layers, B, hidden] float32."""

    name = "onnxruntime"

    def __init__(self, policy: torch.nn.Module, threads: int) -> None:
        import onnxruntime as ort

        module = _Step(_frozen_copy(policy)).eval()
        with tempfile.TemporaryDirectory(prefix="biact-onnx-") as d:
            path = os.path.join(d, "step.onnx")
            _export_graph(module, _step_probe(policy, 1, 0), {"action": 0, "h_out": 1, "c_out": 1}, path,
                          batch_axis={"h": 1, "c": 1})
            self.session = _ort_session(path, threads)
        self.version = ort.__version__
        self.threads = threads
        self.shape = (int(policy.cfg.lstm_layers), int(policy.cfg.lstm_hidden))

    def __call__(self, state: np.ndarray, images: np.ndarray, h: np.ndarray,
                 c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        action, h, c = self.session.run(None, {"state": state, "images": images, "h": h, "c": c})
        return action, h, c

    def zero_state(self, batch: int) -> tuple[np.ndarray, np.ndarray]:
        """An episode's first hidden state (h, c) for `batch` streams."""
        shape = (self.shape[0], batch, self.shape[1])
        return np.zeros(shape, np.float32), np.zeros(shape, np.float32)


def _step_probe(policy: torch.nn.Module, batch: int, seed: int) -> dict[str, np.ndarray]:
    """A deterministic probe of a recurrent step: random state and pixels, a random hidden state."""
    state, images = _probe(policy, batch)
    if seed:
        rng = np.random.default_rng(seed)
        state = rng.normal(size=state.shape).astype(np.float32)
        images = rng.integers(0, 256, size=images.shape, dtype=np.uint8)
    rng = np.random.default_rng(seed + 100)
    shape = (policy.cfg.lstm_layers, batch, policy.cfg.lstm_hidden)
    return {"state": state, "images": images, "h": rng.normal(0, 0.5, shape).astype(np.float32),
            "c": rng.normal(0, 0.5, shape).astype(np.float32)}


def prepare_step(policy: torch.nn.Module, threads: int | None = None) -> OnnxRuntimeStepEngine:
    """Export a recurrent policy's step to ONNX Runtime and check it against eager: 4 steps with the state
    carried, at batch 1 and 2 (each step's action and hidden state within EXPORT_TOLERANCE of their scale).
    Raises ImportError when onnxruntime is absent, ExportMismatch when the outputs differ, or whatever the
    export raised. The result has .check_error (the worst relative error)."""
    if not available("onnxruntime"):
        raise ImportError("onnxruntime is not installed")
    engine = OnnxRuntimeStepEngine(policy, threads or torch.get_num_threads())
    ref = policy.eval()
    worst = 0.0
    for b in (1, 2):
        first = _step_probe(policy, b, 0)
        h_t, c_t = torch.from_numpy(first["h"]), torch.from_numpy(first["c"])
        h_n, c_n = first["h"], first["c"]
        for k in range(4):
            p = _step_probe(policy, b, k + 1)
            with torch.inference_mode():
                want, (h_t, c_t) = ref.predict_step(torch.from_numpy(p["state"]),
                                                    torch.from_numpy(p["images"]), (h_t, c_t))
            got, h_n, c_n = engine(p["state"], p["images"], h_n, c_n)
            for g, w in ((got, want), (h_n, h_t), (c_n, c_t)):
                w = w.float().numpy()
                if g.shape != w.shape:
                    raise ExportMismatch(f"onnxruntime step: output shape {g.shape} at batch {b}, eager "
                                         f"gives {w.shape}")
                worst = max(worst, max_relative_error(g, w))
    if not worst <= EXPORT_TOLERANCE:
        raise ExportMismatch(f"onnxruntime step: outputs differ from eager by {worst:.2e} of their scale "
                             f"(allowed {EXPORT_TOLERANCE:g})")
    engine.check_error = worst
    return engine


class OpenVinoEngine:
    name = "openvino"

    def __init__(self, module: torch.nn.Module, threads: int, probe: tuple[np.ndarray, np.ndarray]) -> None:
        import openvino as ov

        core = ov.Core()
        with tempfile.TemporaryDirectory(prefix="biact-onnx-") as d:
            path = os.path.join(d, "policy.onnx")
            _export_onnx(module, *probe, path)
            model = core.read_model(path)
            # f32 explicitly: on CPUs with bf16/fp16 units OpenVINO would otherwise lower the precision
            self.compiled = core.compile_model(model, "CPU", {"PERFORMANCE_HINT": "LATENCY",
                                                              "INFERENCE_NUM_THREADS": threads,
                                                              "INFERENCE_PRECISION_HINT": "f32"})
        self.request = self.compiled.create_infer_request()
        self._out = self.compiled.output(0)
        self.version = ov.get_version()

    def __call__(self, state: np.ndarray, images: np.ndarray) -> np.ndarray:
        return np.array(self.request.infer({"state": state, "images": images})[self._out], copy=True)


class JitEngine:
    """torch.jit.trace + freeze + optimize_for_inference: constants folded, conv + add + relu fused by oneDNN;
    no package beyond torch."""

    name = "jit"

    def __init__(self, module: torch.nn.Module, threads: int, probe: tuple[np.ndarray, np.ndarray]) -> None:  # noqa: ARG002
        import warnings

        with warnings.catch_warnings(), torch.inference_mode():
            warnings.simplefilter("ignore")
            s, i = (torch.from_numpy(a) for a in probe)
            traced = torch.jit.trace(module, (s, i), check_trace=False)
            self.fn = torch.jit.optimize_for_inference(torch.jit.freeze(traced))
            for _ in range(2):  # the profiling executor specializes on the first calls
                self.fn(s, i)
        self.version = torch.__version__

    def __call__(self, state: np.ndarray, images: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.fn(torch.from_numpy(state), torch.from_numpy(images)).numpy()


ENGINES = {"onnxruntime": OnnxRuntimeEngine, "openvino": OpenVinoEngine, "jit": JitEngine}


def max_relative_error(got: np.ndarray, want: np.ndarray) -> float:
    """max |got - want| over max |want| (the scale EXPORT_TOLERANCE is relative to)."""
    return float(np.max(np.abs(got - want)) / max(float(np.max(np.abs(want))), 1e-6))


def prepare(name: str, policy: torch.nn.Module, threads: int | None = None):  # noqa: ANN201
    """Export `policy` to engine `name`, check it against eager on probe inputs of batch 1 and 2, and return
    it (with .check_error, the worse relative error). Raises ImportError when the runtime is absent,
    ExportMismatch when the outputs differ, or whatever the export raised."""
    if name not in ENGINES:
        raise ValueError(f"engine {name!r}: allowed {', '.join(ENGINES)}")
    if not available(name):
        raise ImportError(f"{name} is not installed")
    threads = threads or torch.get_num_threads()
    module = exportable_copy(policy)
    probe = _probe(policy)
    engine = ENGINES[name](module, threads, probe)
    worst = 0.0
    ref_policy = policy.eval()
    for b in (1, 2):
        s, i = _probe(policy, b)
        with torch.inference_mode():
            want = ref_policy.predict_chunk(torch.from_numpy(s), torch.from_numpy(i)).float().numpy()
        got = np.asarray(engine(s, i))
        if got.shape != want.shape:
            raise ExportMismatch(f"{name}: output shape {got.shape} at batch {b}, eager gives {want.shape}")
        worst = max(worst, max_relative_error(got, want))
    if not worst <= EXPORT_TOLERANCE:
        raise ExportMismatch(f"{name}: outputs differ from eager by {worst:.2e} of their scale "
                             f"(allowed {EXPORT_TOLERANCE:g})")
    engine.check_error = worst
    engine.threads = threads
    return engine
