"""The CPU kernels' instruction-set paths (cpu/kernels_<isa>.cpp: AVX-512, AVX2+FMA,
baseline, chosen at run time by cpu/bilateral_slice_cpu.cpp): every path this machine runs gives the same bits as every
other, forward and backward, through the private ops that name a path; the production op
takes the best one; and the build carries no CPU-specific flag."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bilateral_slice import _build_config, _extension

from .strategies import fixed_shape_cases, make_tensors, op_cases

pytestmark = pytest.mark.skipif(_extension.C is None, reason=f"no compiled extension: {_extension.UNAVAILABLE_REASON}")


def isas():
    return torch.ops.bilateral_slice._cpu_isas()


def _several_paths():
    """The comparisons need two paths: on a CPU with only the baseline they would compare
    it with itself."""
    if _extension.C is not None and len(isas()) < 2:
        pytest.skip(f"this CPU runs one instruction-set path only ({isas()}): nothing to compare it with")


def run(isa, grid, guide, inp, gout, case):
    ops = torch.ops.bilateral_slice
    args = (case["groups"], case["has_offset"], case["mode"])
    out = ops._forward_cpu_isa(grid, guide, inp, *args, isa)
    grads = ops._backward_cpu_isa(gout, grid, guide, inp, *args, [True, True, True], isa)
    return (out,) + tuple(grads)


def test_the_baseline_path_is_always_there_and_the_best_comes_first():
    found = isas()
    assert found[-1] == "baseline"
    assert set(found) <= {"avx512", "avx2", "baseline"}
    order = ["avx512", "avx2", "baseline"]
    assert found == sorted(found, key=order.index)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@settings(max_examples=25, deadline=None)
@given(case=st.one_of(op_cases(), fixed_shape_cases()))
def test_every_instruction_set_gives_the_same_bits(dtype, case):
    _several_paths()
    grid, guide, inp, gout = make_tensors(case, dtype)
    results = {isa: run(isa, grid, guide, inp, gout, case) for isa in isas()}
    for isa, got in results.items():
        for name, a, b in zip(("out", "grad_grid", "grad_guide", "grad_input"), got, results["baseline"]):
            assert torch.equal(a, b), f"{isa} and baseline differ in {name}"


def test_llt_sized_channels_take_the_same_bits_on_every_path():
    # 256 grid channels: the AVX-512 path's 16x16 block transposes and the wide blends.
    _several_paths()
    case = dict(B=1, groups=16, kin=4, kout=4, has_offset=False, mode="llt", GD=3, GH=8, GW=8, H=40, W=37,
                guide_range=(-0.2, 1.2), seed=3)
    grid, guide, inp, gout = make_tensors(case, torch.float32)
    results = [run(isa, grid, guide, inp, gout, case) for isa in isas()]
    for got in results[1:]:
        assert all(torch.equal(a, b) for a, b in zip(got, results[0]))


def test_production_uses_the_best_path():
    case = dict(B=1, groups=2, kin=3, kout=2, has_offset=True, mode="hdrnet", GD=4, GH=3, GW=5, H=17, W=21,
                guide_range=(0.0, 1.0), seed=1)
    grid, guide, inp, gout = make_tensors(case, torch.float64)
    best = run(isas()[0], grid, guide, inp, gout, case)
    out = torch.ops.bilateral_slice.forward(grid, guide, inp, 2, True, "hdrnet")
    assert torch.equal(out, best[0])


def test_an_unknown_instruction_set_is_refused():
    case = dict(B=1, groups=1, kin=1, kout=1, has_offset=False, mode="llt", GD=1, GH=1, GW=1, H=2, W=2,
                guide_range=(0.0, 1.0), seed=0)
    grid, guide, inp, gout = make_tensors(case, torch.float32)
    with pytest.raises(ValueError, match="instruction set 'avx9000' is not one this CPU runs"):
        torch.ops.bilateral_slice._forward_cpu_isa(grid, guide, inp, 1, False, "llt", "avx9000")


def test_the_build_names_no_cpu_unless_asked(monkeypatch):
    monkeypatch.delenv(_build_config.ENV_NATIVE_ARCH, raising=False)
    flags = _build_config.cxx_flags()
    assert not any(f.startswith(("-march", "-mtune", "-mavx", "-msse")) for f in flags)
    assert "-ffp-contract=off" in flags
    monkeypatch.setenv(_build_config.ENV_NATIVE_ARCH, "1")
    assert "-march=native" in _build_config.cxx_flags()


def test_cuda_builds_carry_ptx_of_the_newest_architecture(monkeypatch):
    monkeypatch.delenv(_build_config.ENV_CUDA_ARCHS, raising=False)
    flags = _build_config.nvcc_flags()
    newest = max(_build_config.CUDA_ARCHS, key=int)
    assert f"-gencode=arch=compute_{newest},code=compute_{newest}" in flags
    assert all(f"-gencode=arch=compute_{a},code=sm_{a}" in flags for a in _build_config.CUDA_ARCHS)
    monkeypatch.setenv(_build_config.ENV_CUDA_ARCHS, "80;90")
    assert _build_config.nvcc_flags()[-1] == "-gencode=arch=compute_90,code=compute_90"
    monkeypatch.setenv(_build_config.ENV_CUDA_ARCHS, "sm90")
    with pytest.raises(ValueError, match="BILATERAL_SLICE_CUDA_ARCHS"):
        _build_config.nvcc_flags()
