"""Configuration of Bi-ACT and its baselines: one dataclass, presets as named constructors, checked at
creation.

The architecture fields are the ACT defaults (DESIGN.md 8; ACT's and LeRobot's published defaults). The
robot fields (arms, joints, cameras, image size) are not chosen by hand: `with_robot()` fills them from the
data, so a model's input and output sizes always come from the robot it was trained on (15 for
OpenMANIPULATOR-X = 3 x 5 joints, 42 for bimanual ALPHA-alpha = 3 x 14).

State layout (both the follower input and the leader output): field-major, `[field0(J_total), field1(J_total),
...]` with the fields of the variant (`pos, vel, tau` or just `pos`) and joints in the order of `joints`,
which is the Episode100 order `"<arm>/<joint>"`, arms concatenated.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from common.timing import ROW_NS
from policy_server.variants import VARIANTS, get_variant

PRESETS = ("paper", "tiny")
# Rows of a recurrent model's chunk: its one-step prediction held for this many rows, so a late answer in a
# live deployment leaves the arm on the last command instead of a cut-off; re-planned every row when steady.
RECURRENT_CUSHION_ROWS = 5
LR_SCHEDULES = ("constant", "cosine")
# settings of the chunk variants only: (field, the value a recurrent model must keep, why)
CHUNK_ONLY = (
    ("image_shift_px", 0, "one shift would have to hold over a whole training window"),
    ("loss_weight_pos", 1.0, "it weighs its rows equally"),
    ("chunk_residual", False, "it has its own residual, lstm_residual"),
)
BACKBONES = ("resnet18",)
BACKBONE_STRIDES = (16, 32)


@dataclass
class BiActConfig:
    """Everything needed to build the network and check its observations. JSON-serializable (asdict)."""

    # --- variant and robot (filled from the data by with_robot) ---
    variant: str = "biact"  # one of policy_server.variants.VARIANTS
    preset: str = "paper"  # the named constructor this came from (informational)
    arms: list[str] = field(
        default_factory=list
    )  # arm names in model order, e.g. ["main"] or ["left", "right"]
    joints: list[str] = field(default_factory=list)  # "<arm>/<joint>", arms concatenated in `arms` order
    cameras: list[str] = field(default_factory=list)  # camera names in model order (may be empty for lstm)
    image_size: tuple[int, int] = (360, 640)  # (H, W) the network sees; frames are resized to it
    dt_ns: int = ROW_NS  # spacing of chunk rows and of training samples (100 Hz)

    # --- architecture ---
    chunk_size: int = 100  # k: rows predicted per inference
    d_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    n_encoder_layers: int = 4
    n_decoder_layers: int = 1  # ACT declares 7 but uses only the first
    n_vae_encoder_layers: int = 4
    latent_dim: int = 32
    dropout: float = 0.1
    backbone: str = "resnet18"
    backbone_width: int = 64  # channels of the ResNet stem; 64 is the real ResNet18, tiny narrows it
    # output stride of the image features: 32 is ResNet18's; 16 runs its last stage at stride 1, so a small
    # image keeps a finer token grid (64x112: 4x7 tokens per camera instead of 2x4). ACT variants; the lstm
    # drops the last stage and reads its keypoints at stride 16 whatever this says
    backbone_stride: int = 32
    pretrained_backbone: bool = True  # ImageNet weights when torchvision and its cached weights exist
    lstm_hidden: int = 512  # lstm variant only
    lstm_layers: int = 2  # lstm variant only
    lstm_keypoints: int = 32  # lstm variant only: spatial-softmax keypoints per camera
    lstm_residual: bool = True  # lstm: predict a correction to (pos_f, vel_f, -tau_f) (modeling_lstm)
    seq_len: int = 100  # recurrent variants: steps per truncated-BPTT window (the state is carried across)

    # --- training ---
    kl_weight: float = 10.0
    lr: float = 1e-5
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    batch_size: int = 8
    grad_clip: float = 10.0
    # learning-rate schedule (train.lr_factor): linear warmup over `warmup_steps`, then "constant" (ACT) or
    # "cosine" decay to `lr_min_ratio` * lr at the last step
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    lr_min_ratio: float = 0.1
    # augmentation (training split only, samples.ChunkDataset): each camera's frame of a sample may be up to
    # this many frames older than the one matched to its time, uniformly and independently per camera. A
    # served observation can pair the newest state with an older frame of one camera (0 = off, as ACT)
    frame_lag_max: int = 0
    # augmentation (training split only): each camera's image of a sample is translated by up to this many
    # pixels in each axis (uniform integers, independently per camera; the border pixels repeat into the
    # gap), the random shift of DrQ and robomimic's crop randomization. 0 = off, as ACT. Chunk variants only:
    # a recurrent model's windows would need one shift held over a whole window
    image_shift_px: int = 0
    # weight of the angle rows in the L1 term, the velocity and torque rows keeping 1 (chunk variants). With 1
    # (ACT's plain mean) a model that predicts (θ, θ̇, τ) gives its angles a third of the weight against the
    # KL term that a position-only model gives them: 3 restores the position-only balance for the angles
    # (on the fast preset it did worse on every validation figure: docs/choices.md)
    loss_weight_pos: float = 1.0
    # chunk variants: the network predicts each chunk row as a correction to the follower's state at the
    # observation (policy_server.layers.bilateral_guess: pos_f, vel_f, -tau_f), as `lstm_residual` does for
    # the recurrent one. Off (ACT's parameterization), the network regresses absolute angles through the
    # transformer, and on the fast preset its row 0, ten milliseconds ahead, was 0.02 rad RMS off the recorded
    # leader where copying the follower's own angle is 0.005 off. On, row 0 was right and the closed loop
    # worse (the rows further ahead are what misses): docs/force_diagnosis.md, docs/choices.md
    chunk_residual: bool = False

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)  # JSON gives lists back
        get_variant(self.variant)  # raises ValueError naming the allowed variants
        if self.preset not in PRESETS:
            raise ValueError(f"preset={self.preset!r}: allowed {', '.join(PRESETS)}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone={self.backbone!r}: allowed {', '.join(BACKBONES)}")
        if len(self.image_size) != 2 or min(self.image_size) < 16:
            raise ValueError(f"image_size={self.image_size!r}: must be (H, W) with both >= 16")
        if self.d_model % self.n_heads != 0:
            raise ValueError(f"d_model={self.d_model} must be divisible by n_heads={self.n_heads}")
        if self.d_model % 2 != 0:
            raise ValueError(f"d_model={self.d_model} must be even (2D sine position embedding)")
        for name in (
            "chunk_size",
            "d_model",
            "n_heads",
            "dim_feedforward",
            "n_encoder_layers",
            "n_decoder_layers",
            "n_vae_encoder_layers",
            "latent_dim",
            "batch_size",
            "lstm_hidden",
            "lstm_layers",
            "lstm_keypoints",
            "seq_len",
            "dt_ns",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r}: must be >= 1")
        if self.backbone_width < 8 or self.backbone_width % 8 != 0:
            raise ValueError(f"backbone_width={self.backbone_width}: must be a multiple of 8, >= 8")
        if self.backbone_stride not in BACKBONE_STRIDES:
            raise ValueError(f"backbone_stride={self.backbone_stride}: allowed "
                             f"{', '.join(map(str, BACKBONE_STRIDES))}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout={self.dropout}: must be in [0, 1)")
        if self.lr <= 0 or self.lr_backbone < 0 or self.weight_decay < 0 or self.kl_weight < 0:
            raise ValueError("lr must be > 0; lr_backbone, weight_decay and kl_weight must be >= 0")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule={self.lr_schedule!r}: allowed {', '.join(LR_SCHEDULES)}")
        if self.warmup_steps < 0 or not 0.0 <= self.lr_min_ratio <= 1.0:
            raise ValueError("warmup_steps must be >= 0 and lr_min_ratio in [0, 1]")
        if self.frame_lag_max < 0:
            raise ValueError(f"frame_lag_max={self.frame_lag_max}: must be >= 0")
        short_side = min(self.image_size)
        if not 0 <= self.image_shift_px <= short_side // 4:
            raise ValueError(f"image_shift_px={self.image_shift_px}: must be in [0, {short_side // 4}] "
                             f"(a quarter of the image's shorter side, {short_side} px)")
        if not 0.0 < self.loss_weight_pos <= 100.0:
            raise ValueError(f"loss_weight_pos={self.loss_weight_pos}: must be in (0, 100]")
        if get_variant(self.variant).recurrent:
            for name, off, why in CHUNK_ONLY:
                value = getattr(self, name)
                if value != off:
                    raise ValueError(f"{name}={value!r}: the recurrent variant {self.variant!r} takes "
                                     f"{off!r} ({why})")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras={self.cameras!r}: duplicate names")
        for j in self.joints:
            arm = j.split("/", 1)[0]
            if "/" not in j or arm not in self.arms:
                raise ValueError(f"joint {j!r}: must be '<arm>/<joint>' with <arm> in arms={self.arms!r}")

    # --- presets ---
    @classmethod
    def paper(cls, **overrides: Any) -> BiActConfig:
        """The ACT defaults the paper used: d_model 512, 8 heads, ff 3200, 4 enc / 1 dec, latent 32, k =
        100."""
        return cls(**{"preset": "paper", **overrides})

    @classmethod
    def tiny(cls, **overrides: Any) -> BiActConfig:
        """Trains on a 2-core CPU in minutes: 64x112 images, d_model 64, k = 100 (the paper's 1 s chunk), and
        a narrow ResNet18 (the same BasicBlock x [2,2,2,2] layout with 16 stem channels instead of 64, so
        16/32/64/128 per stage, about 0.7 M backbone parameters instead of 11 M; no ImageNet weights exist for
        that width, so it starts random)."""
        base: dict[str, Any] = dict(
            preset="tiny",
            image_size=(64, 112),
            # k = 100 rows (1 s at 100 Hz), as in the paper: shorter chunks scored far worse on the
            # demo's recordings (docs/choices.md). Short chunks hesitate at the ball: the state while the
            # hand closes looks like the approach's, and a 0.2 s plan cannot carry the policy through that
            # pause (ACT's argument for chunking).
            chunk_size=100,
            d_model=64,
            n_heads=4,
            dim_feedforward=256,
            n_encoder_layers=2,
            n_decoder_layers=1,
            n_vae_encoder_layers=2,
            latent_dim=16,
            dropout=0.0,
            backbone_width=16,
            pretrained_backbone=False,
            lstm_hidden=128,
            lstm_layers=1,
            lstm_keypoints=16,
            seq_len=50,
            kl_weight=10.0,
            # 1e-3 after a 50-step linear warmup, then cosine decay to 1e-4. Without the warmup this
            # post-norm transformer is wrecked by its first full-size Adam steps: it stalls at predicting
            # the mean angle (docs/choices.md).
            lr=1e-3,
            lr_backbone=1e-3,
            lr_schedule="cosine",
            warmup_steps=50,
            weight_decay=1e-4,
            batch_size=16,
            # frame_lag_max stays 0 here: training on lagged frames did not help the demo, whose live gap
            # was its episode start, not stale frames (docs/choices.md).
        )
        base.update(overrides)
        return cls(**base)

    @classmethod
    def from_preset(cls, preset: str, **overrides: Any) -> BiActConfig:
        if preset not in PRESETS:
            raise ValueError(f"preset={preset!r}: allowed {', '.join(PRESETS)}")
        if get_variant(overrides.get("variant", "biact")).recurrent:
            # a recurrent model answers one step; its chunk is that row and a short hold (modeling_lstm)
            overrides.setdefault("chunk_size", RECURRENT_CUSHION_ROWS)
        return getattr(cls, preset)(**overrides)

    # --- robot-derived quantities ---
    def with_robot(self, *, arms: list[str], joints: list[str], cameras: list[str]) -> BiActConfig:
        """A copy sized for one robot. A variant that uses no images drops the cameras."""
        cams = list(cameras) if get_variant(self.variant).uses_images else []
        return dataclasses.replace(self, arms=list(arms), joints=list(joints), cameras=cams)

    @property
    def in_fields(self) -> tuple[str, ...]:
        return get_variant(self.variant).in_fields

    @property
    def out_fields(self) -> tuple[str, ...]:
        return get_variant(self.variant).out_fields

    @property
    def state_dim(self) -> int:
        return len(self.in_fields) * len(self.joints)

    @property
    def action_dim(self) -> int:
        return len(self.out_fields) * len(self.joints)

    def joints_of(self, arm: str) -> list[str]:
        """The bare joint names of one arm, in model order (as they appear in a JointStateBlock)."""
        return [j.split("/", 1)[1] for j in self.joints if j.split("/", 1)[0] == arm]

    def require_robot(self) -> None:
        if not self.arms or not self.joints:
            raise ValueError("config has no robot: call with_robot(arms=..., joints=..., cameras=...) first")
        if get_variant(self.variant).uses_images and not self.cameras:
            raise ValueError(f"variant {self.variant!r} needs at least one camera")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["image_size"] = list(self.image_size)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BiActConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config fields {unknown} (known: {sorted(known)})")
        return cls(**d)


__all__ = ["BiActConfig", "PRESETS", "VARIANTS"]
