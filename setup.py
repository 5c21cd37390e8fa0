"""Builds bilateral_slice's compiled extension (bilateral_slice._C).

C++ always; CUDA when a CUDA toolkit and a CUDA build of torch are present.
Switches (see bilateral_slice/_build_config.py and README's build switch table):
  BILATERAL_SLICE_NO_EXTENSION=1   install the pure-Python package only
  BILATERAL_SLICE_FORCE_CUDA=1|0   force the CUDA sources on or off
  BILATERAL_SLICE_CUDA_ARCHS=90    compute capabilities to build SASS for (PTX of the newest)
  BILATERAL_SLICE_NATIVE_ARCH=1    also -march=native (local builds; not portable)
Install with `pip install --no-build-isolation .` so that pip builds against the
torch you have instead of pulling another one into an isolated build environment.
"""

import importlib.util
import os
import sys

from setuptools import setup

HERE = os.path.dirname(os.path.abspath(__file__))


def load_build_config():
    path = os.path.join(HERE, "bilateral_slice", "_build_config.py")
    spec = importlib.util.spec_from_file_location("_bilateral_slice_build_config", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def extensions(cfg):
    if cfg.switch(cfg.ENV_SKIP_EXTENSION):
        print("bilateral_slice: skipping the compiled extension", file=sys.stderr)
        return [], {}
    try:
        import torch
        from torch.utils import cpp_extension
    except ImportError:
        print(
            "bilateral_slice: torch is not importable in this build environment, so the "
            "compiled extension is skipped. Install torch first and build with "
            "`pip install --no-build-isolation .`",
            file=sys.stderr,
        )
        return [], {}
    force = cfg.switch(cfg.ENV_FORCE_CUDA)
    cuda_possible = cpp_extension.CUDA_HOME is not None and torch.version.cuda is not None
    with_cuda = cuda_possible if force is None else force
    if with_cuda and not cuda_possible:
        raise RuntimeError(
            f"{cfg.ENV_FORCE_CUDA}=1 but CUDA cannot be built here: CUDA_HOME="
            f"{cpp_extension.CUDA_HOME}, torch.version.cuda={torch.version.cuda}"
        )
    macros = [("BILATERAL_SLICE_TORCH_VERSION", f'"{torch.__version__}"')]
    if with_cuda:
        macros.append(("BILATERAL_SLICE_WITH_CUDA", None))
    kwargs = dict(
        name="bilateral_slice._C",
        sources=cfg.CPU_SOURCES + (cfg.CUDA_SOURCES if with_cuda else []),
        define_macros=macros,
        extra_compile_args={"cxx": cfg.cxx_flags(), "nvcc": cfg.nvcc_flags() if with_cuda else []},
        extra_link_args=cfg.LINK_FLAGS,
    )
    ext = (cpp_extension.CUDAExtension if with_cuda else cpp_extension.CppExtension)(**kwargs)
    print(f"bilateral_slice: building the extension {'with' if with_cuda else 'without'} CUDA",
          file=sys.stderr)
    return [ext], {"build_ext": cpp_extension.BuildExtension.with_options(use_ninja=True)}


try:
    ext_modules, cmdclass = extensions(load_build_config())
except ValueError as e:  # a build switch's value: one line, no traceback
    sys.exit(f"bilateral_slice: {e}")
setup(ext_modules=ext_modules, cmdclass=cmdclass)
