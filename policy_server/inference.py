"""Fast inference for a loaded policy: eager fp32 or bf16 autocast on CPU; bf16 autocast + CUDA graphs (or
torch.compile) on CUDA.

`InferenceEngine(policy, device, mode)` turns numpy inputs into numpy chunks:
    state float32 [B, Ds], images uint8 [B, N, H, W, 3]  ->  actions float32 [B, k, Da] (unnormalized)

Modes:
- `eager`   fp32, no tricks (the baseline the benchmark compares against);
- `onnxruntime`, `openvino`, `jit`: the policy exported to one fp32 graph (engines.py), checked against eager
            when prepared; CPU only;
- `bf16`    autocast to bfloat16 (CUDA, or a CPU with native bf16: AVX512-BF16/AMX, 2.7x faster here);
- `graph`   bf16 captured into one CUDA graph per batch size, so a forward is one graph replay instead of
            hundreds of kernel launches from Python; inputs are copied into static buffers (pinned on the
            host);
- `compile` torch.compile (default mode: max-autotune takes minutes to build) of predict_chunk under bf16;
- `auto`    graph on CUDA; on CPU the first of engines.CPU_ORDER (onnxruntime, openvino, jit) that is
            installed and passes its export check, else eager fp32. bf16 is never chosen on its own: on a CPU
            without native bf16 it is slower than fp32, and `describe()` says fp32 was kept.
Any failure while preparing a fast mode logs a warning and falls back to the next simpler one
(graph -> bf16 -> eager; onnxruntime -> openvino -> jit -> eager), so a server always comes up. `warmup()`
runs (and captures) before a server declares itself ready.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

log = logging.getLogger(__name__)

EXPORTED = ("onnxruntime", "openvino", "jit")
MODES = ("auto", "eager", "bf16", "graph", "compile", *EXPORTED)


def cpu_bf16_supported() -> bool:
    """Whether oneDNN runs bf16 natively here (AVX512-BF16 / AMX): then CPU bf16 autocast is ~2.7x faster
    than fp32 for the paper model (measured on this VM: 171 vs 462 ms, 1 thread)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except Exception:  # noqa: BLE001 - private API; absent means no
        return False


