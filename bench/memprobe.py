"""Child process of the CPU benchmarks: peak memory of forward+backward passes.

python -m bench.memprobe JOBS_JSON  -> prints a JSON list of peak bytes, one per job.
A job is {"kind": "op", "config": {OpConfig fields}, "peer": label} or
{"kind": "encoder", "backend": b, "B": n, "size": s, "n_grid": g, "n_group": k} or
{"kind": "bilagrid", "row": {bench.bilagrid.Row fields}, "peer": label} or
{"kind": "bilagrid_tv", "grids": n, "peer": label}.
"""

import json
import sys

import torch

from . import configs, op


def peak_of(job, device):
    if job["kind"] == "encoder":
        from . import encoder

        return encoder.step_peak(job["backend"], device, job["B"], job["size"], job["n_grid"],
                                 job["n_group"])
    if job["kind"] == "bilagrid":
        from . import bilagrid

        return bilagrid.peak_of(bilagrid.Row(**job["row"]), job["peer"], device)
    if job["kind"] == "bilagrid_tv":
        from . import bilagrid

        return bilagrid.tv_peak_of(job["grids"], job["peer"], device)
    return op.fwd_bwd_peak(configs.OpConfig(**job["config"]), job["peer"], device)


def main():
    jobs = json.loads(sys.argv[1])
    print(json.dumps([peak_of(job, torch.device("cpu")) for job in jobs]))


if __name__ == "__main__":
    main()
