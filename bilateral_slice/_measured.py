"""Which of this package's own CUDA paths a card has measured, and at which commit: the one
home of these facts. The dispatcher (_backends.resolve_backend) lets backend="auto" take a
listed path only once it has a commit here; until then the path runs only when asked for
by name (backend="native", or $BILATERAL_SLICE_BACKEND=native), and "auto" takes the next
backend, warning once. `python -m bench system` prints the table; bench/results/README.md
shows it to readers (tests/test_measured.py keeps the two equal). The commit that adds a
path's card tables under bench/results/<card>/ is the one that fills in its row here.

Warp's CUDA paths are not listed: warp-lang generates their code, and "auto" takes them
where the native path is not measured.
"""

import warnings
from typing import NamedTuple, Optional


class MeasuredPath(NamedTuple):
    op: str  # the op family: "bilateral_slice_apply" or "bilagrid_slice"
    backend: str
    device: str
    commit: Optional[str]  # the last commit measured on a card; None: not measured
    card: Optional[str]
    result: str

    @property
    def name(self):
        return f"{self.op} {self.backend} {self.device}"


PATHS = (
    MeasuredPath("bilateral_slice_apply", "native", "cuda", "2c7bc5d", "NVIDIA H200",
                 "CUDA tests at 2c7bc5d: 344 passed, none failed (tests_cuda.md); identity_cuda.md: against 4ecdd42 "
                 "the forward and the grid gradient the same bits in all 64 cases, the guide and input gradients "
                 "not (backward_pixels' new sums, #50); op table bench/results/NVIDIA-H200/op_cuda.md (fb006e6, the "
                 "kernels unchanged since), forward+backward 0.86-1.30x 4ecdd42's time in the same run"),
    MeasuredPath("bilagrid_slice", "native", "cuda", "fb006e6", "NVIDIA H200",
                 "CUDA tests: tests/test_bilagrid_cuda.py 40 passed; bench/results/NVIDIA-H200/bilagrid_cuda.md: "
                 "the same gradient bits every pass, forward+backward 1.0-8.9x lib_bilagrid's formula at 0.14-0.27 "
                 "of its peak memory; against fused-bilagrid (whose gradients are not deterministic) 2.0-8.5x "
                 "slower on 10 of 12 rows, 1.2-2x faster with explicit xy on the 8x8x4 grid at 1440x1080 and "
                 "4000x3000"),
)

_warned = set()


def unmeasured_reason(op, backend, device_type):
    """None when "auto" may take this path; else why not (a listed path without a commit)."""
    for path in PATHS:
        if (path.op, path.backend, path.device) == (op, backend, device_type) and path.commit is None:
            return (f"{op}'s {backend} {device_type.upper()} kernels are not measured on a card yet "
                    f"(bilateral_slice/_measured.py); backend='{backend}' takes them")
    return None


def warn_once(reason, taken):
    """The warning of "auto" passing over an unmeasured path, once per reason and process."""
    if reason in _warned:
        return
    _warned.add(reason)
    warnings.warn(f"bilateral_slice: backend='auto' runs {taken!r}: {reason}", stacklevel=3)


def markdown_table():
    """The table as bench/results/README.md shows it."""
    rows = ["| path | last commit measured on a card | card | result |", "|---|---|---|---|"]
    for p in PATHS:
        rows.append(f"| {p.name} | {p.commit or '-'} | {p.card or '-'} | {p.result} |")
    return "\n".join(rows)
