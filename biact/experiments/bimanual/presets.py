"""The bimanual experiment's presets, fixed before any result is seen.

The paper collected 5 demonstrations per task, trained one Bi-ACT per task on them with DABI (1 kHz to 100 Hz
at 10 phases: 50 training sequences), and reported 5 trials per task. Here every (task, variant, training
seed) is tested on `trials` fresh seeds, the same seeds for both variants (a paired comparison).

- `biact`: both followers' (pos, vel, tau) and the four cameras in, both leaders' (pos, vel, tau) out,
  executed by the bilateral follower law (42/42 as the paper's Tab. "Key Differences").
- `act-unilateral`: ALOHA/ACT's I/O, both arms' joint positions in and out (14/14), executed by position
  control. It is trained on the same bilateral demonstrations: the scripted operator closes its hands until
  it feels the grip, which a unilateral (force-free) leader cannot feel, so a unilateral recording would
  differ in the demonstrations as well as in the model; this compares the models and their control on the
  same data.

Execution: ACT's temporal ensembling at a chunk per 0.1 s (policy_server.variants.ACT_EXECUTION) for both; no
selection stage (the unimanual one chose between two ensembling weights on validation seeds; with 5
demonstrations per task there is no budget for validation seeds on this machine, so the prior default runs).

- `fast`: this 2-core CPU machine: the tiny model at 64x112 from cameras rendered at 128x224 (an exact 2x),
  25 Hz cameras (four of them), 1000 steps per run, 2 training seeds. Why 1000 where the unimanual fast
  preset has 2000: four cameras cost the backbone twice what two do, and a unimanual seed's two runs already
  took about an hour side by side here; with five demonstrations (four trained on) 1000 steps of 8 samples
  still go over every DABI sequence many times.
- `paper`: a GPU machine: ACT's defaults at the paper's 360x640, 50 Hz cameras, 3 training seeds.
- `smoke`: the CI check that the whole pipeline runs (one demonstration, a few steps, two trials of 2 s);
  its numbers mean nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from policy_server.variants import ACT_EXECUTION, Execution

VARIANTS = ("act-unilateral", "biact")  # the comparison first, the paper's row last
TASKS = ("put_cup_ball", "egg_handling", "open_cap")  # the paper's order
# sim seconds after the switch to autonomous before a trial is cut off: longer than the scripted operator's
# plan for the task (sim.operators.bimanual.BimanualOperator.duration), for a slower policy
MAX_S = {"put_cup_ball": 15.0, "egg_handling": 12.0, "open_cap": 30.0}


@dataclass(frozen=True)
class BimanualPreset:
    name: str
    model_preset: str  # policy_server.configuration_biact preset
    image_size: tuple[int, int]  # (H, W) the networks see
    camera_size: tuple[int, int]  # (H, W) the cameras record and the evaluation renders
    camera_fps: int
    steps: dict[str, int]  # optimizer steps per variant
    demos_per_task: int = 5
    train_seeds: int = 2
    overrides: dict[str, dict[str, object]] = field(default_factory=dict)  # BiActConfig fields per variant
    # test: fresh seeds from 2000; training seed k uses 2000 + k*trials ..., so no start state repeats
    test_seed0: int = 2000
    trials: int = 10
    max_s: dict[str, float] = field(default_factory=lambda: dict(MAX_S))
    demo_max_s: float = 45.0  # sim seconds a scripted demonstration may take
    device: str = "cpu"
    workers: int = 2  # processes for the trials
    train_workers: int = 2  # training runs side by side
    execution: Execution = ACT_EXECUTION

    def max_s_for(self, task: str) -> float:
        return float(self.max_s[task])


PRESETS: dict[str, BimanualPreset] = {
    p.name: p
    for p in (
        BimanualPreset("fast", "tiny", (64, 112), (128, 224), 25,
                       steps={"biact": 1000, "act-unilateral": 1000}),
        BimanualPreset("paper", "paper", (360, 640), (360, 640), 50,
                       steps={"biact": 40000, "act-unilateral": 40000}, train_seeds=3,
                       device="auto", workers=4, train_workers=1),
        BimanualPreset("smoke", "tiny", (32, 56), (64, 112), 25,
                       steps={"biact": 4, "act-unilateral": 4},
                       overrides={"biact": {"chunk_size": 20}, "act-unilateral": {"chunk_size": 20}},
                       demos_per_task=1, train_seeds=1, trials=2,
                       max_s={"put_cup_ball": 2.0, "egg_handling": 2.0, "open_cap": 2.0},
                       workers=1, train_workers=1),
    )
}
