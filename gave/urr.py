"""UR&R's baseline encoders (RGB and RGB-D) in pure PyTorch."""

import torch
import torch.nn.functional as F
from torch import nn


class BasicBlock(nn.Module):
    """ResNet-18's block: conv-BN-ReLU-conv-BN plus the identity, then ReLU."""

    def __init__(self, ch):
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + x)


class URREncoder(nn.Module):
    """Conv3x3 -> BN -> ReLU, two stages of two BasicBlocks (64 channels), Conv1x1 -> BN.

    forward(rgb, depth): depth is used only by the RGB-D variant (rgbd=True), which takes
    it as a fourth input channel. share_stages=True applies the first stage twice, as
    UR&R's released code does."""

    def __init__(self, rgbd=False, share_stages=False, feat_dim=64, out_dim=32):
        super().__init__()
        self.rgbd = rgbd
        self.inconv = nn.Sequential(nn.Conv2d(4 if rgbd else 3, feat_dim, 3, padding=1, bias=False),
                                    nn.BatchNorm2d(feat_dim), nn.ReLU())
        self.stage1 = nn.Sequential(BasicBlock(feat_dim), BasicBlock(feat_dim))
        self.stage2 = self.stage1 if share_stages else nn.Sequential(BasicBlock(feat_dim), BasicBlock(feat_dim))
        self.outconv = nn.Sequential(nn.Conv2d(feat_dim, out_dim, 1, bias=False), nn.BatchNorm2d(out_dim))

    def forward(self, rgb, depth=None):
        if self.rgbd:
            if depth is None:
                raise ValueError("URREncoder(rgbd=True): forward needs the depth map")
            rgb = torch.cat([rgb, depth], 1)
        return self.outconv(self.stage2(self.stage1(self.inconv(rgb))))
