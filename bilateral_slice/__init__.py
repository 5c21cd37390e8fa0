"""bilateral_slice: fused bilateral-grid slice-and-apply for PyTorch.

    from bilateral_slice import bilateral_slice_apply, BilateralSliceApply, available_backends

The exact semantics are in docs/semantics.md.
"""

from ._backends import BACKENDS, BackendUnavailableError, available_backends
from .functional import bilateral_slice_apply
from .modules import BilateralSliceApply
from .reference import bilateral_slice_apply_reference

__all__ = [
    "BACKENDS",
    "BackendUnavailableError",
    "BilateralSliceApply",
    "available_backends",
    "bilateral_slice_apply",
    "bilateral_slice_apply_reference",
]
__version__ = "0.1.0"
