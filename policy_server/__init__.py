"""policy_server: Bi-ACT and its baselines, training, in-process running and the Zenoh inference server.

Entry points (importing this package imports nothing heavy; torch loads with the modules below):
- train:   `policy_server.train.train(TrainConfig(data=episodes_or_dir, out=..., variant=..., preset=...))`
           -> checkpoint folder; CLI `biact train`
- run:     `policy_server.runner.PolicyRunner(ckpt).predict(Observation(...)) -> PolicyChunk` (no Zenoh)
- serve:   `policy_server.server.serve(ServeConfig(...), stop_event)`; CLI `biact serve`
- pieces:  configuration_biact (config + presets), variants (registry), modeling_biact / modeling_lstm
           (networks), normalize, samples (Episode100 -> samples), checkpoint (safetensors, hashes),
           inference (eager / bf16 / CUDA graph), observation (contract + checks), serving (server logic),
           synthetic (plausible fake episodes for tests and benchmarks), dataset (MCAP -> Episode100).
"""

import os

# OpenMP threads that spin while waiting make torch many times slower when the CPU is shared
# (docs/choices.md), and they steal the core the 1 kHz arm loop needs. Set before torch is first imported
# (setdefault: the user's setting wins).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
