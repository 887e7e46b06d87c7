"""The camera backbone: a VoVNetV2-style network (OSA modules, eSE, identity residual) and an FPN up to P6.

Written from the papers, not from any code base:
- VoVNet (Lee et al., "An Energy and GPU-Computation Efficient Backbone Network", CVPRW 2019): a One-Shot
  Aggregation (OSA) module runs ``layers_per_block`` 3x3 convolutions in sequence and concatenates the
  input and every intermediate output once, then aggregates them with a 1x1 convolution.
- VoVNetV2 (Lee & Park, "CenterMask", CVPR 2020): adds an identity residual around each OSA module whose
  input and output widths match, and the effective squeeze-excitation (eSE): global average pooling, one
  fully connected layer (no channel reduction) and a hard sigmoid gate.
- Stages 3..5 start with a 3x3 max-pool of stride 2; stage 2 runs at the stem's stride 4. Only the last
  OSA module of a stage carries an eSE gate, as in the authors' released VoVNetV2 models; with the
  VoVNet-99 widths this gives the published ~62 M parameters (every module gated would be ~69.5 M).
- FPN (Lin et al. 2017): 1x1 lateral convolutions, nearest-neighbour top-down path, 3x3 output
  convolutions; P6 by a stride-2 3x3 convolution on P5 (as RetinaNet/FCOS derive their extra level).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from d3moe_model.config import ModelConfig


def _group_count(channels: int) -> int:
    for g in (32, 16, 8, 4, 2):
        if channels % g == 0:
            return g
    return 1


def make_norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    return nn.GroupNorm(_group_count(channels), channels)


class ConvNormAct(nn.Sequential):
    """k x k convolution (no bias), normalisation, ReLU."""

    def __init__(
        self, c_in: int, c_out: int, *, kernel: int = 3, stride: int = 1, norm: str = "group"
    ) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
            make_norm(norm, c_out),
            nn.ReLU(inplace=True),
        )


class EffectiveSE(nn.Module):
    """eSE: x * hardsigmoid(FC(avgpool(x))), one channel-preserving FC (a 1x1 convolution with bias)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.fc = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = F.hardsigmoid(self.fc(x.mean(dim=(2, 3), keepdim=True)))  # (B, C, 1, 1)
        return x * w  # (B, C, H, W)


class OSAModule(nn.Module):
    """One-shot aggregation: sequential 3x3 convs, one concatenation, 1x1 aggregation, eSE, residual."""

    def __init__(
        self, c_in: int, c_conv: int, c_out: int, *, layers: int, norm: str, ese: bool = True
    ) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            ConvNormAct(c_in if i == 0 else c_conv, c_conv, norm=norm) for i in range(layers)
        )
        self.aggregate = ConvNormAct(c_in + layers * c_conv, c_out, kernel=1, norm=norm)
        self.ese: nn.Module = EffectiveSE(c_out) if ese else nn.Identity()
        self.identity = c_in == c_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = [x]  # (B, C_in, H, W)
        h = x
        for layer in self.layers:
            h = layer(h)  # (B, C_conv, H, W)
            feats.append(h)
        y = self.ese(self.aggregate(torch.cat(feats, dim=1)))  # (B, C_out, H, W)
        return y + x if self.identity else y


class OSAStage(nn.Sequential):
    def __init__(
        self, c_in: int, c_conv: int, c_out: int, *, blocks: int, layers: int, norm: str, downsample: bool
    ) -> None:
        modules: list[nn.Module] = []
        if downsample:
            modules.append(nn.MaxPool2d(kernel_size=3, stride=2, ceil_mode=True))
        for i in range(blocks):
            c = c_in if i == 0 else c_out
            modules.append(OSAModule(c, c_conv, c_out, layers=layers, norm=norm, ese=i == blocks - 1))
        super().__init__(*modules)


class VoVNet(nn.Module):
    """Stem (stride 4) and four OSA stages; returns C3, C4, C5 (strides 8, 16, 32)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        s0, s1, s2 = config.stem_channels
        norm = config.backbone_norm
        self.stem = nn.Sequential(
            ConvNormAct(3, s0, stride=2, norm=norm),
            ConvNormAct(s0, s1, stride=1, norm=norm),
            ConvNormAct(s1, s2, stride=2, norm=norm),
        )
        c_in = s2
        stages = []
        for i in range(4):
            c_out = config.stage_out_channels[i]
            stages.append(
                OSAStage(
                    c_in,
                    config.stage_conv_channels[i],
                    c_out,
                    blocks=config.blocks_per_stage[i],
                    layers=config.layers_per_block,
                    norm=norm,
                    downsample=i > 0,
                )
            )
            c_in = c_out
        self.stages = nn.ModuleList(stages)
        self.out_channels = tuple(config.stage_out_channels[1:])  # C3, C4, C5

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        h = self.stem(x)  # (B, s2, H/4, W/4)
        outs = []
        for stage in self.stages:
            h = stage(h)
            outs.append(h)
        return outs[1:]  # C3 (B, c3, H/8, W/8), C4 (H/16), C5 (H/32)


class FPN(nn.Module):
    """Feature pyramid from C3..C5: levels P{min_level}..P6, each with ``channels`` channels."""

    def __init__(self, in_channels: tuple[int, ...], channels: int, *, min_level: int) -> None:
        super().__init__()
        self.min_level = min_level
        used = in_channels[min_level - 3 :]  # C_min .. C5
        self.lateral = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in used)
        self.output = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1) for _ in used)
        self.p6 = nn.Conv2d(channels, channels, 3, stride=2, padding=1)

    def forward(self, feats: list[torch.Tensor]) -> dict[int, torch.Tensor]:
        used = feats[self.min_level - 3 :]
        laterals = [conv(f) for conv, f in zip(self.lateral, used)]  # (B, d, h_l, w_l) each
        for i in range(len(laterals) - 1, 0, -1):  # top-down
            up = F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:], mode="nearest")
            laterals[i - 1] = laterals[i - 1] + up
        outs = {self.min_level + i: conv(lat) for i, (conv, lat) in enumerate(zip(self.output, laterals))}
        outs[6] = self.p6(outs[5])  # (B, d, H/64, W/64)
        return outs
