"""Child process of the CPU benchmark: peak memory of one forward+backward.

python -m bench.memprobe CONFIG PEER  -> prints {"peak_bytes": N}
"""

import json
import sys

import torch

from . import configs, op


def main():
    name, label = sys.argv[1], sys.argv[2]
    cfg = configs.configs_for("cpu")[name]
    print(json.dumps({"peak_bytes": op.fwd_bwd_peak(cfg, label, torch.device("cpu"))}))


if __name__ == "__main__":
    main()
