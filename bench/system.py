"""What a benchmark ran on: the card or CPU and the library versions; and which CUDA paths a
card has measured (bilateral_slice/_measured.py), which `python -m bench system` prints."""

import os
import platform
import re
import subprocess
import time

import torch


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            m = re.search(r"model name\s*:\s*(.+)", f.read())
        return m.group(1).strip() if m else platform.processor()
    except OSError:
        return platform.processor()


def warp_version():
    from importlib import metadata

    try:
        return metadata.version("warp-lang")
    except metadata.PackageNotFoundError:
        return None


def commit():
    """The commit measured: BENCH_COMMIT where the run has no git (bench/gpu.sh sets it from
    what bench/gpu_prepare.sh recorded), else git's HEAD, "+changes" when the tree differs."""
    if os.environ.get("BENCH_COMMIT"):
        return os.environ["BENCH_COMMIT"]
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        head = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+changes" if dirty else "")


def describe(device):
    device = torch.device(device)
    info = {
        "commit": commit(),
        "device": str(device),
        "cpu": cpu_name(),
        "cpu_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "warp": warp_version(),
        "python": platform.python_version(),
    }
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        info["gpu"] = p.name
        info["gpu_memory_gib"] = round(p.total_memory / 2**30, 1)
        info["sm_count"] = p.multi_processor_count
    return info


def machine_slug(info):
    """A folder name for results: the card or the CPU, with the thread count."""
    name = info.get("gpu") or f"{info['cpu']}-{info['cpu_threads']}threads"
    return re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-")


def markdown_header(info):
    if "gpu" in info:
        hw = f"{info['gpu']} ({info['gpu_memory_gib']} GiB, {info['sm_count']} SMs)"
    else:
        hw = f"{info['cpu']}, {info['cpu_threads']} threads"
    return (f"Hardware: {hw}. torch {info['torch']}, CUDA {info['cuda']}, "
            f"warp {info['warp']}, Python {info['python']}.")


TABLES = "tables and the commit each was measured at:"


def write_text(out, info, table):
    """system.txt in a results folder: what the run's numbers were measured on, and, table
    by table (the `table` just written, and those written before it there), the commit
    measured. Written whole, then renamed."""
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "system.txt")
    tables = {}
    if os.path.exists(path):
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
        if TABLES in lines:
            for line in lines[lines.index(TABLES) + 1:]:
                name, _, measured = line.partition(": ")
                if name and measured:
                    tables[name] = measured
    tables[table] = f"{info.get('commit') or 'unknown commit'} ({info.get('device')}, {time.strftime('%Y-%m-%d')})"
    text = [f"{k}: {v}" for k, v in info.items() if k != "commit"] + ["", TABLES]
    text += [f"{name}: {measured}" for name, measured in sorted(tables.items())]
    with open(path + ".tmp", "w", encoding="utf-8") as f:
        f.write("\n".join(text) + "\n")
    os.replace(path + ".tmp", path)


def report(device):
    """`python -m bench system`: this machine as a benchmark names it, and the CUDA paths'
    table the dispatchers read (bilateral_slice/_measured.py)."""
    from bilateral_slice import _measured

    info = describe(device)
    lines = [f"{k}: {v}" for k, v in info.items()]
    lines += ["", "CUDA paths (backend='auto' takes a native one once a card has measured it; "
              "bilateral_slice/_measured.py):", "", _measured.markdown_table()]
    return "\n".join(lines)
