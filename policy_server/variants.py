"""The variant registry: Bi-ACT and the paper's baselines, chosen by name (DESIGN.md 8, "Variants").

Every variant trains through the same loop and serves through the same server; they differ in which rows of
the follower state go in, which rows of the leader state come out, which network maps one to the other, and
how the arm driver is recommended to execute what comes out. The network class is named by dotted path and
imported only when built, so reading a checkpoint's config or the CLI help never imports torch.

- `biact`: follower (pos, vel, tau) + images -> leader (pos, vel, tau) x k; executed by the bilateral
  follower law.
- `biact-noforce`: follower pos + images -> leader pos x k; executed with position control (chunk fields
  ["pos"]).
- `act-unilateral`: ALOHA-style: follower joint positions + images -> leader joint positions x k, executed
  with position control. The network is the same as biact-noforce; what differs is the data (collected in
  unilateral mode, where the leader gets no force feedback) and the mode the arm driver runs it in, recorded
  here so the evaluation can set it.
- `lstm`: bilateral IL with an LSTM (Sakaino et al.): recurrent and closed loop. Every 10 ms control step it
  takes the newest follower (pos, vel, tau) and image features, carries its hidden state, and predicts the
  leader state of the next step; the policy server keeps that state per rig. Its chunk is that one row plus a
  short cushion that holds it (policy_server.modeling_lstm), re-planned every row.

The open-loop LSTM that was here before (hidden state rebuilt from each observation, then 100 steps rolled out
on its own predictions) is gone: it was neither the paper's baseline nor a design anyone asked for, and an
open-loop rollout from one observation is what action chunking with a transformer already does better.

`Execution` is how a variant's chunks are meant to be run: the chunk schedule (common.chunk_schedule) and the
executor's blend and ensembling. `biact train` writes it into the checkpoint; `biact eval` and `biact serve`
use it unless a deployment's [rigs.<rig>.chunks] table says otherwise (and refuse a table that would step a
recurrent model at another rate than it was trained at).
"""

from __future__ import annotations

import importlib
from dataclasses import asdict, dataclass, field
from typing import Any

from common.timing import ROW_S

ALL_FIELDS = ("pos", "vel", "tau")


@dataclass(frozen=True)
class Execution:
    """Recommended chunk execution (the fields of a [rigs.<rig>.chunks] table)."""

    replan_s: float = 0.1  # a new chunk at least this often (rig time)
    threshold: float = 0.5  # ...or when fewer than threshold * k rows are left
    blend_s: float = 0.05  # takeover blend of a newer chunk (executor)
    ensemble_m: float = -1.0  # ACT temporal ensembling weight per chunk; < 0: off
    # 1: full chunks run with their angle rows' derivative as the velocity reference (ChunkConfig
    # path_velocity); 0: with their own velocity rows, as the paper's follower law takes them
    path_velocity: float = 0.0
    # 1: full chunks drive only the gripper with the 4ch law and the arm joints with the position law on
    # their angles (ChunkConfig force_joints = GRIPPER_FORCE_JOINTS); 0: every joint with the 4ch law
    gripper_force_only: float = 0.0

    def to_dict(self) -> dict[str, float]:
        # the options only when on: an execution written before they existed keeps its dict (and the ids
        # and ledger keys made from it)
        return {k: float(v) for k, v in asdict(self).items() if k not in _OPTIONS or v}

    @property
    def force_joints(self) -> tuple[str, ...]:
        """ChunkConfig.force_joints for this execution (empty: every joint)."""
        return GRIPPER_FORCE_JOINTS if self.gripper_force_only else ()

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Execution:
        known = set(cls.__dataclass_fields__)
        return cls(**{k: float(v) for k, v in d.items() if k in known})


_OPTIONS = ("path_velocity", "gripper_force_only")  # off unless asked; left out of to_dict when off
GRIPPER_FORCE_JOINTS = ("gripper",)  # the gripper joint's name in every robot config (common/robots)

# ACT's temporal ensembling at one chunk per 0.1 s (m = 0.1 per chunk is ACT's 0.01 per step), as `biact demo`
# deploys it: without it a tiny k = 100 Bi-ACT executes only the first, most lagging rows of every plan.
ACT_EXECUTION = Execution(replan_s=0.1, threshold=0.5, blend_s=0.05, ensemble_m=0.1)
# One row per policy step (ROW_S), held until the next (a zero-order hold, as bilateral IL controllers run
# it): no blend (it would smear each step over several) and no ensembling (there is one plan at a time).
RECURRENT_EXECUTION = Execution(replan_s=ROW_S, threshold=0.5, blend_s=0.0, ensemble_m=-1.0)


@dataclass(frozen=True)
class Variant:
    name: str
    in_fields: tuple[str, ...]  # follower rows the network reads
    out_fields: tuple[str, ...]  # leader rows the network predicts (= ActionChunk.fields)
    model_class: str  # "module:Class", imported lazily
    exec_mode: str  # the arm-driver mode that executes its chunks
    uses_images: bool = True
    recurrent: bool = False  # carries a hidden state from step to step (served per rig, reset per episode)
    execution: Execution = field(default_factory=lambda: ACT_EXECUTION)
    doc: str = ""

    def load_class(self) -> type:
        module, cls = self.model_class.split(":")
        return getattr(importlib.import_module(module), cls)


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant(
            "biact",
            ALL_FIELDS,
            ALL_FIELDS,
            "policy_server.modeling_biact:BiActPolicy",
            "autonomous",
            doc="Bi-ACT: position and force in and out, bilateral execution",
        ),
        Variant(
            "biact-noforce",
            ("pos",),
            ("pos",),
            "policy_server.modeling_biact:BiActPolicy",
            "autonomous",
            doc="Bi-ACT without force: angles only, position control",
        ),
        Variant(
            "act-unilateral",
            ("pos",),
            ("pos",),
            "policy_server.modeling_biact:BiActPolicy",
            "unilateral",
            doc="ALOHA-style ACT on joint positions, unilateral position control",
        ),
        Variant(
            "lstm",
            ALL_FIELDS,
            ALL_FIELDS,
            "policy_server.modeling_lstm:LstmPolicy",
            "autonomous",
            recurrent=True,
            execution=RECURRENT_EXECUTION,
            doc="bilateral IL with a closed-loop LSTM (Sakaino et al.): next leader state every 10 ms step",
        ),
    )
}


def get_variant(name: str) -> Variant:
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"variant={name!r}: allowed {', '.join(VARIANTS)}") from None
