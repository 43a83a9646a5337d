"""The `lstm` baseline: bilateral imitation learning with an LSTM that predicts the next leader state.

As in Sakaino et al.'s bilateral IL, the LSTM maps the current state to the leader state one step ahead. Here
it is unrolled k steps autoregressively from one observation, so it trains on the same chunks (same masked L1)
and serves through the same chunk interface as Bi-ACT:

    images [B,N,H,W,3] -> shared ResNet18 -> global average pool -> [B, N*C]  \
    state [B, Ds] (normalized) -------------------------------------------------> MLP -> h0, c0 per layer
    x_0 = 0;  for i in 0..k-1:  h_i = LSTM(x_i, h_{i-1});  a_i = head(h_i);  x_{i+1} = a_i   (free running)
    -> actions [B, k, Da]

Free running in training too (no teacher forcing), so what it learns is exactly what it is served as.
"""

from __future__ import annotations

import torch
from torch import nn

from policy_server.backbone import IMAGENET_MEAN, IMAGENET_STD, ResNet18, try_load_imagenet
from policy_server.configuration_biact import BiActConfig
from policy_server.layers import images_to_input
from policy_server.normalize import Normalizer


class LstmPolicy(nn.Module):
    def __init__(self, cfg: BiActConfig, *, load_pretrained: bool = True) -> None:
        super().__init__()
        cfg.require_robot()
        self.cfg = cfg
        hid, layers = cfg.lstm_hidden, cfg.lstm_layers
        self.state_norm = Normalizer(cfg.state_dim)
        self.action_norm = Normalizer(cfg.action_dim)
        n_img = 0
        self.backbone_: ResNet18 | None = None
        self.images = None
        if cfg.cameras:
            self.backbone_ = ResNet18(cfg.backbone_width)
            n_img = len(cfg.cameras) * self.backbone_.out_channels
        self.context = nn.Sequential(
            nn.Linear(cfg.state_dim + n_img, hid), nn.ReLU(), nn.Linear(hid, 2 * layers * hid)
        )
        self.cells = nn.ModuleList(nn.LSTMCell(cfg.action_dim if i == 0 else hid, hid) for i in range(layers))
        self.head = nn.Linear(hid, cfg.action_dim)
        self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.backbone_init = "no cameras"
        if self.backbone_ is not None:
            self.backbone_init = "loaded from checkpoint"
            if load_pretrained:
                self.backbone_init = (
                    try_load_imagenet(self.backbone_)
                    if cfg.pretrained_backbone
                    else f"random init (preset {cfg.preset} asks for none)"
                )

    @property
    def backbone(self) -> nn.Module | None:
        return self.backbone_

    def _rollout(self, state: torch.Tensor, images: torch.Tensor | None) -> torch.Tensor:
        """state [B, Ds] normalized -> actions [B, k, Da] normalized."""
        b, hid, layers = state.shape[0], self.cfg.lstm_hidden, self.cfg.lstm_layers
        ctx = [state]
        if self.backbone_ is not None and images is not None:
            n = images.shape[1]
            x = images_to_input(images, self.img_mean, self.img_std)
            feat = self.backbone_(x).mean(dim=(2, 3)).reshape(b, n * self.backbone_.out_channels)
            ctx.append(feat.to(state.dtype))
        hc = torch.tanh(self.context(torch.cat(ctx, dim=1))).reshape(b, 2, layers, hid)
        h = [hc[:, 0, i] for i in range(layers)]
        c = [hc[:, 1, i] for i in range(layers)]
        x = torch.zeros(b, self.cfg.action_dim, device=state.device, dtype=hc.dtype)
        out = []
        for _ in range(self.cfg.chunk_size):
            inp = x
            for i, cell in enumerate(self.cells):
                h[i], c[i] = cell(inp, (h[i], c[i]))
                inp = h[i]
            x = self.head(inp)
            out.append(x)
        return torch.stack(out, dim=1)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """Same batch as BiActPolicy.forward; loss is the masked L1 alone (no latent, so no KL)."""
        state = self.state_norm.normalize(batch["state"])
        target = self.action_norm.normalize(batch["action"])
        pred = self._rollout(state, batch.get("images"))
        valid = (~batch["action_is_pad"]).unsqueeze(-1).to(pred.dtype)
        steps = batch.get("l1_steps")  # see modeling_biact._valid_count (DDP)
        n_valid = valid.sum() if steps is None else steps.to(valid.dtype)
        l1 = ((pred.float() - target).abs() * valid).sum() / (n_valid * pred.shape[-1]).clamp_min(1.0)
        return l1, {"l1": float(l1.detach()), "kl": 0.0, "loss": float(l1.detach())}

    def predict_chunk(self, state: torch.Tensor, images: torch.Tensor | None) -> torch.Tensor:
        """state [B, Ds] raw, images uint8 [B, N, H, W, 3] -> actions [B, k, Da] raw."""
        return self.action_norm.unnormalize(self._rollout(self.state_norm.normalize(state), images).float())
