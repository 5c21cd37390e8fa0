"""python -m bench bilagrid: the bilateral grids of 3D Gaussian splatting (bilateral_slice.bilagrid)
in fused-bilagrid's configurations, side by side with lib_bilagrid's formula (F.grid_sample with
align_corners=True and border padding, then the 3x4 affine: nerfstudio's and gsplat's code) and,
on CUDA where installed, fused-bilagrid (importable as fused_bilagrid: bench/gpu.sh builds it on
the card from a carried source). Medians after warm-up; peak memory of one forward+backward above
its inputs (torch.cuda.max_memory_allocated on a card; on the CPU the peak RSS in a child process,
bench/memprobe.py); whether three forward+backward passes give the same gradient bits. Images
over 5 MP: one warm-up and three calls; Warp (one CPU thread) is not timed there on the CPU.
fused-bilagrid's "centres" rows take its own xy=None, its linspace coordinates (wi / (w - 1)):
the same work as the centres, not the same numbers."""

import functools
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F

from bilateral_slice import bilagrid as bg
from bilateral_slice._backends import bilagrid_unavailable_reason
from bilateral_slice._bilagrid_reference import pixel_centres

from . import counts, floors
from .measure import cpu_peaks_in_subprocess, median_ms, peak_memory

GRIDS = {"16x16x8": (16, 16, 8), "8x8x4": (8, 8, 4)}  # grid_X, grid_Y, grid_W (the guide's bins)
IMAGES = {"600x600": (600, 600), "1440x1080": (1080, 1440), "4000x3000": (3000, 4000)}  # name: (H, W)
TV_GRIDS = (250, 600, 2000)
FORMULA = "lib_bilagrid formula"


@dataclass(frozen=True)
class Row:
    grid: str
    image: str
    xy: str  # "centres" (ours: xy=None) or "explicit" (random coordinates in [0, 1])


def work(row):
    """The FLOP and byte counts of a row's call (bench/counts.py): its grid, image and xy."""
    X, Y, L = GRIDS[row.grid]
    return counts.bilagrid(*IMAGES[row.image], X, Y, L, explicit_xy=row.xy == "explicit")


def rows(quick=False):
    images = ["600x600"] if quick else list(IMAGES)
    return [Row(g, i, xy) for g in GRIDS for i in images for xy in ("centres", "explicit")]


def formula(grids, xy, rgb):
    """lib_bilagrid's slice for one grid and one (1, H, W, 3) image: grid_sample, then the affine."""
    gray = (rgb @ torch.tensor([[0.299], [0.587], [0.114]], dtype=rgb.dtype, device=rgb.device)) * 2 - 1
    xyz = torch.cat([(xy - 0.5) * 2, gray], -1)[:, None]  # (1, 1, H, W, 3)
    A = F.grid_sample(grids, xyz, mode="bilinear", align_corners=True, padding_mode="border")
    A = A[:, :, 0].permute(0, 2, 3, 1).reshape(*rgb.shape[:-1], 3, 4)
    return (A[..., :3] @ rgb[..., None])[..., 0] + A[..., 3]


def make_inputs(row, device, seed=0):
    X, Y, L = GRIDS[row.grid]
    H, W = IMAGES[row.image]
    g = torch.Generator().manual_seed(seed)
    grids = bg.BilateralGrid(1, X, Y, L).grids.detach()
    grids = grids + 0.1 * torch.randn(grids.shape, generator=g)
    rgb = torch.rand(1, H, W, 3, generator=g)
    if row.xy == "explicit":
        xy = torch.rand(1, H, W, 2, generator=g)
    else:  # the centres, which lib_bilagrid's formula takes as xy (ours: xy=None)
        xy = pixel_centres(H, W, 1, torch.float32, "cpu").reshape(1, H, W, 2)
    gout = torch.randn(1, H, W, 3, generator=g)
    return [t.to(device) for t in (grids, rgb, xy, gout)]


