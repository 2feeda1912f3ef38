"""A small 2D CNN with a feature pyramid (FPN), trained from scratch (no pretrained weights).

Input: images (V, 3, H, W) float, RGB scaled to [-0.5, 0.5]. Output: three feature maps at
strides 4, 8 and 16 (channels ``channels[0..2]``), like the official MnasNet + FPN
(24 / 40 / 80 channels there): a bottom-up path of strided 3x3 conv blocks, then a top-down path
that upsamples (nearest) and adds 1x1 laterals, with a 3x3 output conv per level.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn_relu(cin: int, cout: int, stride: int = 1, kernel_size: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel_size, stride, kernel_size // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Backbone2D(nn.Module):
    """Bottom-up CNN + FPN. ``forward(images)`` -> [stride-4 map, stride-8 map, stride-16 map]."""

    def __init__(self, channels: tuple[int, int, int] = (16, 24, 32), stem_channels: int = 16):
        super().__init__()
        c0, c1, c2 = channels
        self.channels = tuple(channels)
        self.stem = nn.Sequential(conv_bn_relu(3, stem_channels, 2), conv_bn_relu(stem_channels, stem_channels))
        self.stage0 = nn.Sequential(conv_bn_relu(stem_channels, c0, 2), conv_bn_relu(c0, c0))   # stride 4
        self.stage1 = nn.Sequential(conv_bn_relu(c0, c1, 2), conv_bn_relu(c1, c1))              # stride 8
        self.stage2 = nn.Sequential(conv_bn_relu(c1, c2, 2), conv_bn_relu(c2, c2),
                                    conv_bn_relu(c2, c2))                                      # stride 16
        self.inner2 = nn.Conv2d(c2, c2, 1)
        self.lateral1 = nn.Conv2d(c1, c2, 1)
        self.lateral0 = nn.Conv2d(c0, c2, 1)
        self.out2 = nn.Conv2d(c2, c2, 1, bias=False)
        self.out1 = nn.Conv2d(c2, c1, 3, padding=1, bias=False)
        self.out0 = nn.Conv2d(c2, c0, 3, padding=1, bias=False)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(images)
        f0 = self.stage0(x)
        f1 = self.stage1(f0)
        f2 = self.stage2(f1)
        top = self.inner2(f2)
        o2 = self.out2(top)
        top = F.interpolate(top, size=f1.shape[-2:], mode="nearest") + self.lateral1(f1)
        o1 = self.out1(top)
        top = F.interpolate(top, size=f0.shape[-2:], mode="nearest") + self.lateral0(f0)
        o0 = self.out0(top)
        return [o0, o1, o2]
