"""Every fused backend agrees with the reference on hypothesis-drawn inputs."""

import pytest
import torch
from hypothesis import HealthCheck, given, settings

from .conftest import FUSED, WARP
from .helpers import assert_matches_reference
from .strategies import op_cases

SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.mark.parametrize("backend, device", FUSED)
@SETTINGS
@given(case=op_cases())
def test_float64_matches_reference(backend, device, case):
    assert_matches_reference(backend, device, case, torch.float64, tol=1e-12)


@pytest.mark.parametrize("backend, device", FUSED)
@SETTINGS
@given(case=op_cases())
def test_float32_matches_reference(backend, device, case):
    assert_matches_reference(backend, device, case, torch.float32, tol=2e-5)


# Deeper grids than the drawn ones (GD <= 8): the CUDA grid gradient sums at most 8 depth
# bins in registers per pass over the pixels, so these take two passes (9: the second
# partial; 16: both full) and three (17).
@pytest.mark.parametrize("backend, device", FUSED)
@pytest.mark.parametrize("GD, mode", [(9, "llt"), (17, "hdrnet"), (16, "llt")])
def test_deep_grids_match_reference(backend, device, GD, mode):
    case = dict(B=2, groups=2, kin=2, kout=2, has_offset=True, mode=mode, GD=GD, GH=3, GW=4,
                H=13, W=17, guide_range=(-0.2, 1.2), seed=GD)
    assert_matches_reference(backend, device, case, torch.float64, tol=1e-12)


# The Warp grid gradient splits each cell's footprint into row ranges ("parts") summed
# afterwards where a GPU would otherwise get too few threads; the CPU takes one part, so
# the split is forced here to test it on every device.
@pytest.mark.parametrize("backend, device", WARP)
@pytest.mark.parametrize("parts", [2, 3, 40])
def test_warp_grid_gradient_in_row_parts_matches_reference(backend, device, parts, monkeypatch):
    from bilateral_slice import _warp_kernels

    monkeypatch.setattr(_warp_kernels, "_grid_grad_parts", lambda *args: parts)
    case = dict(B=2, groups=2, kin=2, kout=2, has_offset=True, mode="hdrnet", GD=3, GH=3, GW=4,
                H=29, W=17, guide_range=(-0.2, 1.2), seed=parts)
    assert_matches_reference(backend, device, case, torch.float64, tol=1e-12)


# The Warp forward splits the groups into chunks of threads on a GPU where pixels alone
# give too few; the CPU takes one chunk, so the split is forced here. Three groups in
# chunks of two leave a short last one.
@pytest.mark.parametrize("backend, device", WARP)
@pytest.mark.parametrize("groups_per_chunk", [1, 2])
def test_warp_forward_in_group_chunks_matches_reference(backend, device, groups_per_chunk,
                                                        monkeypatch):
    from bilateral_slice import _warp_kernels

    monkeypatch.setattr(_warp_kernels, "_groups_per_chunk", lambda *args: groups_per_chunk)
    case = dict(B=2, groups=3, kin=2, kout=3, has_offset=True, mode="llt", GD=3, GH=3, GW=4,
                H=11, W=9, guide_range=(-0.2, 1.2), seed=groups_per_chunk)
    assert_matches_reference(backend, device, case, torch.float64, tol=1e-12)