def peers(device):
    """label -> call(grids, rgb, xy, centres) for what runs here."""
    found = {FORMULA: lambda grids, rgb, xy, centres: formula(grids, xy, rgb)}
    index = torch.zeros(1, 1, dtype=torch.long, device=device)
    for backend in ("native", "warp"):
        if bilagrid_unavailable_reason(backend, device, torch.float32) is None:
            found[f"bilateral_slice {backend}"] = functools.partial(_ours, backend=backend, index=index)
    try:
        import fused_bilagrid
    except ImportError:
        fused_bilagrid = None
    if fused_bilagrid is not None and device.type == "cuda":
        found["fused-bilagrid"] = lambda grids, rgb, xy, centres: fused_bilagrid.fused_bilagrid_sample(
            grids, None if centres else xy[:, None].contiguous(), rgb[:, None].contiguous())[:, 0]
    return found


def _ours(grids, rgb, xy, centres, backend, index):
    return bg.slice(grids, None if centres else xy, rgb, index, backend=backend)["rgb"]


def _timed_calls(call, grids, rgb, xy, gout, centres):
    leaves = [grids.clone().requires_grad_(), rgb.clone().requires_grad_()]

    def forward():
        with torch.no_grad():
            return call(leaves[0], leaves[1], xy, centres)

    def both():
        call(leaves[0], leaves[1], xy, centres).backward(gout)

    def backward_setup():
        for t in leaves:
            t.grad = None
        return call(leaves[0], leaves[1], xy, centres)

    return leaves, forward, both, backward_setup


def same_gradient_bits(leaves, both, passes=3):
    """Whether `passes` forward+backward passes give the grids' and rgb's gradients the same bits."""
    first = None
    for _ in range(passes):
        for t in leaves:
            t.grad = None
        both()
        grads = [t.grad.clone() for t in leaves]
        if first is None:
            first = grads
        elif not all(torch.equal(a, b) for a, b in zip(first, grads)):
            return False
    return True


def measure(row, label, device, warmup, repeat):
    grids, rgb, xy, gout = make_inputs(row, device)
    call = peers(device)[label]
    centres = row.xy == "centres"
    leaves, forward, both, backward_setup = _timed_calls(call, grids, rgb, xy, gout, centres)
    result = {"forward_ms": median_ms(forward, device, warmup, repeat),
              "backward_ms": median_ms(lambda out: out.backward(gout), device, warmup, repeat, setup=backward_setup),
              "fwd_bwd_ms": median_ms(both, device, warmup, repeat),
              "same_gradient_bits": same_gradient_bits(leaves, both)}
    return result


def peak_of(row, label, device):
    """Peak bytes of one forward+backward above its inputs (after one warm-up call)."""
    grids, rgb, xy, gout = make_inputs(row, device)
    leaves, _, both, _ = _timed_calls(peers(device)[label], grids, rgb, xy, gout, row.xy == "centres")
    both()
    for t in leaves:
        t.grad = None
    peak, _ = peak_memory(both, device)
    return peak


def tv_peers(device):
    found = {"lib_bilagrid formula": _tv_formula, "bilateral_slice": bg.total_variation_loss}
    try:
        import fused_bilagrid
    except ImportError:
        fused_bilagrid = None
    if fused_bilagrid is not None and device.type == "cuda":
        found["fused-bilagrid"] = fused_bilagrid.total_variation_loss
    return found


def _tv_formula(x):
    """lib_bilagrid's total_variation_loss: index_select of each axis's neighbours."""
    tv = 0
    for i in range(2, x.dim()):
        n = x.shape[i]
        x1 = x.index_select(i, torch.arange(1, n, device=x.device))
        x2 = x.index_select(i, torch.arange(0, n - 1, device=x.device))
        tv = tv + torch.pow(x1 - x2, 2).sum() / max(float(x1[0].numel()), 1.0)
    return tv / x.shape[0]


def _tv_call(n, label, device):
    X, Y, L = GRIDS["16x16x8"]
    grids = bg.BilateralGrid(n, X, Y, L).grids.detach().to(device)
    grids = (grids + 0.1 * torch.randn_like(grids)).requires_grad_()
    fn = tv_peers(device)[label]

    def both():
        grids.grad = None
        fn(grids).backward()

    both()
    return both


def tv_peak_of(n, label, device):
    peak, _ = peak_memory(_tv_call(n, label, device), device)
    return peak


def measure_tv(n, label, device, warmup, repeat):
    return {"fwd_bwd_ms": median_ms(_tv_call(n, label, device), device, warmup, repeat)}


BIG = 5_000_000  # pixels: above it one warm-up and three calls (a formula call takes seconds on a CPU)


