"""The MRI SegNet: a compact 3D U-Net from the encoder crop to 21-class bone probabilities.

The paper's refinement network (Fig. 5) segments the volume into background and the 20 bones; the pipeline
then fits PIANO to the segmentation (:mod:`piano.mri_refine`), which pins every bone where the image puts it.

Input ``volume [B, 1, N, N, N]`` (the same normalised crop as the encoder's); output ``logits [B, 21, N, N,
N]``: class 0 background, class ``k`` bone ``k - 1`` (the label convention of :mod:`piano.labels`).

The compute sits at N/2 and below: on a 2-core CPU a full-resolution 3x3x3 stage would cost as much as the
rest of the network together, so the full-resolution path is one 3x3x3 convolution on the way down and
1x1x1 convolutions on the way up (enough to place a boundary within a voxel, given the N/2 context).
"""

from __future__ import annotations

import torch
from torch import nn

N_CLASSES = 21


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm3d(c_out), nn.ReLU(inplace=True))


class _Up(nn.Module):
    """Transposed convolution x2, concatenation with the skip, one 3x3x3 convolution."""

    def __init__(self, c_in: int, c_skip: int, c_out: int) -> None:
        super().__init__()
        self.up = nn.Sequential(nn.ConvTranspose3d(c_in, c_out, 2, 2, bias=False), nn.BatchNorm3d(c_out))
        self.conv = _conv(c_out + c_skip, c_out)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.conv(torch.cat([torch.relu(self.up(x)), skip], dim=1))


class SegNet(nn.Module):
    """3D U-Net with widths ``w, 2w, 4w, 8w, 16w`` at N, N/2, N/4, N/8, N/16."""

    def __init__(self, width: int = 8) -> None:
        super().__init__()
        w = width
        self.full = _conv(1, w)
        self.down = nn.ModuleList(
            [nn.Sequential(_conv(c, 2 * c, 2), _conv(2 * c, 2 * c)) for c in (w, 2 * w, 4 * w, 8 * w)]
        )
        self.up = nn.ModuleList([_Up(16 * w, 8 * w, 8 * w), _Up(8 * w, 4 * w, 4 * w), _Up(4 * w, 2 * w, 2 * w)])
        self.up_full = nn.Sequential(nn.ConvTranspose3d(2 * w, w, 2, 2, bias=False), nn.BatchNorm3d(w))
        self.head = nn.Sequential(nn.Conv3d(2 * w, 2 * w, 1), nn.ReLU(inplace=True), nn.Conv3d(2 * w, N_CLASSES, 1))

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        skips = [self.full(volume)]
        for stage in self.down:
            skips.append(stage(skips[-1]))
        x = skips.pop()
        for up in self.up:
            x = up(x, skips.pop())
        x = torch.relu(self.up_full(x))
        return self.head(torch.cat([x, skips.pop()], dim=1))
