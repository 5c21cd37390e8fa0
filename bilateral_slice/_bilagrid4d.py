"""lib_bilagrid's low-rank 4-D bilateral grid for per-point colours ("bilateral guided
finishing"): BilateralGridCP4D and slice4d, with lib_bilagrid's parameters, buffers
(state_dicts load both ways) and results. Re-exported by bilateral_slice.bilagrid.

The grid of 3x4 affine coefficients over (x, y, z, guide) is held as a rank-R CP
decomposition: fac_0 (12, R) mixes R products of four 1-D factors (1, R, size, 1), each
the learnt residual fac_i plus the decomposition's fac_i_init, sampled with linear
interpolation and border clamping (grid_sample, align_corners=True) at xyz / bound and the
guide in [-1, 1]. Its initial factors are tensorly's parafac of the identity grid plus
noise, as lib_bilagrid's: tensorly is needed to build one (pip install tensorly), not to
load or run it.
"""

import torch
import torch.nn.functional as F
from torch import nn

from ._bilagrid_common import color_affine_transform, total_variation_loss
from ._bilagrid_reference import GRAY

IDENTITY = (1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0)  # row-major 3x4, column 3 the offset


class _ScaledTanh(nn.Module):
    """tanh(scaler * x): the learnt guide's last layer (lib_bilagrid's name and attribute)."""

    def __init__(self, s=2.0):
        super().__init__()
        self.scaler = s

    def forward(self, x):
        return torch.tanh(self.scaler * x)


def _parafac(tensor, rank):
    try:
        import tensorly
        from tensorly.decomposition import parafac
    except ImportError as err:
        raise ImportError("BilateralGridCP4D: its initial CP factors are tensorly's parafac, as lib_bilagrid's; "
                          "pip install tensorly") from err
    with tensorly.backend_context("pytorch"):
        return parafac(tensor, rank=rank)[1]


class BilateralGridCP4D(nn.Module):
    """lib_bilagrid's BilateralGridCP4D: a rank-`rank` CP grid of grid_X x grid_Y x grid_Z x
    grid_W cells; the guide is a learnt MLP of rgb (learn_gray) or BT.601 gray in [-1, 1]."""

    def __init__(self, grid_X=16, grid_Y=16, grid_Z=16, grid_W=8, rank=5, learn_gray=True, gray_mlp_width=8,
                 gray_mlp_depth=2, init_noise_scale=1e-6, bound=2.0):
        super().__init__()
        for name, value in (("grid_X", grid_X), ("grid_Y", grid_Y), ("grid_Z", grid_Z), ("grid_W", grid_W),
                            ("rank", rank), ("gray_mlp_width", gray_mlp_width), ("gray_mlp_depth", gray_mlp_depth)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"BilateralGridCP4D: {name} must be a positive int, got {value!r}")
        self.grid_X, self.grid_Y, self.grid_Z, self.grid_W = grid_X, grid_Y, grid_Z, grid_W
        self.rank, self.learn_gray = rank, learn_gray
        self.gray_mlp_width, self.gray_mlp_depth = gray_mlp_width, gray_mlp_depth
        self.init_noise_scale, self.bound = init_noise_scale, bound
        self._init_factors()
        if learn_gray:
            layers = [nn.Linear(3, gray_mlp_width)]
            for layer in range(1, gray_mlp_depth):
                layers += [nn.ReLU(inplace=True),
                           nn.Linear(gray_mlp_width, gray_mlp_width if layer < gray_mlp_depth - 1 else 1)]
            self.rgb2gray = nn.Sequential(*layers, _ScaledTanh(2.0))
        else:
            self.register_buffer("rgb2gray_weight", torch.tensor([list(GRAY)]))
            self.rgb2gray = self._bt601_gray  # a bound method, not a lambda: the module pickles

    def _bt601_gray(self, rgb):
        return (rgb @ self.rgb2gray_weight.T) * 2.0 - 1.0

    def _init_factors(self):
        # The random stream as lib_bilagrid's: the noise, then fac_0's Linear initialisation
        # (its weight then replaced by the decomposition's), then the guide's MLP.
        # The identity (12, W, Z, Y, X) as a permuted view of a cell-major tensor, as theirs:
        # randn_like follows its strides, so the same seed gives the same noise per cell.
        sizes = (self.grid_W, self.grid_Z, self.grid_Y, self.grid_X)
        identity = torch.tensor(IDENTITY).expand(*sizes, 12).contiguous().permute(4, 0, 1, 2, 3)
        noisy = torch.randn_like(identity) * self.init_noise_scale + identity
        facs = _parafac(noisy, self.rank)
        self.num_facs = len(facs)
        self.fac_0 = nn.Linear(facs[0].shape[0], facs[0].shape[1], bias=False)
        self.fac_0.weight = nn.Parameter(facs[0])  # (12, rank): maps the rank products to 12 coefficients
        for i in range(1, self.num_facs):
            fac = facs[i].T.reshape(1, self.rank, -1, 1)  # (1, rank, size, 1)
            self.register_buffer(f"fac_{i}_init", fac)
            self.register_parameter(f"fac_{i}", nn.Parameter(torch.zeros_like(fac)))

    def tv_loss(self):
        """The total variation of the learnt residual factors fac_1..., summed."""
        return sum(total_variation_loss(self.get_parameter(f"fac_{i}")) for i in range(1, self.num_facs))

    def forward(self, xyz, rgb):
        """The affine matrices (..., 3, 4) at points xyz (..., 3) with colours rgb (..., 3)."""
        if xyz.shape[-1] != 3 or rgb.shape[-1] != 3 or xyz.shape[:-1] != rgb.shape[:-1]:
            raise ValueError(f"BilateralGridCP4D: xyz and rgb must be (..., 3) of one shape, got {tuple(xyz.shape)} "
                             f"and {tuple(rgb.shape)}")
        lead = xyz.shape[:-1]
        coords = torch.cat([xyz.reshape(-1, 3) / self.bound, self.rgb2gray(rgb.reshape(-1, 3))], -1)  # (n, 4)
        coef = 1.0
        for i in range(1, self.num_facs):
            fac = self.get_parameter(f"fac_{i}") + self.get_buffer(f"fac_{i}_init")  # (1, rank, size, 1)
            # A 1-D sample along the factor's axis: grid_sample's x on the width-1 axis is 0.
            where = torch.stack([torch.zeros_like(coords[:, i - 1]), coords[:, i - 1]], -1).view(1, 1, -1, 2)
            coef = coef * F.grid_sample(fac, where, align_corners=True, padding_mode="border")  # (1, rank, 1, n)
        mats = self.fac_0(coef[0, :, 0].T)  # (n, 12)
        return mats.reshape(*lead, 3, 4)


def slice4d(bil_grid4d, xyz, rgb):
    """lib_bilagrid's slice4d: {"rgb": (..., 3), "rgb_affine_mats": (..., 3, 4)} at xyz (..., 3)."""
    mats = bil_grid4d(xyz, rgb)
    return {"rgb": color_affine_transform(mats, rgb), "rgb_affine_mats": mats}
