"""Per-kernel GPU times of one op configuration, from torch.profiler:

    python -m bench.kernels [CONFIG] [BACKEND]

CONFIG is one of bench/configs.py's CUDA configurations (default llt-camera), BACKEND a
peer of bench/op.py (default native)."""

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
    args = parser.parse_args()
    cfg = table[args.config]
    device = torch.device("cuda")
    p = op.peer(args.backend, device, cfg)
    leaves, gout = p.inputs(*op.make_inputs(cfg, device, torch.float32, seed=0))

    def step():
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
    print(f"{cfg.label()} / {args.backend}: per-kernel CUDA time over 5 forward+backward")
    print(prof.key_averages().table(sort_by="cuda_time_total", row_limit=12, max_name_column_width=70))


if __name__ == "__main__":
    main()
