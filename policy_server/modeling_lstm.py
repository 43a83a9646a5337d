"""The `lstm` baseline: bilateral imitation learning with a recurrent, closed-loop LSTM (Sakaino et al.).

Every 10 ms control step the model takes the NEWEST follower state (pos, vel, tau) and image features, carries
its hidden state from the step before, and predicts the leader state of the next step:

    images [B,N,H,W,3] -> shared ResNet18 stem + stages 1-3 (stride 16) -> 1x1 conv to K maps
                       -> spatial softmax: the expected (x, y) of each map -> [B, N*2K]     (Levine et al.)
    state  [B, Ds] (normalized) -----------------------------------------------------------\
    x_t = MLP([state_t, keypoints_t]);   (h_t, c_t) = LSTM(x_t, (h_{t-1}, c_{t-1}));   a_{t+1} = head(h_t)

So the loop is closed through the world: what the follower actually did comes back in at the next step, and
the hidden state is the model's memory of the episode so far (the task phase, what the grip felt like). It is
trained on whole 100 Hz episodes by truncated backpropagation through time with the hidden state carried from
window to window (policy_server.sequences), starting from zeros at the first step of each episode, exactly as
it is served: the policy server keeps one hidden state per rig and starts it from zeros when an episode
starts (policy_server.recurrent).

The head predicts a correction to the follower's own state, not the leader's state from scratch: in
bilateral control the follower tracks the leader's angle and velocity and feeds back its reaction torque
with the sign inverted (tau_l = -tau_f), so the next leader state is (pos_f, vel_f, -tau_f) plus what the
operator is about to do. A residual on that base (`lstm_residual`) is that physics as an inductive bias; the
network learns only the part that moves the task on.

Spatial soft-argmax keypoints instead of pooled features: global average pooling throws away where things
are in the image, and where the object is is what the policy must see. Stage 4 of the ResNet is not used: at
stride 32 a 64x112 frame is a 2x4 map, too coarse to locate anything.

Served as a chunk of `chunk_size` rows: row 0 is the prediction for the next step (obs_t + 10 ms), the other
rows repeat it (a zero-order hold, as a bilateral IL controller holds each step's command), a cushion that
keeps the arm on the last command if a step's answer comes late. The chunk schedule re-plans every row
(variants.RECURRENT_EXECUTION), so in steady state only row 0 is ever executed.
"""

from __future__ import annotations

import torch
from torch import nn

from policy_server.backbone import IMAGENET_MEAN, IMAGENET_STD, ResNet18, try_load_imagenet
from policy_server.configuration_biact import BiActConfig
from policy_server.layers import bilateral_guess, images_to_input
from policy_server.normalize import Normalizer

Hidden = tuple[torch.Tensor, torch.Tensor]  # (h, c), each [layers, B, hidden]


