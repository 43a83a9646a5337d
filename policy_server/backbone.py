"""ResNet18 with frozen batch norm, written here because torchvision does not load beside this torch.

Layout of He et al. 2016: a 7x7/2 stem, a 3x3/2 max pool, then four stages of two BasicBlocks each
(channels w, 2w, 4w, 8w with w = 64 for the real ResNet18), output stride 32. Parameter names follow
torchvision's, so its ImageNet state dict copies straight in when torchvision happens to be importable with
cached weights (a GPU box); otherwise the backbone starts random and says so.

Batch norm is frozen (fixed statistics and affine), as in DETR/ACT: batches of 8 are too small for batch
statistics. A frozen BN with random init is the identity, which leaves a deep random ResNet badly scaled, so
`calibrate()` sets each BN's statistics once from training images before the first step (data-dependent init),
after which they stay frozen.
"""

from __future__ import annotations

import logging

import torch
from torch import nn

log = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class FrozenBatchNorm2d(nn.Module):
    """y = (x - running_mean) / sqrt(running_var + eps) * weight + bias, with all four as buffers (never
    trained)."""

    def __init__(self, n: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.calibrating = False
        for name, init in (
            ("weight", torch.ones),
            ("bias", torch.zeros),
            ("running_mean", torch.zeros),
            ("running_var", torch.ones),
        ):
            self.register_buffer(name, init(n))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.calibrating:  # set the statistics from this batch, once
            self.running_mean.copy_(x.mean(dim=(0, 2, 3)).detach())
            self.running_var.copy_(x.var(dim=(0, 2, 3)).detach())
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None].to(x.dtype) + shift[None, :, None, None].to(x.dtype)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = FrozenBatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = FrozenBatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), FrozenBatchNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """Feature extractor: images [B, 3, H, W] (ImageNet-normalized) -> features [B, 8w, ceil(H/s),
    ceil(W/s)] with output stride s = 32 (ResNet18's) or 16 (the last stage at stride 1; the parameters are
    the same, so ImageNet weights still copy in)."""

    def __init__(self, width: int = 64, stride: int = 32) -> None:
        super().__init__()
        if stride not in (16, 32):
            raise ValueError(f"ResNet18 output stride {stride}: allowed 16, 32")
        self.width = width
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = FrozenBatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        chans = [width, 2 * width, 4 * width, 8 * width]
        c_in = width
        for i, c in enumerate(chans):
            s = 1 if i == 0 or (i == 3 and stride == 16) else 2
            setattr(self, f"layer{i + 1}", nn.Sequential(BasicBlock(c_in, c, s), BasicBlock(c, c, 1)))
            c_in = c
        self.out_channels = chans[-1]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        self.pretrained = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    @torch.no_grad()
    def calibrate(self, images: torch.Tensor) -> None:
        """Set every frozen BN's statistics from one batch of ImageNet-normalized images, layer by layer."""
        bns = [m for m in self.modules() if isinstance(m, FrozenBatchNorm2d)]
        for m in bns:
            m.calibrating = True
        try:
            self.forward(images)
        finally:
            for m in bns:
                m.calibrating = False


def try_load_imagenet(net: ResNet18) -> str:
    """Copy torchvision's ImageNet ResNet18 weights into net when possible. Returns what happened, for the
    log.

    Only uses weights torchvision already has on disk (no download: the machines may be offline), and only for
    the real width (64)."""
    if net.width != 64:
        return f"random init (width {net.width} has no ImageNet weights)"
    try:
        import torchvision  # noqa: F401  (not installed here: it does not load beside this torch)
        from torchvision.models import ResNet18_Weights, resnet18
    except Exception as exc:  # ImportError, or a binary mismatch raising something else
        return f"random init (torchvision not importable: {type(exc).__name__})"
    try:
        import os

        weights = ResNet18_Weights.IMAGENET1K_V1
        cached = os.path.join(torch.hub.get_dir(), "checkpoints", os.path.basename(weights.url))
        if not os.path.exists(cached):
            return f"random init (ImageNet weights not cached at {cached})"
        src = resnet18(weights=weights).state_dict()
        own = net.state_dict()
        copied = 0
        for k, v in src.items():
            if k in own and own[k].shape == v.shape:
                own[k].copy_(v)
                copied += 1
        net.pretrained = True
        return f"ImageNet weights from torchvision ({copied} tensors)"
    except Exception as exc:
        return f"random init (loading ImageNet weights failed: {exc})"


def _folded(conv: nn.Conv2d, bn: FrozenBatchNorm2d) -> nn.Conv2d:
    scale = bn.weight * (bn.running_var + bn.eps).rsqrt()
    out = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                    conv.dilation, conv.groups, bias=True).to(conv.weight.device, conv.weight.dtype)
    with torch.no_grad():
        out.weight.copy_(conv.weight * scale[:, None, None, None].to(conv.weight.dtype))
        bias = conv.bias if conv.bias is not None else torch.zeros_like(scale)
        out.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
    return out


@torch.no_grad()
def fold_frozen_bn(net: nn.Module) -> nn.Module:
    """Fold every frozen BN that follows a convolution into it, in place (inference only: the statistics
    never change after calibration, so conv -> x*scale + shift is one conv with scaled weights and a bias).
    Saves a multiply and an add over every feature map of the backbone. Returns net."""
    for m in net.modules():
        for conv_name, bn_name in (("conv1", "bn1"), ("conv2", "bn2")):
            conv, bn = getattr(m, conv_name, None), getattr(m, bn_name, None)
            if isinstance(conv, nn.Conv2d) and isinstance(bn, FrozenBatchNorm2d):
                setattr(m, conv_name, _folded(conv, bn))
                setattr(m, bn_name, nn.Identity())
        if (isinstance(m, nn.Sequential) and len(m) == 2 and isinstance(m[0], nn.Conv2d)
                and isinstance(m[1], FrozenBatchNorm2d)):
            m[0], m[1] = _folded(m[0], m[1]), nn.Identity()
    return net
