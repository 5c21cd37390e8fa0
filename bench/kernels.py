"""Per-kernel GPU times of one op configuration, from torch.profiler:

    python -m bench.kernels [CONFIG] [BACKEND]

CONFIG is one of bench/configs.py's CUDA configurations (default llt-camera), BACKEND a
peer of bench/op.py (default native). --stage-kb, --row-blend, --grid-prefetch and
--grid-blocks-per-sm time the native kernels with the launch plan's other tuning choices
(cuda::LaunchOptions, through the private ops _forward_cuda_tuned / _backward_cuda_tuned;
bench/README.md)."""

import argparse

import torch
from torch.profiler import ProfilerActivity, profile

from . import configs, op


def main():
    table = configs.configs_for("cuda")
    parser = argparse.ArgumentParser(prog="python -m bench.kernels", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("config", nargs="?", default="llt-camera", choices=list(table))
    parser.add_argument("backend", nargs="?", default="native")
    parser.add_argument("--stage-kb", type=int, default=None, help="0-227 (default 64)")
    parser.add_argument("--row-blend", type=int, default=None, choices=[0, 1, 2], help="default 1")
    parser.add_argument("--grid-prefetch", type=int, default=None, choices=[0, 1], help="default 1")
    parser.add_argument("--grid-blocks-per-sm", type=int, default=None, choices=[2, 3], help="default 2")
    args = parser.parse_args()
    cfg = table[args.config]
    device = torch.device("cuda")
    tuning = [args.stage_kb, args.row_blend, args.grid_prefetch, args.grid_blocks_per_sm]
    tuned = any(v is not None for v in tuning)
    if tuned and args.backend != "native":
        parser.error("the tuning options choose among the native kernels: BACKEND must be native")
    tuning = [v if v is not None else d for v, d in zip(tuning, (64, 1, 1, 2))]
    tuning[2] = bool(tuning[2])
    p = op.peer(args.backend, device, cfg)
    leaves, gout = p.inputs(*op.make_inputs(cfg, device, torch.float32, seed=0))
    config = (cfg.groups, cfg.has_offset, cfg.mode)

    def step():
        if tuned:  # the private ops, forward then backward (no autograd between them)
            ops = torch.ops.bilateral_slice
            detached = [t.detach() for t in leaves]
            ops._forward_cuda_tuned(*detached, *config, *tuning)
            ops._backward_cuda_tuned(gout, *detached, *config, [True] * 3, *tuning)
            return
        for t in leaves:  # fresh gradients: accumulating into .grad would add a kernel of its own
            t.grad = None
        p.call(leaves, cfg).backward(gout)

    for _ in range(3):
        step()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(5):
            step()
        torch.cuda.synchronize()
    options = f" (stage_kb, row_blend, grid_prefetch, grid_blocks_per_sm = {tuple(tuning)})" if tuned else ""
    print(f"{cfg.label()} / {args.backend}{options}: per-kernel CUDA time over 5 forward+backward")
    print(prof.key_averages().table(sort_by="cuda_time_total", row_limit=12, max_name_column_width=70))


if __name__ == "__main__":
    main()