def run(device, quick=False, warmup=2, repeat=5, progress=print):
    out = {"rows": [], "tv": []}
    labels = list(peers(device))
    for row in rows(quick):
        big = IMAGES[row.image][0] * IMAGES[row.image][1] > BIG
        for label in labels:
            if big and device.type == "cpu" and label.endswith("warp"):
                continue  # Warp runs CPU kernels on one thread: the fallback, not timed at 12 MP
            n = (min(warmup, 1), min(repeat, 3)) if big else (warmup, repeat)
            r = dict(asdict(row), peer=label, **measure(row, label, device, *n))
            progress(f"{row.grid} {row.image} {row.xy} {label}: {r['fwd_bwd_ms']:.1f} ms")
            out["rows"].append(r)
    for n in TV_GRIDS[:1] if quick else TV_GRIDS:
        for label in tv_peers(device):
            out["tv"].append(dict(grids=n, peer=label, **measure_tv(n, label, device, warmup, repeat)))
    jobs = [{"kind": "bilagrid", "row": asdict(Row(r["grid"], r["image"], r["xy"])), "peer": r["peer"]}
            for r in out["rows"]] + [{"kind": "bilagrid_tv", "grids": r["grids"], "peer": r["peer"]}
                                     for r in out["tv"]]
    if device.type == "cpu":
        peaks = cpu_peaks_in_subprocess(jobs)
    else:
        peaks = [peak_of(Row(**j["row"]), j["peer"], device) if j["kind"] == "bilagrid"
                 else tv_peak_of(j["grids"], j["peer"], device) for j in jobs]
    for r, peak in zip(out["rows"] + out["tv"], peaks):
        r["peak_bytes"] = peak
    return out


def _same(r):
    return {True: "yes", False: "no"}.get(r.get("same_gradient_bits"), "-")  # "-": a table from before the check


def _mib(v):
    return f"{v / 2**20:.1f}"


def markdown(result):
    lines = [f"| grid | image | xy | peer | forward ms | backward ms | fwd+bwd ms | vs formula | {floors.HEADER} "
             "| peak MiB | vs formula | same gradient bits (3 passes) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    base = {(r["grid"], r["image"], r["xy"]): r for r in result["rows"] if r["peer"] == FORMULA}
    for r in result["rows"]:
        b = base[(r["grid"], r["image"], r["xy"])]
        speed = b["fwd_bwd_ms"] / r["fwd_bwd_ms"]
        mem = r["peak_bytes"] / b["peak_bytes"] if b["peak_bytes"] > 0 else float("nan")
        xy = "None (centres)" if r["xy"] == "centres" else "explicit"
        lines.append(f"| {r['grid']} | {r['image']} | {xy} | {r['peer']} | {r['forward_ms']:.2f} | "
                     f"{r['backward_ms']:.2f} | {r['fwd_bwd_ms']:.2f} | {speed:.2f}x | {floors.cell(r)} | "
                     f"{_mib(r['peak_bytes'])} | {mem:.2f} | {_same(r)} |")
    lines += ["", "Total variation loss of N grids 16x16x8, forward+backward:", "",
              "| N | peer | fwd+bwd ms | peak MiB |", "|---|---|---|---|"]
    for r in result["tv"]:
        lines.append(f"| {r['grids']} | {r['peer']} | {r['fwd_bwd_ms']:.2f} | {_mib(r['peak_bytes'])} |")
    return "\n".join(lines)


def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = sorted({(r["grid"], r["xy"]) for r in result["rows"]})
    fig, axes = plt.subplots(1, len(groups), figsize=(4 * len(groups), 3.6), squeeze=False)
    for ax, (grid, xy) in zip(axes[0], groups):
        for label in dict.fromkeys(r["peer"] for r in result["rows"]):
            pts = [r for r in result["rows"] if r["grid"] == grid and r["xy"] == xy and r["peer"] == label]
            pixels = [IMAGES[r["image"]][0] * IMAGES[r["image"]][1] / 1e6 for r in pts]
            ax.plot(pixels, [r["fwd_bwd_ms"] for r in pts], "o-", label=label)
        ax.set(xscale="log", yscale="log", xlabel="megapixels", ylabel="forward+backward ms",
               title=f"grid {grid}, xy {'None' if xy == 'centres' else 'explicit'}")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
