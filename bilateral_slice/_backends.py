"""Which backends can run where, and what "auto" means."""

import importlib.util
import os

import torch

from . import _extension, _measured

BACKENDS = ("native", "warp", "reference")
AUTO_ORDER = ("native", "warp", "reference")
ENV_BACKEND = "BILATERAL_SLICE_BACKEND"

NATIVE_CPU_DTYPES = (torch.float32, torch.float64)
BILAGRID_NATIVE_CPU_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)
NATIVE_CUDA_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)
WARP_DTYPES = (torch.float32, torch.float64)
BILAGRID_CUDA_DTYPES = (torch.float32, torch.float64)  # bilagrid_slice's native CUDA kernels


# Probed once at import: the probes must not run inside torch.compile's tracing.
WARP_INSTALLED = importlib.util.find_spec("warp") is not None


class BackendUnavailableError(RuntimeError):
    """The requested backend cannot run here; the message says why and how to get it."""


def unavailable_reason(backend, device, dtype=None):
    """None when `backend` can run on `device` (and `dtype`); else the reason why not."""
    device = torch.device(device)
    if backend not in BACKENDS:
        return f"unknown backend {backend!r}; choose one of {('auto',) + BACKENDS}"
    if device.type not in ("cpu", "cuda", "meta"):
        return f"device type {device.type!r} is not supported (cpu, cuda, or meta for shapes only)"
    if backend == "reference":
        return None
    if device.type == "meta":  # the ops' fake kernels give the outputs' shapes
        return _extension.UNAVAILABLE_REASON if backend == "native" and _extension.C is None else None
    if backend == "native":
        if _extension.C is None:
            return _extension.UNAVAILABLE_REASON
        if device.type == "cuda" and not _extension.HAS_CUDA:
            return ("the compiled extension was built without CUDA (CPU torch or no CUDA "
                    "toolkit at build time); rebuild with a CUDA torch and nvcc, "
                    "BILATERAL_SLICE_FORCE_CUDA=1")
        dtypes = NATIVE_CUDA_DTYPES if device.type == "cuda" else NATIVE_CPU_DTYPES
        if dtype is not None and dtype not in dtypes:
            return f"the native {device.type} kernel supports {[str(d) for d in dtypes]}, not {dtype}"
        return None
    # warp
    if not WARP_INSTALLED:
        return "warp-lang is not installed: pip install warp-lang (or the [warp] extra)"
    if dtype is not None and dtype not in WARP_DTYPES:
        return f"the warp kernels support {[str(d) for d in WARP_DTYPES]}, not {dtype}"
    if device.type == "cuda" and not torch.cuda.is_available():
        return "torch sees no CUDA device"
    return None


def available_backends(device="cpu", dtype=None):
    """The backends that can run on `device` (and `dtype`) here, in "auto"'s order."""
    return [b for b in AUTO_ORDER if unavailable_reason(b, device, dtype) is None]


def bilagrid_unavailable_reason(backend, device, dtype=None):
    """unavailable_reason for bilagrid_slice, whose native kernels take fewer dtypes."""
    device = torch.device(device)
    if backend == "native" and dtype is not None:
        supported = BILAGRID_CUDA_DTYPES if device.type == "cuda" else BILAGRID_NATIVE_CPU_DTYPES
        if dtype not in supported:
            kernel = "CUDA" if device.type == "cuda" else "CPU"
            return f"the native {kernel} kernel supports {[str(d) for d in supported]}, not {dtype}"
    # bilagrid's own native kernels take other dtypes than bilateral_slice's: checked above
    return unavailable_reason(backend, device, None if backend == "native" else dtype)


def resolve_backend(backend, device, dtype=None, unavailable=unavailable_reason, op="bilateral_slice_apply"):
    """The concrete backend to use; raises BackendUnavailableError with the reason.
    `unavailable` is the op's unavailable_reason (bilagrid_unavailable_reason for bilagrid_slice).
    "auto" passes over a path a card has not measured yet (_measured.py), warning once."""
    if backend == "auto":
        forced = os.environ.get(ENV_BACKEND)
        if forced and forced not in ("auto",) + BACKENDS:
            raise BackendUnavailableError(
                f"bilateral_slice: ${ENV_BACKEND}={forced!r} is not a backend; set it to one of "
                f"{('auto',) + BACKENDS} or unset it")
        if forced and forced != "auto":
            backend = forced
        else:
            passed_over = None
            for candidate in AUTO_ORDER:
                if unavailable(candidate, device, dtype) is not None:
                    continue
                unmeasured = _measured.unmeasured_reason(op, candidate, torch.device(device).type)
                if unmeasured is None:
                    if passed_over:
                        _measured.warn_once(passed_over, candidate)
                    return candidate
                passed_over = passed_over or unmeasured
    reason = unavailable(backend, device, dtype)
    if reason is not None:
        raise BackendUnavailableError(
            f"bilateral_slice: backend {backend!r} is not available on {device}: {reason}"
        )
    return backend
