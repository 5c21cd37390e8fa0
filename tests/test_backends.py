"""Backend discovery and the meaning of "auto"."""

import pytest
import torch

from bilateral_slice import BackendUnavailableError, available_backends, bilateral_slice_apply
from bilateral_slice import _backends, _extension


def test_reference_is_always_available():
    assert "reference" in available_backends("cpu")
    assert available_backends("cpu")[-1] == "reference"


def test_auto_picks_the_first_available(monkeypatch):
    monkeypatch.delenv(_backends.ENV_BACKEND, raising=False)
    expected = available_backends("cpu", torch.float32)[0]
    assert _backends.resolve_backend("auto", torch.device("cpu"), torch.float32) == expected


def test_environment_decides_auto_but_not_an_explicit_choice(monkeypatch):
    monkeypatch.setenv(_backends.ENV_BACKEND, "reference")
    assert _backends.resolve_backend("auto", torch.device("cpu")) == "reference"
    if _extension.C is not None:
        assert _backends.resolve_backend("native", torch.device("cpu")) == "native"


def test_native_without_cuda_build_says_why():
    if _extension.C is not None and _extension.HAS_CUDA:
        pytest.skip("this build has CUDA")
    reason = _backends.unavailable_reason("native", "cuda")
    assert reason and ("without CUDA" in reason or "not built" in reason)


def test_missing_warp_says_how_to_install(monkeypatch):
    monkeypatch.setattr(_backends, "WARP_INSTALLED", False)
    reason = _backends.unavailable_reason("warp", "cpu")
    assert "pip install warp-lang" in reason
    with pytest.raises(BackendUnavailableError, match="pip install warp-lang"):
        bilateral_slice_apply(torch.randn(1, 2, 1, 1, 1), torch.rand(1, 2, 2),
                              torch.randn(1, 1, 2, 2), has_offset=True, backend="warp")


def test_extension_built_for_this_torch():
    if _extension.C is None:
        pytest.skip(_extension.UNAVAILABLE_REASON)
    assert _extension.C.torch_version == torch.__version__


def test_missing_extension_falls_back_with_a_warning():
    # As after an install without a compiler: importing works, native is unavailable
    # with its reason, "auto" runs on another backend.
    import subprocess
    import sys

    code = (
        "import sys, warnings; sys.modules['bilateral_slice._C'] = None\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    import bilateral_slice as b\n"
        "assert any('not built' in str(x.message) for x in w), [str(x.message) for x in w]\n"
        "assert 'native' not in b.available_backends('cpu')\n"
        "import torch\n"
        "out = b.bilateral_slice_apply(torch.randn(1, 4, 2, 2, 2), torch.rand(1, 5, 5), torch.randn(1, 2, 5, 5))\n"
        "print(out.shape)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "torch.Size([1, 2, 5, 5])" in result.stdout


def test_extension_built_for_another_torch_asks_for_a_rebuild(monkeypatch):
    import sys
    import types

    fake = types.ModuleType("bilateral_slice._C")
    fake.torch_version, fake.with_cuda = "0.0.1", 0
    monkeypatch.setitem(sys.modules, "bilateral_slice._C", fake)
    with pytest.raises(ImportError, match="built against torch 0.0.1.*rebuild"):
        _extension._load()
