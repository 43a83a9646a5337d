"""Bi-ACT: an ACT-style CVAE transformer that predicts k future leader states from the follower state and
images.

Shapes: B batch, N cameras, H x W image, Ds = len(in_fields) * J state dims, Da = len(out_fields) * J
action dims, k chunk size, d d_model, L latent dim, S = 2 + N*h*w encoder tokens (h, w = feature map size,
stride 32).

    training only (CVAE encoder)             always
    [CLS, state, a_1..a_k] + sine pos        images [B,N,H,W,3] -> shared ResNet18 -> 1x1 conv
      -> transformer encoder (pad mask)        -> tokens [B, N*h*w, d] + 2D sine pos + camera embedding
      -> CLS -> (mu, logvar) [B, L]          [z, state, image tokens] -> transformer encoder -> memory
      -> z = mu + sigma * eps                k learned queries -> decoder (cross-attends memory)
    inference: z = 0                           -> linear head -> actions [B, k, Da]

`BiActPolicy.forward(batch)` returns `(loss, loss_dict)` for training; `predict_chunk(state, images)` returns
unnormalized actions for inference. Normalization happens at these two edges (normalize.py).
"""

from __future__ import annotations

import torch
from torch import nn

from policy_server.backbone import try_load_imagenet
from policy_server.configuration_biact import BiActConfig
from policy_server.layers import DecoderLayer, EncoderLayer, ImageTokenizer, bilateral_guess, sine_table_1d
from policy_server.normalize import Normalizer


