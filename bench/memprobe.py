"""Child process of the CPU benchmarks: peak memory of one forward+backward.

python -m bench.memprobe CONFIG PEER                           -> {"peak_bytes": N}
python -m bench.memprobe encoder BACKEND B SIZE N_GRID N_GROUP -> {"peak_bytes": N}
"""

import json
import sys

import torch

from . import configs, op


def main():
    cpu = torch.device("cpu")
    if sys.argv[1] == "encoder":
        from . import encoder

        backend, B, size, n_grid, n_group = sys.argv[2], *map(int, sys.argv[3:7])
        peak = encoder.step_peak(backend, cpu, B, size, n_grid, n_group)
    else:
        peak = op.fwd_bwd_peak(configs.configs_for("cpu")[sys.argv[1]], sys.argv[2], cpu)
    print(json.dumps({"peak_bytes": peak}))


if __name__ == "__main__":
    main()
