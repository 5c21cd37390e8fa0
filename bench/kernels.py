"""Per-kernel GPU times of one op configuration, from torch.profiler:
python -m bench.kernels [config] [backend]  (defaults: llt-camera native)."""

import sys

import torch
from torch.profiler import ProfilerActivity, profile

from . import configs, op


def main():
    name = sys.argv[1] if len(sys.argv) > 1 else "llt-camera"
    backend = sys.argv[2] if len(sys.argv) > 2 else "native"
    cfg = configs.configs_for("cuda")[name]
    device = torch.device("cuda")
    fn = op.peer(backend, device)
    leaves, gout = op.make_inputs(cfg, device, torch.float32, seed=0)
    def step():
        for t in leaves:  # fresh gradients: accumulating into .grad would add a kernel of its own
            t.grad = None
        fn(*leaves, cfg).backward(gout)

    for _ in range(3):
        step()
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(5):
            step()
        torch.cuda.synchronize()
    print(f"{cfg.label()} / {backend}: per-kernel CUDA time over 5 forward+backward")
    print(prof.key_averages().table(sort_by="cuda_time_total", row_limit=12, max_name_column_width=70))


if __name__ == "__main__":
    main()
