"""The GAVE feature extractor: a visual branch fused with a geometric branch by
multi-scale Local Linear Transformations (LLT), each an LLT = identity + a per-pixel
grouped linear map sliced from a bilateral grid predicted from depth.

Fusions besides "llt": "llt_no_guidance" (grid sliced without the guidance map),
"affine" (an offset per group), "concat" (RGB-D at the input, no LLT), "none" (visual
branch only), "mhca" (linear multi-head cross-attention from visual pixels to geometric
tokens), for the paper's ablations.

Module names follow the authors' released code (inconv, gconv, layer1.., dconv, dlayer1..,
outconv), so that their checkpoints load by name (gave/checkpoint.py). Defaults are the
released code's: n_grid=3 depth bins, n_group=16 groups of 4 channels, two scales.
"""

import torch
import torch.nn.functional as F
from torch import nn

from bilateral_slice import bilateral_slice_apply

FUSIONS = ("llt", "llt_no_guidance", "affine", "concat", "none", "mhca")
DILATIONS = (1, 2, 4)


class ConvBN(nn.Module):
    """Conv (no bias) then BatchNorm: the released code's inconv and outconv."""

    def __init__(self, cin, cout, k, relu):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, padding=k // 2, bias=False)
        self.bn = nn.BatchNorm2d(cout)
        self.relu = relu

    def forward(self, x):
        x = self.bn(self.conv(x))
        return F.relu(x) if self.relu else x


class MaxPool3x3(nn.Module):
    """nn.MaxPool2d(3, stride=1, padding=1). Without autograd on a CPU, the same values from
    two separable passes of elementwise maxima, about 5x faster than max_pool2d's NCHW CPU
    kernel (30% of the encoder's time in evaluation). With autograd, max_pool2d itself,
    whose gradient goes to the first maximum of each window."""

    def forward(self, x):
        if x.device.type != "cpu" or (torch.is_grad_enabled() and x.requires_grad):
            return F.max_pool2d(x, 3, stride=1, padding=1)
        return _max_of_three(_max_of_three(x, -1), -2)


def _max_of_three(x, dim):
    """Each value's maximum with its neighbours along dim (the edges with one neighbour)."""
    n = x.shape[dim]
    out = x.clone()
    out.narrow(dim, 1, n - 1).copy_(torch.maximum(out.narrow(dim, 1, n - 1), x.narrow(dim, 0, n - 1)))
    out.narrow(dim, 0, n - 1).copy_(torch.maximum(out.narrow(dim, 0, n - 1), x.narrow(dim, 1, n - 1)))
    return out


def visual_block(ch, dilation):
    return nn.Sequential(
        nn.Conv2d(ch, ch, 3, padding=dilation, dilation=dilation),
        nn.BatchNorm2d(ch, affine=False),
        nn.ReLU(),
        nn.Conv2d(ch, ch, 3, padding=dilation, dilation=dilation),
        MaxPool3x3(),
    )


