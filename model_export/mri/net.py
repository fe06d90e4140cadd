"""The MRI encoder: a compact ResNet3D regressing PIANO parameters from a hand crop.

Input ``volume [B, 1, N, N, N]`` (float32, normalised intensities on the encoder grid of
:mod:`piano.mri`). Outputs, all in the *crop frame* (the grid's world-aligned axes, origin at the grid
centre, x mirrored for hands the preprocessing mirrored):

* ``rot6d [B, 20, 6]`` 6D rotations (Zhou et al.): row 0 the global rotation, rows 1..19 the bones,
* ``beta [B, 10]`` shape divided by :data:`piano.mri.pipeline.BETA_SCALE`,
* ``trans [B, 3]`` root (carpal) joint position divided by :data:`piano.mri.pipeline.TRANS_SCALE_MM`,
* ``logits [B, 2]`` (hand present, hand is a right hand as seen in this crop),
* ``joints [B, 25, 3]`` the 25 joints regressed directly (crop frame, divided by ``TRANS_SCALE_MM``): a
  coordinate target is learnt far faster than a global rotation through the kinematic chain (no flipped-hand
  local minima); the pipeline fits PIANO to them (:func:`piano.mri.pipeline.fit_to_joints`).

The bone rows start at the identity (the head's bias), so an untrained net predicts the rest pose.
"""

from __future__ import annotations

import torch
from torch import nn

N_BONES = 20
N_SHAPE = 10
N_JOINTS = 25


class ResBlock(nn.Module):
    """Two 3x3x3 convolutions with batch norm and a (strided, projected) shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm3d(c_out)
        self.conv2 = nn.Conv3d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm3d(c_out)
        self.short = (
            nn.Sequential(nn.Conv3d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm3d(c_out))
            if stride != 1 or c_in != c_out
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + self.short(x))


class MriEncoder(nn.Module):
    """ResNet3D encoder with pose, shape, global rotation/translation and classification heads."""

    def __init__(self, grid: int = 64, width: int = 16, hidden: int = 512, joints_head: str = "fc") -> None:
        super().__init__()
        w = width
        self.grid = grid
        self.joints_head = joints_head
        self.stem = nn.Sequential(nn.Conv3d(1, w, 3, 2, 1, bias=False), nn.BatchNorm3d(w), nn.ReLU(inplace=True))
        # No residual block at grid/2: it would cost 60% of the compute (2-core CPU training) for little gain.
        self.stages = nn.Sequential(
            ResBlock(w, 2 * w, 2),  # grid/4
            ResBlock(2 * w, 4 * w, 2),  # grid/8
            ResBlock(4 * w, 8 * w, 2),  # grid/16
        )
        side = grid // 16
        # Flatten rather than average-pool: positions (translation, fingertips) live in where features are.
        self.fc = nn.Sequential(
            nn.Flatten(),
            nn.Linear(8 * w * side**3, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
        )
        self.head_rot = nn.Linear(hidden, N_BONES * 6)
        self.head_beta = nn.Linear(hidden, N_SHAPE)
        self.head_trans = nn.Linear(hidden, 3)
        self.head_logits = nn.Linear(hidden, 2)
        self.head_joints = nn.Linear(hidden, N_JOINTS * 3)
        if joints_head == "heatmap":
            # Integral regression (Sun et al. 2018): per-joint heatmaps on the grid/4 lattice from a small
            # decoder (grid/16 context upsampled, skip connections), soft-argmax to coordinates.
            self.up1 = nn.Sequential(nn.ConvTranspose3d(8 * w, 4 * w, 2, 2, bias=False), nn.BatchNorm3d(4 * w))
            self.mix1 = nn.Sequential(
                nn.Conv3d(8 * w, 4 * w, 3, 1, 1, bias=False), nn.BatchNorm3d(4 * w), nn.ReLU(inplace=True)
            )
            self.up2 = nn.Sequential(nn.ConvTranspose3d(4 * w, 2 * w, 2, 2, bias=False), nn.BatchNorm3d(2 * w))
            self.mix2 = nn.Sequential(
                nn.Conv3d(4 * w, 2 * w, 1, bias=False), nn.BatchNorm3d(2 * w), nn.ReLU(inplace=True),
                nn.Conv3d(2 * w, N_JOINTS, 1),
            )  # fmt: skip
            n = grid // 4
            # Voxel centres of the grid/4 lattice in crop-frame units of TRANS_SCALE_MM (set by the caller).
            self.register_buffer("lattice", torch.zeros(n**3, 3))
        elif joints_head != "fc":
            raise ValueError(f"joints_head must be 'fc' or 'heatmap', got {joints_head!r}")
        for head in (self.head_rot, self.head_beta, self.head_trans, self.head_joints):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        with torch.no_grad():
            self.head_rot.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1, 0] * N_BONES))
            self.head_rot.weight.normal_(0.0, 1e-3)

    def set_lattice(self, spacing_mm: float, scale_mm: float) -> None:
        """Crop-frame coordinates (divided by ``scale_mm``) of the heatmap voxels (input voxels of ``spacing_mm``)."""
        n = self.grid // 4
        # Two stride-2 convolutions (kernel 3, padding 1): heatmap voxel v is centred on input voxel 4v.
        ax = (4 * torch.arange(n, dtype=torch.float32) - (self.grid - 1) / 2) * spacing_mm / scale_mm
        grid = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), dim=-1).reshape(-1, 3)
        self.lattice.copy_(grid)

    def forward(self, volume: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = self.stem(volume)
        s1 = self.stages[0](x)  # grid/4
        s2 = self.stages[1](s1)  # grid/8
        s3 = self.stages[2](s2)  # grid/16
        f = self.fc(s3)
        rot6d = self.head_rot(f).reshape(-1, N_BONES, 6)
        if self.joints_head == "heatmap":
            y = self.mix1(torch.cat([torch.relu(self.up1(s3)), s2], dim=1))
            logits = self.mix2(torch.cat([torch.relu(self.up2(y)), s1], dim=1))  # [B, 25, n, n, n]
            prob = torch.softmax(logits.flatten(2), dim=-1)  # [B, 25, n^3]
            joints = prob @ self.lattice  # [B, 25, 3]
        else:
            joints = self.head_joints(f).reshape(-1, N_JOINTS, 3)
        return rot6d, self.head_beta(f), self.head_trans(f), self.head_logits(f), joints


OUTPUT_NAMES = ("rot6d", "beta", "trans", "logits", "joints")
