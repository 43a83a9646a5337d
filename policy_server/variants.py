"""The variant registry: Bi-ACT and the paper's baselines, chosen by name (DESIGN.md 8, "Variants").

Every variant trains through the same loop and serves through the same server; they differ in which rows of
the follower state go in, which rows of the leader state come out, and which network maps one to the other.
The network class is named by dotted path and imported only when built, so reading a checkpoint's config or
the CLI help never imports torch.

- `biact`: follower (pos, vel, tau) + images -> leader (pos, vel, tau) x k; executed by the bilateral
  follower law.
- `biact-noforce`: follower pos + images -> leader pos x k; executed with position control (chunk fields
  ["pos"]).
- `act-unilateral`: ALOHA-style: follower joint positions + images -> leader joint positions x k, executed
  with position control. The network is the same as biact-noforce; what differs is the data (collected in
  unilateral mode, where the leader gets no force feedback) and the mode the arm driver runs it in, recorded
  here so the evaluation can set it.
- `lstm`: bilateral IL with an LSTM (Sakaino et al.): follower (pos, vel, tau) + pooled image features -> the
  next leader state, one step at a time. It is served as a k-step autoregressive rollout (each predicted
  leader state is fed back as the next input), so the arm driver sees the same chunk interface as for the
  other variants.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

ALL_FIELDS = ("pos", "vel", "tau")


@dataclass(frozen=True)
class Variant:
    name: str
    in_fields: tuple[str, ...]  # follower rows the network reads
    out_fields: tuple[str, ...]  # leader rows the network predicts (= ActionChunk.fields)
    model_class: str  # "module:Class", imported lazily
    exec_mode: str  # the arm-driver mode that executes its chunks
    uses_images: bool = True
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
            doc="bilateral IL with an LSTM, next leader state, rolled out k steps",
        ),
    )
}


def get_variant(name: str) -> Variant:
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"variant={name!r}: allowed {', '.join(VARIANTS)}") from None