class SpatialSoftmax(nn.Module):
    """features [B, C, h, w] -> [B, 2K]: for each of K learned maps, the softmax-weighted mean image position
    (x, y in [-1, 1]), with a learned temperature."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(1))
        self._grid: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _coords(self, h: int, w: int, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
        key = (h, w, str(device), dtype)
        if key not in self._grid:
            ys = torch.linspace(-1.0, 1.0, h, device=device, dtype=dtype)
            xs = torch.linspace(-1.0, 1.0, w, device=device, dtype=dtype)
            gy, gx = torch.meshgrid(ys, xs, indexing="ij")
            self._grid[key] = (gx.reshape(-1), gy.reshape(-1))
        return self._grid[key]

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        maps = self.proj(feat)  # [B, K, h, w]
        b, k, h, w = maps.shape
        attn = torch.softmax(maps.reshape(b, k, h * w) / self.log_temperature.exp(), dim=-1)
        gx, gy = self._coords(h, w, maps.device, attn.dtype)
        return torch.cat([attn @ gx, attn @ gy], dim=-1)  # [B, 2K]


class LstmPolicy(nn.Module):
    recurrent = True  # served with a hidden state per rig (policy_server.recurrent)

    def __init__(self, cfg: BiActConfig, *, load_pretrained: bool = True) -> None:
        super().__init__()
        cfg.require_robot()
        self.cfg = cfg
        hid, layers = cfg.lstm_hidden, cfg.lstm_layers
        self.state_norm = Normalizer(cfg.state_dim)
        self.action_norm = Normalizer(cfg.action_dim)
        n_img = 0
        self.backbone_: ResNet18 | None = None
        self.keypoints: SpatialSoftmax | None = None
        if cfg.cameras:
            self.backbone_ = ResNet18(cfg.backbone_width)
            self.backbone_.layer4 = nn.Identity()  # stride 16 is the last stage used (module docstring)
            self.backbone_.out_channels = 4 * cfg.backbone_width
            self.keypoints = SpatialSoftmax(self.backbone_.out_channels, cfg.lstm_keypoints)
            n_img = len(cfg.cameras) * 2 * cfg.lstm_keypoints
        self.encoder = nn.Sequential(nn.Linear(cfg.state_dim + n_img, hid), nn.ReLU())
        self.lstm = nn.LSTM(hid, hid, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hid, cfg.action_dim)
        self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.final_state: Hidden | None = None  # after a training forward: the carried state, detached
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

    def _base(self, state_raw: torch.Tensor) -> torch.Tensor:
        """The bilateral-control guess of the next leader state from the follower's, normalized like the
        actions: (pos_f, vel_f, -tau_f) per output field; zeros without the residual."""
        if not self.cfg.lstm_residual:
            return torch.zeros(*state_raw.shape[:-1], self.cfg.action_dim, device=state_raw.device,
                               dtype=state_raw.dtype)
        return self.action_norm.normalize(bilateral_guess(self.cfg, state_raw))

    def zero_state(self, batch: int, device: torch.device, dtype: torch.dtype = torch.float32) -> Hidden:
        shape = (self.cfg.lstm_layers, batch, self.cfg.lstm_hidden)
        return torch.zeros(shape, device=device, dtype=dtype), torch.zeros(shape, device=device, dtype=dtype)

    # ---- one step's input ----
    def _image_features(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 [M, N, H, W, 3] -> keypoints [M, N*2K]."""
        m, n = images.shape[:2]
        assert self.backbone_ is not None and self.keypoints is not None
        feat = self.backbone_(images_to_input(images, self.img_mean, self.img_std))
        return self.keypoints(feat).reshape(m, n * 2 * self.cfg.lstm_keypoints)

    def _inputs(self, state_n: torch.Tensor, img_feat: torch.Tensor | None) -> torch.Tensor:
        x = state_n if img_feat is None else torch.cat([state_n, img_feat.to(state_n.dtype)], dim=-1)
        return self.encoder(x)

    # ---- training: windows of whole-episode streams (policy_server.sequences) ----
    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """A window of B streams x L steps: state [B, L, Ds], action [B, L, Da] (the leader one step after
        each state), valid [B, L], reset [B, L] (a new episode starts at that step: its hidden state starts
        from zeros), frames uint8 [U, H, W, 3] with frame_index [B, L, N] into them (each distinct frame
        goes through the backbone once), h0/c0 [layers, B, hidden] carried from the window before. Loss:
        the masked L1 of the normalized leader state. The final state is left in `final_state`."""
        pred, hc = self.forward_window(batch)
        self.final_state = (hc[0].detach(), hc[1].detach())
        target = self.action_norm.normalize(batch["action"])
        valid = batch["valid"].unsqueeze(-1).to(pred.dtype)
        err = (pred.float() - target).abs() * valid
        l1 = err.sum() / (valid.sum() * pred.shape[-1]).clamp_min(1.0)
        parts = {"l1": float(l1.detach()), "kl": 0.0, "loss": float(l1.detach())}
        n_j = len(self.cfg.joints)
        n_valid = (valid.sum() * n_j).clamp_min(1.0)
        for i, f in enumerate(self.cfg.out_fields):
            parts[f"l1_{f}"] = float((err[..., i * n_j:(i + 1) * n_j].sum() / n_valid).detach())
        if "pos" in self.cfg.out_fields:  # the next step's leader angles, in rad: what decides a grasp
            j0 = self.cfg.out_fields.index("pos") * n_j
            rad = err[..., j0:j0 + n_j] * self.action_norm.std[j0:j0 + n_j]
            parts["pos_err"] = float((rad.sum() / n_valid).detach())
        return l1, parts

    def forward_window(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Hidden]:
        """A window (see forward) -> normalized next-step predictions [B, L, Da] and the state after it."""
        state = self.state_norm.normalize(batch["state"])
        b, seq = state.shape[:2]
        feat = None
        if self.backbone_ is not None:
            idx = batch["frame_index"]  # [B, L, N]
            per_frame = self._image_features(batch["frames"][:, None])  # [U, 2K]
            feat = per_frame[idx.reshape(-1)].reshape(b, seq, -1)  # [B, L, N*2K]
        x = self._inputs(state, feat)
        h0 = batch.get("h0")
        hc: Hidden = (h0, batch["c0"]) if h0 is not None else self.zero_state(b, x.device, x.dtype)
        out, hc = self._run(x, batch["reset"], hc)
        return self.head(out) + self._base(batch["state"]), hc

    def _run(self, x: torch.Tensor, reset: torch.Tensor, hc: Hidden) -> tuple[torch.Tensor, Hidden]:
        """The LSTM over a window, zeroing a stream's state where a new episode starts in it: the window is
        cut at those steps (rare: one per episode), so the rest runs as one fused nn.LSTM call."""
        h, c = hc
        cuts = [0, *sorted({int(t) for t in torch.nonzero(reset.any(dim=0)).flatten().tolist()} - {0}),
                x.shape[1]]
        outs = []
        for a, z in zip(cuts[:-1], cuts[1:], strict=True):
            keep = (~reset[:, a]).to(h.dtype)[None, :, None]  # [1, B, 1]
            h, c = h * keep, c * keep
            o, (h, c) = self.lstm(x[:, a:z], (h, c))
            outs.append(o)
        return torch.cat(outs, dim=1), (h, c)

    # ---- serving: one step at a time ----
    def predict_step(self, state: torch.Tensor, images: torch.Tensor | None,
                     hidden: Hidden | None) -> tuple[torch.Tensor, Hidden]:
        """state [B, Ds] raw, images uint8 [B, N, H, W, 3], hidden from the step before (None: an episode's
        first step) -> (the next leader state [B, Da] raw, the new hidden state)."""
        b = state.shape[0]
        state_n = self.state_norm.normalize(state)
        feat = self._image_features(images) if self.backbone_ is not None and images is not None else None
        x = self._inputs(state_n, feat)[:, None]  # [B, 1, hid]
        hc = hidden if hidden is not None else self.zero_state(b, x.device, x.dtype)
        out, hc = self.lstm(x, hc)
        pred = self.head(out[:, 0]) + self._base(state)
        return self.action_norm.unnormalize(pred.float()), hc

    def predict_chunk(self, state: torch.Tensor, images: torch.Tensor | None) -> torch.Tensor:
        """One step from a fresh hidden state, as a chunk [B, k, Da] (the zero-order-hold cushion). The
        stateless entry point that engines warm up with; serving steps with predict_step."""
        a, _ = self.predict_step(state, images, None)
        return a[:, None, :].expand(-1, self.cfg.chunk_size, -1)
