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
    os.path.join(CSRC, "cpu", "kernels_avx512.cpp"),
    os.path.join(CSRC, "cpu", "kernels_avx2.cpp"),
    os.path.join(CSRC, "cpu", "kernels_baseline.cpp"),
    os.path.join("csrc", "bilagrid", "cpu", "bilagrid_cpu.cpp"),
]
# Torch-free kernel files: CI compiles these alone with nvcc to catch build errors.
CUDA_KERNEL_SOURCES = [
    os.path.join(CSRC, "cuda", "bilateral_slice_kernels.cu"),
    os.path.join("csrc", "bilagrid", "cuda", "bilagrid_kernels.cu"),
]
# The torch-facing launchers (need torch's CUDA headers): CI checks their syntax with g++.
CUDA_LAUNCHER_SOURCES = [
    os.path.join(CSRC, "cuda", "bilateral_slice_cuda.cpp"),
    os.path.join("csrc", "bilagrid", "cuda", "bilagrid_cuda.cpp"),
]
CUDA_SOURCES = CUDA_LAUNCHER_SOURCES + CUDA_KERNEL_SOURCES

# CPU: portable by default. The kernels are compiled for AVX-512, AVX2+FMA and baseline
# x86-64, one file each (cpu/kernels_<isa>.cpp, a #pragma GCC target region), and chosen at
# run time by cpu/bilateral_slice_cpu.cpp, so these flags name no CPU. -ffp-contract=off: no fused multiply-adds where the
# source has none, so that every instruction-set path rounds alike (the same bits).
CXX_FLAGS = ["-O3", "-std=c++17", "-fopenmp", "-ffp-contract=off"]
# BILATERAL_SLICE_NATIVE_ARCH=1 (local builds only): also -march=native, for the machine that
# builds it; such a build may not run on another CPU.
NATIVE_ARCH_FLAGS = ["-march=native"]
LINK_FLAGS = ["-fopenmp"]
# CUDA: SASS for each of these compute capabilities, and PTX of the newest, which the driver
# compiles for any newer card (Blackwell's sm_100 and sm_120 included) on first use.
CUDA_ARCHS = ["80", "86", "89", "90"]
NVCC_BASE_FLAGS = ["-O3", "-std=c++17", "--expt-relaxed-constexpr", "-lineinfo"]
# CI's compile check (no GPU there) builds what a build for these carries: SASS and PTX.
CHECK_CUDA_ARCHS = ["90"]

# Environment switches read by setup.py (README's build switch table).
ENV_SKIP_EXTENSION = "BILATERAL_SLICE_NO_EXTENSION"  # "1": pure-Python install
ENV_FORCE_CUDA = "BILATERAL_SLICE_FORCE_CUDA"  # "1": build CUDA, "0": never, unset: auto
ENV_CUDA_ARCHS = "BILATERAL_SLICE_CUDA_ARCHS"  # e.g. "90" or "80;90": overrides CUDA_ARCHS
ENV_NATIVE_ARCH = "BILATERAL_SLICE_NATIVE_ARCH"  # "1": -march=native (not portable)


def switch(name):
    """An on/off build switch: None when unset (or empty), else True for "1" and False for
    "0"; any other value is an error naming the variable (a typo must not build the other
    way silently)."""
    value = os.environ.get(name, "")
    if value == "":
        return None
    if value not in ("0", "1"):
        raise ValueError(f"{name}={value!r}: expected 1 (on) or 0 (off), or unset")
    return value == "1"


def cxx_flags():
    """C++ flags: the portable ones, plus -march=native where the switch asks for it."""
    return CXX_FLAGS + (NATIVE_ARCH_FLAGS if switch(ENV_NATIVE_ARCH) else [])


def cuda_archs():
    """The compute capabilities to build SASS for: the switch's, else CUDA_ARCHS."""
    env = os.environ.get(ENV_CUDA_ARCHS)
    archs = [a.strip() for a in env.replace(",", ";").split(";")] if env else CUDA_ARCHS
    archs = [a for a in archs if a]
    if not archs or not all(a.isdigit() for a in archs):
        raise ValueError(f"{ENV_CUDA_ARCHS}={env!r}: expected compute capabilities such as 90 or 80;90")
    return archs


def nvcc_flags(archs=None):
    """nvcc flags: SASS for each compute capability, PTX for the newest of them."""
    archs = cuda_archs() if archs is None else archs
    newest = max(archs, key=int)
    return NVCC_BASE_FLAGS + [f"-gencode=arch=compute_{a},code=sm_{a}" for a in archs] + [
        f"-gencode=arch=compute_{newest},code=compute_{newest}"
    ]


if __name__ == "__main__":  # used by .ci/compile_cuda_kernels.sh
    import sys

    what = sys.argv[1] if len(sys.argv) > 1 else ""
    if what == "--nvcc-flags":
        print(" ".join(nvcc_flags()))
    elif what == "--nvcc-check-flags":
        print(" ".join(nvcc_flags(CHECK_CUDA_ARCHS)))
    elif what == "--cuda-kernel-sources":
        print(" ".join(CUDA_KERNEL_SOURCES))
    elif what == "--cuda-launcher-sources":
        print(" ".join(CUDA_LAUNCHER_SOURCES))
    else:
        sys.exit("usage: _build_config.py --nvcc-flags | --nvcc-check-flags | --cuda-kernel-sources | "
                 "--cuda-launcher-sources")