class InferenceEngine:
    def __init__(self, policy: torch.nn.Module, device: str = "cpu", mode: str = "auto") -> None:
        if mode not in MODES:
            raise ValueError(f"inference mode {mode!r}: allowed {', '.join(MODES)}")
        self.device = torch.device(device)
        self.policy = policy.to(self.device).eval()
        cuda = self.device.type == "cuda"
        self._exported = None
        self.fallbacks: list[str] = []  # engines tried and refused before the one that runs, with why
        if mode in EXPORTED and cuda:
            log.warning("inference mode %s is a CPU engine; using graph on %s", mode, self.device)
            mode = "graph"
        if mode == "auto":
            mode = "graph" if cuda else self._first_exported(EXPORTED)
        elif mode in EXPORTED:
            mode = self._first_exported((mode,))
        if mode in ("graph", "compile") and not cuda:
            fallback = "bf16" if cpu_bf16_supported() else "eager"
            log.warning("inference mode %s needs CUDA; using %s on %s", mode, fallback, self.device)
            mode = fallback
        if mode == "bf16" and not cuda and not cpu_bf16_supported():
            log.warning("this CPU has no fast bf16 (oneDNN); using eager fp32")
            mode = "eager"
        self.mode = mode
        self._graphs: dict[int, tuple[torch.cuda.CUDAGraph, torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self._pinned: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._fn = self.policy.predict_chunk
        if mode == "compile":
            try:
                self._fn = torch.compile(self.policy.predict_chunk, dynamic=False)
            except Exception as exc:  # noqa: BLE001 - fall back, never fail to serve
                log.warning("torch.compile unavailable (%s); using bf16 eager", exc)
                self.mode = "bf16"

    def _first_exported(self, names: tuple[str, ...]) -> str:
        from policy_server import engines

        order = [n for n in engines.CPU_ORDER if n in names]
        for name in order:
            try:
                self._exported = engines.prepare(name, self.policy)
                return name
            except Exception as exc:  # noqa: BLE001 - an engine that cannot serve falls back, never fails
                why = f"{type(exc).__name__}: {exc}"
                self.fallbacks.append(f"{name} ({why})")
                log.log(logging.INFO if isinstance(exc, ImportError) else logging.WARNING,
                        "inference engine %s unavailable (%s); trying the next", name, why)
        return "eager"

    def describe(self) -> str:
        """What runs, for logs and status: engine, precision, device, threads, export check, and why bf16
        or a faster engine is not used here."""
        if self._exported is not None:
            e = self._exported
            text = (f"{self.mode} {e.version} fp32 on {self.device}, {e.threads} thread(s), export checked "
                    f"(max error {e.check_error:.1e} of scale)")
        else:
            prec = "bf16 autocast" if self.mode in ("bf16", "graph", "compile") else "fp32"
            threads = f", {torch.get_num_threads()} thread(s)" if self.device.type == "cpu" else ""
            text = f"{self.mode} {prec} on {self.device}{threads}"
        if self.device.type == "cpu" and not cpu_bf16_supported():
            text += "; bf16 off (no native bf16 on this CPU)"
        if self.fallbacks:
            text += "; not used: " + ", ".join(self.fallbacks)
        return text

    def _autocast(self):
        # cache_enabled=False under graphs: autocast caches weight casts and frees them when the context
        # exits, so a CUDA graph captured with the cache would replay reads of freed memory
        return torch.autocast(
            self.device.type,
            dtype=torch.bfloat16,
            cache_enabled=self.mode != "graph",
            enabled=self.mode != "eager",
        )

    def _to_device(self, state: np.ndarray, images: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        if self.device.type != "cuda":
            return torch.from_numpy(state), torch.from_numpy(images)
        b = state.shape[0]
        if b not in self._pinned:
            self._pinned[b] = (
                torch.empty(state.shape, dtype=torch.float32).pin_memory(),
                torch.empty(images.shape, dtype=torch.uint8).pin_memory(),
            )
        ps, pi = self._pinned[b]
        ps.numpy()[...] = state
        pi.numpy()[...] = images
        return ps.to(self.device, non_blocking=True), pi.to(self.device, non_blocking=True)

    def _capture(self, state: torch.Tensor, images: torch.Tensor) -> None:
        b = state.shape[0]
        s_in, i_in = state.clone(), images.clone()
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side), torch.inference_mode(), self._autocast():
            for _ in range(3):  # warm the allocator and cuDNN/cuBLAS choices outside the graph
                self.policy.predict_chunk(s_in, i_in)
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph), torch.inference_mode(), self._autocast():
            out = self.policy.predict_chunk(s_in, i_in)
        self._graphs[b] = (graph, s_in, i_in, out)
        log.info("captured a CUDA graph for batch %d", b)

    @torch.inference_mode()
    def __call__(self, state: np.ndarray, images: np.ndarray) -> np.ndarray:
        state = np.ascontiguousarray(state, dtype=np.float32)
        images = np.ascontiguousarray(images, dtype=np.uint8)
        if self._exported is not None:
            return self._exported(state, images)
        s, i = self._to_device(state, images)
        if self.mode == "graph":
            b = state.shape[0]
            try:
                if b not in self._graphs:
                    self._capture(s, i)
                graph, s_in, i_in, out = self._graphs[b]
                s_in.copy_(s)
                i_in.copy_(i)
                graph.replay()
                return out.float().cpu().numpy()
            except Exception as exc:  # noqa: BLE001
                log.warning(
                    "CUDA graph capture/replay failed (%s: %s); falling back to bf16 eager",
                    type(exc).__name__,
                    exc,
                )
                self.mode = "bf16"
                self._graphs.clear()
        try:
            with self._autocast():
                out = self._fn(s, i)
        except Exception as exc:
            if self.mode != "compile":
                raise
            log.warning("compiled forward failed (%s); falling back to bf16 eager", exc)
            self.mode, self._fn = "bf16", self.policy.predict_chunk
            with self._autocast():
                out = self._fn(s, i)
        return out.float().cpu().numpy()

    def warmup(
        self,
        state_dim: int,
        image_shape: tuple[int, int, int, int],
        batch_sizes: tuple[int, ...] = (1,),
        iters: int = 2,
    ) -> float:
        """Run (and for `graph`, capture) each batch size; returns the last batch-1 latency in ms."""
        last = float("nan")
        for b in batch_sizes:
            s = np.zeros((b, state_dim), dtype=np.float32)
            im = np.zeros((b, *image_shape), dtype=np.uint8)  # image_shape = (N, H, W, 3), N may be 0
            for _ in range(iters):
                t = time.perf_counter()
                self(s, im)
                if b == 1:
                    last = (time.perf_counter() - t) * 1e3
        return last