class BiActNet(nn.Module):
    """The network on normalized tensors. See the module docstring for the diagram."""

    def __init__(self, cfg: BiActConfig) -> None:
        super().__init__()
        d, k = cfg.d_model, cfg.chunk_size
        self.cfg = cfg
        args = (d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout)
        # CVAE encoder: [CLS, state, actions]
        self.vae_cls = nn.Embedding(1, d)
        self.vae_state = nn.Linear(cfg.state_dim, d)
        self.vae_action = nn.Linear(cfg.action_dim, d)
        self.vae_layers = nn.ModuleList(EncoderLayer(*args) for _ in range(cfg.n_vae_encoder_layers))
        self.vae_latent = nn.Linear(d, 2 * cfg.latent_dim)
        self.register_buffer("vae_pos", sine_table_1d(2 + k, d)[None], persistent=False)
        # main encoder: [z, state, image tokens]
        self.images = ImageTokenizer(len(cfg.cameras), d, cfg.backbone_width, cfg.backbone_stride)
        self.latent_in = nn.Linear(cfg.latent_dim, d)
        self.state_in = nn.Linear(cfg.state_dim, d)
        self.token_pos = nn.Embedding(2, d)  # learned positions of the z and state tokens
        self.enc_layers = nn.ModuleList(EncoderLayer(*args) for _ in range(cfg.n_encoder_layers))
        # decoder: k learned queries
        self.queries = nn.Embedding(k, d)
        self.dec_layers = nn.ModuleList(DecoderLayer(*args) for _ in range(cfg.n_decoder_layers))
        self.dec_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.action_dim)

    def encode_latent(
        self, state: torch.Tensor, action: torch.Tensor, pad: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """state [B, Ds], action [B, k, Da], pad [B, k] -> mu, logvar [B, L]."""
        b = state.shape[0]
        x = torch.cat(
            (
                self.vae_cls.weight[None].expand(b, -1, -1),
                self.vae_state(state)[:, None],
                self.vae_action(action),
            ),
            dim=1,
        )  # [B, 2+k, d]
        mask = torch.cat((torch.zeros(b, 2, dtype=torch.bool, device=pad.device), pad), dim=1)
        pos = self.vae_pos.expand(b, -1, -1).to(x.dtype)
        for layer in self.vae_layers:
            x = layer(x, pos, mask)
        mu, logvar = self.vae_latent(x[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def decode(self, z: torch.Tensor, state: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """z [B, L], state [B, Ds], images uint8 [B, N, H, W, 3] -> actions [B, k, Da] (normalized)."""
        b = state.shape[0]
        img, img_pos = self.images(images)  # [B, N*h*w, d] each
        x = torch.cat((self.latent_in(z)[:, None], self.state_in(state)[:, None], img), dim=1)
        pos = torch.cat((self.token_pos.weight[None].expand(b, -1, -1).to(img_pos.dtype), img_pos), dim=1)
        for layer in self.enc_layers:
            x = layer(x, pos)
        qpos = self.queries.weight[None].expand(b, -1, -1)
        y = torch.zeros_like(qpos)
        for layer in self.dec_layers:
            y = layer(y, qpos, x, pos)
        return self.head(self.dec_norm(y))


def _valid_count(batch: dict[str, torch.Tensor], valid: torch.Tensor) -> torch.Tensor:
    """The count of valid chunk steps the L1 mean divides by: this batch's, or batch["l1_steps"] where the
    caller splits one batch over processes (DDP: the global count / world size, so that the averaged
    gradients are those of one process with the combined batch)."""
    steps = batch.get("l1_steps")
    if steps is not None:
        return steps.to(valid.dtype).clamp_min(1.0)
    return valid.sum().clamp_min(1.0)


class BiActPolicy(nn.Module):
    """Normalizers + BiActNet: the unit that is trained, saved, loaded and served."""

    def __init__(self, cfg: BiActConfig, *, load_pretrained: bool = True) -> None:
        super().__init__()
        cfg.require_robot()
        self.cfg = cfg
        self.state_norm = Normalizer(cfg.state_dim)
        self.action_norm = Normalizer(cfg.action_dim)
        self.net = BiActNet(cfg)
        # per action dimension: cfg.loss_weight_pos on the angle rows, 1 on the others (fields are laid out
        # field-major, joints within). A buffer, not a parameter, and not saved: the config carries it
        w = torch.ones(cfg.action_dim)
        if "pos" in cfg.out_fields:
            i = cfg.out_fields.index("pos") * len(cfg.joints)
            w[i : i + len(cfg.joints)] = float(cfg.loss_weight_pos)
        self.register_buffer("_row_weights", w, persistent=False)
        self.backbone_init = "loaded from checkpoint"
        if load_pretrained:
            self.backbone_init = (
                try_load_imagenet(self.net.images.backbone)
                if cfg.pretrained_backbone
                else f"random init (preset {cfg.preset} asks for none)"
            )

    @property
    def backbone(self) -> nn.Module:
        return self.net.images.backbone

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss. batch: state [B, Ds], images uint8 [B, N, H, W, 3], action [B, k, Da] (raw units),
        action_is_pad [B, k] bool. Returns (L1 over valid steps + kl_weight * KL, {"l1", "kl", "loss",
        "l1_<field>" per out field})."""
        state = self.state_norm.normalize(batch["state"])
        target = self.action_norm.normalize(batch["action"])
        pad = batch["action_is_pad"]
        mu, logvar = self.net.encode_latent(state, target, pad)
        # latent_noise (optional, [B, L]): the reparameterization noise drawn by the caller per sample, so a
        # run's losses do not depend on how the batch is split over processes (train.py, DDP)
        eps = batch.get("latent_noise")
        eps = torch.randn_like(mu) if eps is None else eps.to(mu)
        z = mu + (0.5 * logvar).exp() * eps
        pred = self.net.decode(z, state, batch["images"])
        if self.cfg.chunk_residual:
            pred = pred + self._guess(batch["state"])
        valid = (~pad).unsqueeze(-1).to(pred.dtype)
        err = (pred.float() - target).abs() * valid  # [B, k, Da]
        n_valid = _valid_count(batch, valid)
        l1 = (err * self._row_weights).sum() / (n_valid * pred.shape[-1])
        mu, logvar = mu.float(), logvar.float()  # KL in fp32 even under bf16 autocast
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        loss = l1 + self.cfg.kl_weight * kl
        parts = {"l1": float(l1.detach()), "kl": float(kl.detach()), "loss": float(loss.detach())}
        # L1 per predicted signal (normalized units): the mean over pos, vel and tau hides whether the angles
        # are learned, since vel and tau carry much unpredictable noise
        per_field = err.detach().reshape(*err.shape[:2], len(self.cfg.out_fields), -1).sum(dim=(0, 1, 3))
        for f, e in zip(self.cfg.out_fields, per_field.tolist(), strict=True):
            parts[f"l1_{f}"] = e / float(n_valid * len(self.cfg.joints))
        return loss, parts

    def predict_chunk(self, state: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """Inference with z = 0. state [B, Ds] raw, images uint8 [B, N, H, W, 3] -> actions [B, k, Da] raw."""
        s = self.state_norm.normalize(state)
        z = torch.zeros(s.shape[0], self.cfg.latent_dim, device=s.device, dtype=s.dtype)
        pred = self.net.decode(z, s, images).float()
        if self.cfg.chunk_residual:
            pred = pred + self._guess(state)
        return self.action_norm.unnormalize(pred)

    def _guess(self, state_raw: torch.Tensor) -> torch.Tensor:
        """`chunk_residual`'s base of every chunk row: the follower's state at the observation, normalized
        like the actions, [B, 1, Da] (policy_server.layers.bilateral_guess)."""
        return self.action_norm.normalize(bilateral_guess(self.cfg, state_raw.float()))[:, None, :]
