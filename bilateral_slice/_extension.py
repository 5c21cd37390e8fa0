"""Loads the compiled extension (bilateral_slice._C) once and says why when it can't."""

import importlib
import warnings

import torch

REBUILD = "pip install --no-build-isolation --force-reinstall --no-deps ."


def _load():
    try:
        module = importlib.import_module("bilateral_slice._C")
    except ModuleNotFoundError:
        return None, (
            "the compiled extension is not built (installed without a compiler, or with "
            "BILATERAL_SLICE_NO_EXTENSION=1); build it with `" + REBUILD + "` from a clone"
        )
    except ImportError as err:
        # An undefined symbol here almost always means a build against another torch.
        raise ImportError(
            f"bilateral_slice's compiled extension failed to load ({err}). It was probably "
            f"built against another torch than the installed {torch.__version__}: rebuild it "
            f"with `{REBUILD}` from a clone."
        ) from err
    if module.torch_version != torch.__version__:
        raise ImportError(
            f"bilateral_slice's compiled extension was built against torch "
            f"{module.torch_version}, but torch {torch.__version__} is installed: rebuild it "
            f"with `{REBUILD}` from a clone."
        )
    return module, None


C, UNAVAILABLE_REASON = _load()
if C is None:
    warnings.warn(f"bilateral_slice: {UNAVAILABLE_REASON}; using the warp or reference backend.",
                  stacklevel=2)

HAS_CUDA = bool(C is not None and C.with_cuda)