class LinearCrossAttention(nn.Module):
    """Multi-head cross-attention from visual pixels (queries) to geometric tokens (keys
    and values) with the linear attention of Katharopoulos et al. (2020): feature map
    elu(x) + 1, cost linear in the number of pixels and tokens. Returns v + attention."""

    def __init__(self, ch, heads=8):
        super().__init__()
        if ch % heads:
            raise ValueError(f"LinearCrossAttention: heads={heads} must divide {ch} channels")
        self.heads = heads
        self.q, self.k, self.v, self.o = (nn.Conv2d(ch, ch, 1) for _ in range(4))

    def forward(self, x, context):
        B, C, H, W = x.shape
        split = lambda t: t.flatten(2).reshape(B, self.heads, C // self.heads, -1)  # noqa: E731
        q = F.elu(split(self.q(x))) + 1  # (B, h, d, HW)
        k = F.elu(split(self.k(context))) + 1  # (B, h, d, hw)
        v = split(self.v(context))
        kv = torch.einsum("bhdn,bhen->bhde", k, v)  # sum over tokens of k v^T
        norm = torch.einsum("bhdn,bhd->bhn", q, k.sum(-1)).clamp_min(1e-6)
        out = torch.einsum("bhdn,bhde->bhen", q, kv) / norm[:, :, None]
        return x + self.o(out.reshape(B, C, H, W))


def released_grid_layout(bk, n_grid, n_group, kin, K, kout):
    """Geometric features (B, n_grid*Cg, h, w) in the released channel order
    (bin, o, i, group), bin-major, to bilateral_slice's grid (B, Cg, n_grid, h, w) with
    contiguous groups: coefficient (g*kout + o)*K + i."""
    B, _, h, w = bk.shape
    grid = bk.reshape(B, n_grid, kout, K, n_group, h, w).permute(0, 4, 2, 3, 1, 5, 6)
    return grid.reshape(B, n_group * kout * K, n_grid, h, w)


class GAVEEncoder(nn.Module):
    """features = outconv(mean over scales k of LLT(V_k, B_k)), (B, 32, H, W).

    forward(rgb (B,3,H,W) in [-1,1], depth (B,1,H,W) preprocessed by preprocess_depth);
    H and W divisible by 8.
    """

    def __init__(self, n_grid=3, n_group=16, scales=2, fusion="llt", feat_dim=64, out_dim=32,
                 backend="auto"):
        super().__init__()
        if fusion not in FUSIONS:
            raise ValueError(f"GAVEEncoder: fusion must be one of {FUSIONS}, got {fusion!r}")
        for name, value in (("n_grid", n_grid), ("n_group", n_group), ("feat_dim", feat_dim), ("out_dim", out_dim)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"GAVEEncoder: {name} must be a whole number >= 1, got {value!r}")
        if isinstance(scales, bool) or not isinstance(scales, int) or not 1 <= scales <= len(DILATIONS):
            raise ValueError(f"GAVEEncoder: scales must be 1..{len(DILATIONS)}, got {scales!r}")
        if feat_dim % n_group:
            raise ValueError(f"GAVEEncoder: n_group={n_group} must divide feat_dim={feat_dim}")
        self.fusion, self.scales, self.backend = fusion, scales, backend
        self.n_group = n_group
        self.n_grid = 1 if fusion == "llt_no_guidance" else n_grid
        self.kin = self.kout = feat_dim // n_group
        self.K = self.kin + int(fusion == "affine")
        cg = n_group * self.kout * self.K
        self.inconv = ConvBN(4 if fusion == "concat" else 3, feat_dim, 3, relu=True)
        for k in range(scales):
            setattr(self, f"layer{k + 1}", visual_block(feat_dim, DILATIONS[k]))
        self.outconv = ConvBN(feat_dim, out_dim, 1, relu=False)
        self.has_llt = fusion in ("llt", "llt_no_guidance", "affine")
        self.has_geometry = self.has_llt or fusion == "mhca"
        if self.has_geometry:
            width = self.n_grid * cg if self.has_llt else feat_dim
            if self.has_llt and fusion != "llt_no_guidance":
                self.gconv = nn.Sequential(nn.Conv2d(1, 3, 3, padding=1), nn.BatchNorm2d(3, affine=False),
                                           nn.ReLU(), nn.Conv2d(3, 1, 3, padding=1))
            self.dconv = nn.Sequential(
                nn.Conv2d(1, 32, 3, stride=2, padding=1), nn.BatchNorm2d(32, affine=False), nn.ReLU(),
                nn.Conv2d(32, 256, 3, stride=2, padding=1), nn.BatchNorm2d(256, affine=False), nn.ReLU(),
                nn.Conv2d(256, width, 3, stride=2, padding=1))
            for k in range(scales):
                setattr(self, f"dlayer{k + 1}", nn.Sequential(nn.BatchNorm2d(width, affine=False), nn.ReLU(),
                                                              nn.Conv2d(width, width, 1)))
            if fusion == "mhca":
                for k in range(scales):
                    setattr(self, f"attention{k + 1}", LinearCrossAttention(feat_dim))
        if self.has_llt:
            # Released layout: group g holds visual channels g, g+n_group, ...; its output
            # o goes to channel o*n_group + g. bilateral_slice wants contiguous groups.
            order = torch.arange(feat_dim).reshape(self.kin, n_group).t().reshape(-1)
            self.register_buffer("to_groups", order, persistent=False)
            self.register_buffer("from_groups", torch.argsort(order), persistent=False)

    def guidance(self, depth):
        """G (B, H, W) in (0, 1); constant 0 (pure spatial upsampling) without guidance."""
        if self.fusion == "llt_no_guidance":
            return depth.new_zeros(depth.shape[0], depth.shape[2], depth.shape[3])
        return torch.sigmoid(self.gconv(depth))[:, 0]

    def llt(self, v, bk, guide):
        grid = released_grid_layout(torch.sigmoid(bk), self.n_grid, self.n_group, self.kin, self.K,
                                    self.kout)
        vg = v.index_select(1, self.to_groups)
        out = bilateral_slice_apply(grid, guide, vg, self.n_group, self.fusion == "affine", "llt",
                                    self.backend)
        return v + out.index_select(1, self.from_groups)

    def forward(self, rgb, depth):
        if rgb.dim() != 4 or rgb.shape[1] != 3:
            raise ValueError(f"GAVEEncoder: rgb must be (B, 3, H, W), got {tuple(rgb.shape)}")
        if depth.shape != (rgb.shape[0], 1, *rgb.shape[2:]):
            raise ValueError(f"GAVEEncoder: depth must be (B, 1, H, W) = ({rgb.shape[0]}, 1, "
                             f"{rgb.shape[2]}, {rgb.shape[3]}), got {tuple(depth.shape)}")
        if rgb.shape[2] % 8 or rgb.shape[3] % 8:
            raise ValueError(f"GAVEEncoder: H and W must be divisible by 8, got {tuple(rgb.shape[2:])}")
        v = self.inconv(torch.cat([rgb, depth], 1) if self.fusion == "concat" else rgb)
        if self.has_geometry:
            b = self.dconv(depth)
        if self.has_llt:
            guide = self.guidance(depth)
        fused = 0
        for k in range(self.scales):
            v = getattr(self, f"layer{k + 1}")(v)
            if self.has_geometry:
                b = getattr(self, f"dlayer{k + 1}")(b)
            if self.has_llt:
                fused = fused + self.llt(v, b, guide)
            elif self.fusion == "mhca":
                fused = fused + getattr(self, f"attention{k + 1}")(v, b)
            else:
                fused = fused + v
        return self.outconv(fused / self.scales)
