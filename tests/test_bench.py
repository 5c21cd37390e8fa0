"""Smoke tests of the benchmark code paths (tiny sizes, one repeat): they must run and
report every available backend; the numbers themselves come from bench/ runs."""

import subprocess
import sys

import torch

from bench import configs, op
from bilateral_slice import available_backends


def test_op_benchmark_reports_every_backend():
    tiny = configs.OpConfig("tiny", 1, 4, 4, 2, False, "llt", 2, 2, 2, 16, 16)
    rows = op.run_config(tiny, torch.device("cpu"), warmup=0, repeat=1, memory=False)
    assert [r["backend"] for r in rows] == available_backends("cpu")
    assert all(r["fwd_bwd_ms"] > 0 for r in rows)
    assert "| tiny | reference |" in op.markdown(rows)


def test_cpu_memory_probe_runs_in_a_child_process():
    backend = available_backends("cpu")[0]
    out = subprocess.run([sys.executable, "-m", "bench.memprobe", "hdrnet", backend],
                         capture_output=True, text=True, check=True)
    assert '"peak_bytes"' in out.stdout
