"""Transformer building blocks shared by Bi-ACT's CVAE encoder, encoder and decoder, and the image tokenizer.

DETR/ACT style: position embeddings are added to queries and keys in every layer (not once at the input), and
layers are post-norm (ACT's default). Built on nn.MultiheadAttention, which dispatches to fused attention.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import nn

from policy_server.backbone import IMAGENET_MEAN, IMAGENET_STD, ResNet18

if TYPE_CHECKING:
    from policy_server.configuration_biact import BiActConfig


def bilateral_guess(cfg: BiActConfig, state_raw: torch.Tensor) -> torch.Tensor:
    """The leader state that bilateral control implies from the follower's, raw units [..., Da]: per output
    field (pos_f, vel_f, -tau_f). The follower tracks the leader's angle and velocity, and the leader feels
    the follower's reaction torque with the sign inverted; a model that predicts a correction to this
    (`lstm_residual`, `chunk_residual`) has that physics for free and learns only what moves the task on."""
    n_j = len(cfg.joints)
    parts = []
    for f in cfg.out_fields:
        i = cfg.in_fields.index(f)  # every variant reads the fields it predicts (policy_server.variants)
        x = state_raw[..., i * n_j:(i + 1) * n_j]
        parts.append(-x if f == "tau" else x)
    return torch.cat(parts, dim=-1)


class EncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.lin1, self.lin2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, pad: torch.Tensor | None = None) -> torch.Tensor:
        """x, pos [B, S, d]; pad [B, S] True where a token is padding -> [B, S, d]."""
        qk = x + pos
        x = self.norm1(x + self.drop(self.attn(qk, qk, x, key_padding_mask=pad, need_weights=False)[0]))
        return self.norm2(x + self.drop(self.lin2(self.drop(torch.relu(self.lin1(x))))))


class DecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.lin1, self.lin2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, qpos: torch.Tensor, mem: torch.Tensor, mpos: torch.Tensor
    ) -> torch.Tensor:
        """x, qpos [B, k, d] (queries); mem, mpos [B, S, d] (encoder output) -> [B, k, d]."""
        q = x + qpos
        x = self.norm1(x + self.drop(self.self_attn(q, q, x, need_weights=False)[0]))
        x = self.norm2(x + self.drop(self.cross_attn(x + qpos, mem + mpos, mem, need_weights=False)[0]))
        return self.norm3(x + self.drop(self.lin2(self.drop(torch.relu(self.lin1(x))))))


def sine_table_1d(n: int, d: int) -> torch.Tensor:
    """Fixed sinusoidal embedding [n, d] (Vaswani et al.), for the CVAE encoder's token positions."""
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    div = torch.pow(10000.0, torch.arange(0, d, 2, dtype=torch.float64) / d)
    table = torch.zeros(n, d, dtype=torch.float64)
    table[:, 0::2] = torch.sin(pos / div)
    table[:, 1::2] = torch.cos(pos / div[: d // 2])
    return table.float()


def sine_pos_2d(h: int, w: int, d: int, device: torch.device) -> torch.Tensor:
    """DETR's normalized 2D sine embedding for an h x w feature map -> [h*w, d] (first half y, second half
    x)."""
    npf = d // 2
    y = torch.arange(1, h + 1, dtype=torch.float32, device=device) / (h + 1e-6) * 2 * math.pi
    x = torch.arange(1, w + 1, dtype=torch.float32, device=device) / (w + 1e-6) * 2 * math.pi
    dim_t = 10000.0 ** (2 * (torch.arange(npf, dtype=torch.float32, device=device) // 2) / npf)
    py = y[:, None] / dim_t  # [h, npf]
    px = x[:, None] / dim_t  # [w, npf]
    py = torch.stack((py[:, 0::2].sin(), py[:, 1::2].cos()), dim=2).flatten(1)
    px = torch.stack((px[:, 0::2].sin(), px[:, 1::2].cos()), dim=2).flatten(1)
    pos = torch.cat((py[:, None, :].expand(h, w, npf), px[None, :, :].expand(h, w, npf)), dim=2)
    return pos.reshape(h * w, d)


def images_to_input(images: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """uint8 RGB [B, N, H, W, 3] -> ImageNet-normalized float [B*N, 3, H, W]."""
    b, n, h, w, _ = images.shape
    x = images.reshape(b * n, h, w, 3).permute(0, 3, 1, 2).float().div_(255.0)
    return (x - mean) / std


class ImageTokenizer(nn.Module):
    """Cameras -> tokens: one shared ResNet18, a 1x1 projection to d_model, 2D sine positions + a camera
    embedding.

    images uint8 [B, N, H, W, 3] (RGB) -> tokens [B, N*h*w, d], pos [B, N*h*w, d].
    """

    def __init__(self, n_cams: int, d: int, width: int, stride: int = 32) -> None:
        super().__init__()
        self.backbone = ResNet18(width, stride)
        self.proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        self.cam_embed = nn.Embedding(n_cams, d)
        self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self._pos_cache: dict[tuple, torch.Tensor] = {}

    def to_input(self, images: torch.Tensor) -> torch.Tensor:
        return images_to_input(images, self.img_mean, self.img_std)

    def _pos(self, h: int, w: int, d: int, device: torch.device) -> torch.Tensor:
        key = (h, w, d, str(device))
        if key not in self._pos_cache:
            self._pos_cache[key] = sine_pos_2d(h, w, d, device)
        return self._pos_cache[key]

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, n = images.shape[:2]
        feat = self.proj(self.backbone(self.to_input(images)))  # [B*N, d, h, w]
        d, h, w = feat.shape[1:]
        tokens = feat.flatten(2).transpose(1, 2).reshape(b, n * h * w, d)
        pos = (
            self._pos(h, w, d, feat.device)[None, None] + self.cam_embed.weight[None, :, None, :]
        )  # [1, N, hw, d]
        return tokens, pos.reshape(1, n * h * w, d).expand(b, -1, -1).to(tokens.dtype)
