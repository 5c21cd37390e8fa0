"""The reference against a literal loop transcription of the contract, and against
grid_sample for hdrnet mode (the equivalence the contract states)."""

import torch
import torch.nn.functional as F
from hypothesis import given, settings

from bilateral_slice.reference import bilateral_slice_apply_reference

from .naive import bilateral_slice_apply_naive
from .strategies import make_tensors, op_cases


@settings(max_examples=30, deadline=None)
@given(op_cases(max_hw=7, max_cell=4, max_k=3))
def test_reference_matches_naive_transcription(case):
    grid, guide, inp, _ = make_tensors(case)
    out = bilateral_slice_apply_reference(grid, guide, inp, case["groups"], case["has_offset"],
                                          case["mode"])
    naive = torch.tensor(bilateral_slice_apply_naive(grid.tolist(), guide.tolist(), inp.tolist(),
                                                     case["groups"], case["has_offset"],
                                                     case["mode"]), dtype=torch.float64)
    torch.testing.assert_close(out, naive, rtol=1e-12, atol=1e-12)


def test_hdrnet_mode_is_grid_sample_with_border_padding():
    torch.manual_seed(0)
    B, H, W = 2, 11, 13
    grid = torch.randn(B, 12, 8, 5, 6, dtype=torch.float64)
    guide = torch.rand(B, H, W, dtype=torch.float64) * 1.4 - 0.2
    inp = torch.randn(B, 3, H, W, dtype=torch.float64)
    xs = (torch.arange(W, dtype=torch.float64) + 0.5) * 2 / W - 1
    ys = (torch.arange(H, dtype=torch.float64) + 0.5) * 2 / H - 1
    coords = torch.stack([xs.expand(B, H, W), ys[:, None].expand(B, H, W), 2 * guide - 1], -1)
    coef = F.grid_sample(grid, coords[:, None], mode="bilinear", padding_mode="border",
                         align_corners=False)[:, :, 0].reshape(B, 3, 4, H, W)
    expected = (coef[:, :, :3] * inp[:, None]).sum(2) + coef[:, :, 3]
    out = bilateral_slice_apply_reference(grid, guide, inp, 1, True, "hdrnet")
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)


def test_llt_mode_is_zero_above_the_last_bin():
    # z = guide*GD: at guide = 1 every depth tap lies outside the bins 0..GD-1.
    grid = torch.randn(1, 2, 3, 2, 2, dtype=torch.float64)
    inp = torch.randn(1, 2, 4, 4, dtype=torch.float64)
    out = bilateral_slice_apply_reference(grid, torch.ones(1, 4, 4, dtype=torch.float64), inp,
                                          mode="llt")
    assert out.abs().max() == 0


def test_pixel_oracle_matches_reference():
    # The oracle the large-input CUDA test relies on.
    from .naive import slice_apply_at_pixels

    torch.manual_seed(1)
    for mode, off in (("llt", False), ("hdrnet", True)):
        grid = torch.randn(2, 4 * 3 * (2 + off), 3, 5, 4, dtype=torch.float64)
        guide = torch.rand(2, 13, 11, dtype=torch.float64) * 1.4 - 0.2
        inp = torch.randn(2, 8, 13, 11, dtype=torch.float64)
        ref = bilateral_slice_apply_reference(grid, guide, inp, 4, off, mode)
        b, y, x = torch.tensor([0, 1, 1]), torch.tensor([0, 12, 6]), torch.tensor([10, 0, 5])
        out, _ = slice_apply_at_pixels(grid, guide, inp, 4, off, mode, b, y, x)
        torch.testing.assert_close(out, ref[b, :, y, x])
