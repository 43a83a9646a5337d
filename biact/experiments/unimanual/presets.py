"""The experiment's presets: what is recorded, trained and evaluated, fixed before any result is seen.

Everything here is decided a priori (the paper's protocol, ACT's defaults, this machine's budget) or is a
candidate list that the selection stage chooses from on VALIDATION seeds only (protocol.py). Nothing is
tuned on the test seeds, the untrained objects, or the table.

- `fast`: this 2-core CPU machine, in under an hour and a half (resumable): the tiny model preset at
  64x112 with cameras rendered at 128x224 (an exact 2x, which the JPEG decoder's DCT scaling does for free),
  50 Hz cameras, 4000 steps for each ACT variant and 600 windows (8 streams x 50 steps) for the LSTM (a window
  puts ~400 distinct frames through the backbone, an ACT step 32: the LSTM's run is still the longer one).
  4000, not the 2000 it had: at 2000 both ACT variants' validation loss (held-out demonstration files) was
  still falling when the cosine schedule ended (docs/choices.md). A fresh, uninterrupted run took 77 min on
  the 2-vCPU AMD EPYC VM (README); it may also be run in parts (--train-seeds).
- `paper`: a GPU machine: the paper preset (ACT's defaults: d_model 512, ResNet18, k = 100) at the paper's
  360x640 (50 Hz cameras: the decoded frames of 50 demonstrations at full size fill ~27 GB), ACT's learning
  rate and a longer schedule, one training run at a time.
- `smoke`: the CI check that the whole pipeline runs (one demonstration per object, a few steps, one object,
  two trials); its numbers mean nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from policy_server.variants import ACT_EXECUTION, RECURRENT_EXECUTION, Execution

VARIANTS = ("lstm", "biact-noforce", "biact")  # the paper's three rows, in its order
# The object's start spread per axis for demonstrations, validation and test alike (the yaw is always the
# full circle): wider than the demo's +-15 mm (sim.tasks.pick_place.START_JITTER), as the protocol asks, and
# within the pick marker. `biact experiment window` uses it too, so its map is read on the same starts.
PROTOCOL_START_JITTER = 0.025
DEMO_OBJECTS = ("foam_ball", "softball")  # the paper's training objects


def _ensembling(*ms: float, path_velocity: bool = False, gripper_force_only: bool = False
                ) -> tuple[Execution, ...]:
    return tuple(Execution(ACT_EXECUTION.replan_s, ACT_EXECUTION.threshold, ACT_EXECUTION.blend_s, m,
                           path_velocity=float(path_velocity), gripper_force_only=float(gripper_force_only))
                 for m in ms)


# Bi-ACT's candidates add its chunks run with the angle rows' derivative as the velocity reference: its
# predicted velocity rows are a fraction of its own path's speed, and K_d(v_ref - v) brakes the follower
# off its angles (docs/force_diagnosis.md). Bi-ACT without force always runs that way (its chunks carry no
# velocity rows), so this puts both on the same footing; validation decides, the paper's law wins a tie.
# The paper preset also asks for Bi-ACT's chunks with the 4ch law on the gripper only and the arm joints on
# the position law, as biact-noforce's run (with the path velocity, as the position law takes it): the
# diagnosis at 2000 steps found the 4ch follower law on the arm joints, half as stiff as the position law
# and answering every error of the predicted arm torques, keeping the follower's arm off the predicted path.
_GRIPPER_FORCE = dict(path_velocity=True, gripper_force_only=True)


@dataclass(frozen=True)
class Preset:
    name: str
    model_preset: str  # policy_server.configuration_biact preset
    image_size: tuple[int, int]  # (H, W) the networks see
    camera_size: tuple[int, int]  # (H, W) the cameras record and the evaluation renders
    camera_fps: int
    steps: dict[str, int]  # optimizer steps per variant (for the lstm: truncated-BPTT windows)
    demos_per_object: int = 25
    train_seeds: int = 3
    overrides: dict[str, dict[str, object]] = field(default_factory=dict)  # BiActConfig fields per variant
    # validation: trained objects only, seeds from 500, the first training seed's checkpoints
    val_seed0: int = 500
    val_trials: int = 10
    # candidate executions per variant; the first is the prior default and wins ties
    candidates: dict[str, tuple[Execution, ...]] = field(default_factory=dict)
    # test: fresh seeds from 2000; training seed k uses 2000 + k*trials ... so no start state repeats
    test_seed0: int = 2000
    trials: int = 10
    objects: tuple[str, ...] | None = None  # None: the nine paper objects (+ --objects-file ones)
    max_s: float = 12.0  # sim seconds after the switch to autonomous before an episode is cut off
    start_jitter_m: float = PROTOCOL_START_JITTER
    demo_max_s: float = 30.0
    device: str = "cpu"
    workers: int = 2  # processes for the trials
    train_workers: int = 2  # training runs side by side (each holds the decoded demonstrations in memory)

    def candidates_for(self, variant: str) -> tuple[Execution, ...]:
        default = RECURRENT_EXECUTION if variant == "lstm" else ACT_EXECUTION
        return self.candidates.get(variant, (default,))


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "fast", "tiny", (64, 112), (128, 224), 50,
            steps={"biact": 4000, "biact-noforce": 4000, "lstm": 600},
            overrides={"lstm": {"batch_size": 8, "seq_len": 50}},
            # _GRIPPER_FORCE lost validation on this preset's checkpoints (docs/choices.md): not asked again
            candidates={"biact": _ensembling(0.1, 0.02) + _ensembling(0.1, path_velocity=True),
                        "biact-noforce": _ensembling(0.1, 0.02)},
        ),
        Preset(
            "paper", "paper", (360, 640), (360, 640), 50,
            steps={"biact": 40000, "biact-noforce": 40000, "lstm": 10000},
            # the LSTM sees every 100 Hz frame of its windows: 8 streams x 50 steps x 2 cameras per step
            overrides={"lstm": {"batch_size": 8, "seq_len": 50, "lr": 1e-4, "lr_backbone": 1e-5}},
            val_trials=20,
            candidates={"biact": _ensembling(0.1, 0.02, 0.3) + _ensembling(0.1, path_velocity=True)
                        + _ensembling(0.1, 0.02, 0.3, **_GRIPPER_FORCE),
                        "biact-noforce": _ensembling(0.1, 0.02, 0.3)},
            device="auto", workers=4, train_workers=1, max_s=15.0,
        ),
        Preset(
            "smoke", "tiny", (32, 56), (64, 112), 25,
            steps={"biact": 4, "biact-noforce": 4, "lstm": 4},
            overrides={"biact": {"chunk_size": 20}, "biact-noforce": {"chunk_size": 20},
                       "lstm": {"batch_size": 2, "seq_len": 16}},
            demos_per_object=1, train_seeds=1, val_trials=1, trials=2, objects=("glue_jar",), max_s=2.0,
            workers=1, train_workers=1,
        ),
    )
}
