"""The exported CPU inference engines (policy_server/engines.py) against eager on a trained tiny checkpoint:
equal outputs within the export tolerance at several batch sizes, auto choosing the first installed engine,
and a fallback (named in describe()) when an engine is absent or its export does not match."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_server import engines
from policy_server.checkpoint import load_policy
from policy_server.inference import InferenceEngine, cpu_bf16_supported


def _inputs(policy, batch: int, seed: int = 3):  # noqa: ANN001, ANN202
    cfg = policy.cfg
    rng = np.random.default_rng(seed)
    h, w = cfg.image_size
    return (rng.normal(size=(batch, cfg.state_dim)).astype(np.float32),
            rng.integers(0, 256, size=(batch, len(cfg.cameras), h, w, 3), dtype=np.uint8))


@pytest.mark.parametrize("name", engines.CPU_ORDER)
@pytest.mark.parametrize("ckpt", ["tiny_ckpt", "tiny_residual_ckpt"])
def test_exported_engine_matches_eager(request, ckpt, name):
    """Also with chunk_residual: the follower's state added to every row is part of the exported graph."""
    if not engines.available(name):
        pytest.skip(f"{name} is not installed here")
    policy, _ = load_policy(request.getfixturevalue(ckpt))
    assert policy.cfg.chunk_residual == (ckpt == "tiny_residual_ckpt")
    eager = InferenceEngine(policy, "cpu", "eager")
    fast = InferenceEngine(policy, "cpu", name)
    assert fast.mode == name, fast.fallbacks
    text = fast.describe()
    assert name in text and "fp32" in text and "export checked" in text
    assert ("bf16 off" in text) == (not cpu_bf16_supported())
    for batch in (1, 3):  # exported at batch 1: the batch dimension stays free
        s, i = _inputs(policy, batch)
        want, got = eager(s, i), fast(s, i)
        assert got.shape == want.shape == (batch, policy.cfg.chunk_size, policy.cfg.action_dim)
        assert got.dtype == np.float32
        assert engines.max_relative_error(got, want) <= engines.EXPORT_TOLERANCE


def test_auto_takes_the_first_installed_engine_and_falls_back(tiny_ckpt, monkeypatch):
    policy, _ = load_policy(tiny_ckpt)
    installed = [n for n in engines.CPU_ORDER if engines.available(n)]
    assert InferenceEngine(policy, "cpu", "auto").mode == installed[0]  # jit is always there

    # the preferred runtime missing: the next one runs, and describe() says why the first did not
    first = engines.CPU_ORDER[0]
    real = engines.available
    monkeypatch.setattr(engines, "available", lambda n: n != first and real(n))
    e = InferenceEngine(policy, "cpu", "auto")
    assert e.mode != first and e.mode in engines.CPU_ORDER
    assert f"not used: {first} (ImportError" in e.describe()


def test_an_export_that_differs_from_eager_is_refused(tiny_ckpt, monkeypatch):
    policy, _ = load_policy(tiny_ckpt)
    real_copy = engines.exportable_copy

    class Shifted(torch.nn.Module):  # a broken export: every output off by 1% of the scale
        def __init__(self, m: torch.nn.Module) -> None:
            super().__init__()
            self.m = m

        def forward(self, state: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
            y = self.m(state, images)
            return y + 0.01 * y.abs().amax()

    monkeypatch.setattr(engines, "exportable_copy", lambda p: Shifted(real_copy(p)).eval())
    e = InferenceEngine(policy, "cpu", "auto")
    assert e.mode == "eager"
    assert e.describe().count("ExportMismatch") == sum(engines.available(n) for n in engines.CPU_ORDER)
    s, i = _inputs(policy, 1)
    with torch.inference_mode():
        want = policy.predict_chunk(torch.from_numpy(s), torch.from_numpy(i)).numpy()
    np.testing.assert_array_equal(e(s, i), want)  # eager is what then runs
