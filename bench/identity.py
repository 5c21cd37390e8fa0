"""Bit identity between two builds of the op (python -m bench identity): the SHA-256 of the
forward's output and of the three gradients of one forward+backward, for every op
configuration of the device, GAVE's own shapes (64x64 and 128x128 training and
evaluation batches), every dtype the native backend takes on the device, with and
without the offset column. One build writes its digests (--out); a second run with
--compare OLD.json NEW.json lists every case whose bits differ. Both digests must come from
this one file (its digest is a tree of SHA-256s, not a plain one).

Another build runs under this benchmark from its own folder (its bilateral_slice first
on the path, this clone's bench after it), as bench evaluate does for another gave."""

import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import torch

import bilateral_slice
from bilateral_slice import bilateral_slice_apply
from bilateral_slice._backends import NATIVE_CPU_DTYPES, NATIVE_CUDA_DTYPES

from . import configs
from .op import make_inputs

# GAVE's op calls: 64 channels in 16 groups, a 3-bin grid at an eighth of the image.
GAVE_SHAPES = {
    "gave-64px": replace(configs.LLT, name="gave-64px", B=4, GH=8, GW=8, H=64, W=64),
    "gave-128px-eval": replace(configs.LLT, name="gave-128px-eval", B=16),
}
LEAVES = ("grid", "guide", "input")


def cases(device_type):
    """(name, OpConfig, dtype) of every case: each config with and without the offset."""
    table = dict(configs.configs_for(device_type), **GAVE_SHAPES)
    dtypes = NATIVE_CUDA_DTYPES if device_type == "cuda" else NATIVE_CPU_DTYPES
    for name, cfg in table.items():
        for offset in (cfg.has_offset, not cfg.has_offset):
            variant = replace(cfg, has_offset=offset)
            for dtype in dtypes:
                yield f"{name} offset={int(offset)} {str(dtype).removeprefix('torch.')}", variant, dtype


# A tensor's SHA-256 is taken chunk by chunk on every core, then of the chunks' digests in
# order (one thread hashed a card's camera-sized gradients at about 1 GB/s: minutes a build).
CHUNK_BYTES = 64 << 20
_pool = ThreadPoolExecutor(max_workers=os.cpu_count() or 1)


def _digest(t):
    data = memoryview(t.detach().contiguous().cpu().view(torch.uint8).numpy().reshape(-1))
    chunks = [data[i:i + CHUNK_BYTES] for i in range(0, len(data), CHUNK_BYTES)]
    return hashlib.sha256(b"".join(_pool.map(lambda c: hashlib.sha256(c).digest(), chunks))).hexdigest()


def digests(device, progress=print):
    """{case: {"out": sha, "grid": sha, "guide": sha, "input": sha}} of the native backend."""
    device = torch.device(device)
    result = {}
    for name, cfg, dtype in cases(device.type):
        progress(name)
        leaves, gout = make_inputs(cfg, device, dtype, seed=0)
        out = bilateral_slice_apply(*leaves, cfg.groups, cfg.has_offset, cfg.mode, "native")
        out.backward(gout)
        result[name] = dict(out=_digest(out), **{k: _digest(t.grad) for k, t in zip(LEAVES, leaves)})
        del leaves, gout, out
    return result


def compare(old, new):
    """Markdown: one row per case of either run, whether each tensor's bits agree."""
    names = list(dict.fromkeys(list(old) + list(new)))
    lines = ["| case | output | grad grid | grad guide | grad input |", "|---|---|---|---|---|"]
    differ = 0
    for name in names:
        a, b = old.get(name), new.get(name)
        if a is None or b is None:
            cells = ["only in " + ("new" if a is None else "old")] * 4
            differ += 1
        else:
            cells = ["same" if a[k] == b[k] else "DIFFERENT" for k in ("out",) + LEAVES]
            differ += "DIFFERENT" in cells
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    verdict = (f"All {len(names)} cases give the same bits." if not differ
               else f"{differ} of {len(names)} cases differ.")
    return verdict, "\n".join(lines)
