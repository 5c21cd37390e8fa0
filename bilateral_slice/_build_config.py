"""Build facts of the compiled extension: sources and compiler flags.

The one home of these facts. setup.py loads this file by path (no torch import
needed at that point) and .ci/compile_cuda_kernels.sh asks it for the nvcc flags.
"""

import os

CSRC = os.path.join("csrc", "bilateral_slice")

CPU_SOURCES = [
    os.path.join(CSRC, "ops.cpp"),
    os.path.join(CSRC, "autograd.cpp"),
    os.path.join(CSRC, "cpu", "bilateral_slice_cpu.cpp"),
]
# The torch-facing launcher (needs torch's CUDA headers) and the torch-free kernels.
CUDA_SOURCES = [
    os.path.join(CSRC, "cuda", "bilateral_slice_cuda.cpp"),
    os.path.join(CSRC, "cuda", "bilateral_slice_kernels.cu"),
]
# Torch-free kernel files: CI compiles these alone with nvcc to catch build errors.
CUDA_KERNEL_SOURCES = [os.path.join(CSRC, "cuda", "bilateral_slice_kernels.cu")]

# -ffp-contract=off: the same rounding in every target clone of the CPU kernels.
CXX_FLAGS = ["-O3", "-std=c++17", "-fopenmp", "-march=native"]
LINK_FLAGS = ["-fopenmp"]
# sm_90 (Hopper) first; the others keep the wheel usable on common older cards.
CUDA_ARCHS = ["80", "86", "89", "90"]
NVCC_FLAGS = ["-O3", "-std=c++17", "--expt-relaxed-constexpr", "-lineinfo"] + [
    f"-gencode=arch=compute_{a},code=sm_{a}" for a in CUDA_ARCHS
]
NVCC_CHECK_FLAGS = ["-O3", "-std=c++17", "--expt-relaxed-constexpr", "-arch=sm_90"]

# Environment switches read by setup.py.
ENV_SKIP_EXTENSION = "BILATERAL_SLICE_NO_EXTENSION"  # "1": pure-Python install
ENV_FORCE_CUDA = "BILATERAL_SLICE_FORCE_CUDA"  # "1": build CUDA, "0": never, unset: auto
ENV_CUDA_ARCHS = "BILATERAL_SLICE_CUDA_ARCHS"  # e.g. "90" or "80;90": overrides CUDA_ARCHS


def nvcc_flags(archs=None):
    """nvcc flags for the given compute capabilities (default: CUDA_ARCHS or the env switch)."""
    env = os.environ.get(ENV_CUDA_ARCHS)
    if archs is None:
        archs = env.replace(",", ";").split(";") if env else CUDA_ARCHS
    base = [f for f in NVCC_FLAGS if not f.startswith("-gencode")]
    return base + [f"-gencode=arch=compute_{a},code=sm_{a}" for a in archs if a]


if __name__ == "__main__":  # used by .ci/compile_cuda_kernels.sh
    import sys

    what = sys.argv[1] if len(sys.argv) > 1 else ""
    if what == "--nvcc-check-flags":
        print(" ".join(NVCC_CHECK_FLAGS))
    elif what == "--cuda-kernel-sources":
        print(" ".join(CUDA_KERNEL_SOURCES))
    else:
        sys.exit("usage: _build_config.py --nvcc-check-flags | --cuda-kernel-sources")
