"""The boundary network: a small encoder-decoder over depth features.

Input `depth` (1, 1, H, W): half-resolution depth in metres (0 = none);
`fx` (1, 1, 1, 1): the focal length in half-resolution pixels. The
features are computed inside the graph, so the Rust side hands over depth
only: validity, the surface slopes along u and v and the second
differences (creases), each in metres per metre of surface (the pixel's
footprint z/fx), and the depth against its 31x31 valid mean, in cm.
Output `boundary` (1, 1, H, W): logits, > 0 where a part ends.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def features(depth, fx):
    valid = (depth > 0).float()
    # Holes take their 5x5 valid mean so differences across them stay small.
    num = F.avg_pool2d(depth, 5, 1, 2, count_include_pad=False)
    den = F.avg_pool2d(valid, 5, 1, 2, count_include_pad=False)
    filled = torch.where(valid > 0, depth, num / den.clamp(min=1e-6))
    z = F.pad(filled, (1, 1, 1, 1), mode="replicate")
    c = z[:, :, 1:-1, 1:-1]
    foot = (c / fx).clamp(min=1e-5)
    gu = (z[:, :, 1:-1, 2:] - z[:, :, 1:-1, :-2]) / (2 * foot)
    gv = (z[:, :, 2:, 1:-1] - z[:, :, :-2, 1:-1]) / (2 * foot)
    lu = (z[:, :, 1:-1, 2:] + z[:, :, 1:-1, :-2] - 2 * c) / foot
    lv = (z[:, :, 2:, 1:-1] + z[:, :, :-2, 1:-1] - 2 * c) / foot
    m = F.avg_pool2d(depth, 31, 1, 15, count_include_pad=False) / \
        F.avg_pool2d(valid, 31, 1, 15, count_include_pad=False).clamp(min=1e-6)
    rel = (c - m) * 100.0
    feats = [valid, torch.tanh(gu / 3), torch.tanh(gv / 3), torch.tanh(lu), torch.tanh(lv), torch.tanh(rel)]
    return torch.cat([f * valid for f in feats[1:]] + [valid], dim=1)


def block(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BoundaryNet(nn.Module):
    IN = 6

    def __init__(self, width=16):
        super().__init__()
        w = width
        self.stem = block(self.IN, w, 2)        # 1/2 of the input
        self.enc1 = block(w, w)
        self.down = block(w, 2 * w, 2)          # 1/4
        self.enc2 = block(2 * w, 2 * w)
        self.dec1 = block(3 * w, w)             # back at 1/2
        self.fine = block(self.IN + w, w // 2)  # back at the input
        self.head = nn.Conv2d(w // 2, 1, 1)

    def forward(self, depth, fx):
        x0 = features(depth, fx)
        x1 = self.enc1(self.stem(x0))
        x2 = self.enc2(self.down(x1))
        u2 = F.interpolate(x2, size=x1.shape[-2:], mode="nearest")
        y1 = self.dec1(torch.cat([u2, x1], 1))
        u1 = F.interpolate(y1, size=x0.shape[-2:], mode="nearest")
        return self.head(self.fine(torch.cat([u1, x0], 1)))
