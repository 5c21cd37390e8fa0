"""The CUDA launch plan on the host: for every benchmark shape (bench identity's cases: the
op's CUDA configurations and GAVE's training and evaluation shapes, with and without the
offset column) in both modes and every dtype of the CUDA kernels, the kernel file's host
code makes exactly the launches (kernel and template arguments, grid, block, dynamic
shared memory) of tests/fixtures/cuda_launches.json, the table of main's default path
written once from main's dispatch code at eaf8839 (`python -m tests.test_cuda_launch_plan
--write eaf8839`; rewrite it only where a change of launches is meant, measured on a card).
The launches are listed by the host simulation in record mode (host_sim/launches.cpp),
which runs no kernel."""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from .test_cuda_kernels_on_host import CXX, KERNELS, ROOT, SIM, _host_source

FIXTURE = Path(__file__).parent / "fixtures" / "cuda_launches.json"
DTYPES = {"float32": "f32", "float64": "f64", "float16": "f16", "bfloat16": "bf16"}


def cases():
    """{name: harness input line} of every case."""
    sys.path.insert(0, str(ROOT))
    from bench import configs
    from bench.identity import GAVE_SHAPES

    table = dict(configs.CUDA_CONFIGS, **GAVE_SHAPES)
    out = {}
    for name, cfg in table.items():
        for offset in (False, True):
            for mode in ("hdrnet", "llt"):
                c = replace(cfg, has_offset=offset, mode=mode)
                kin, kout = c.Cin // c.groups, c.Cout // c.groups
                for dtype, code in DTYPES.items():
                    fields = [code, c.B, c.Cg, c.GD, c.GH, c.GW, c.H, c.W, c.Cin, c.groups, kin, kout,
                              int(offset), int(mode == "llt")]
                    out[f"{name} offset={int(offset)} {mode} {dtype}"] = " ".join(map(str, fields))
    return out


def build(workdir, commit=None):
    """The launch lister of the kernel file, or of the kernel file, its header and
    geometry.h as they were at `commit` (found first: they sit beside the rewritten file)."""
    workdir = Path(workdir)
    kernels_source = None
    if commit is not None:
        def at_commit(path):
            return subprocess.run(["git", "show", f"{commit}:{path.relative_to(ROOT).as_posix()}"], cwd=ROOT,
                                  check=True, capture_output=True, text=True).stdout
        kernels_source = at_commit(KERNELS)
        (workdir / "cuda").mkdir(parents=True, exist_ok=True)
        (workdir / "cuda" / "bilateral_slice_kernels.cuh").write_text(at_commit(KERNELS.with_suffix(".cuh")))
        (workdir / "geometry.h").write_text(at_commit(KERNELS.parents[1] / "geometry.h"))
    (workdir / "include").mkdir(parents=True, exist_ok=True)
    (workdir / "include" / "cuda_runtime.h").write_text('#include "cuda_host_sim.h"\n')
    # A named (inline) namespace for the file's anonymous one: the kernels' symbols are then
    # exported (-rdynamic), so that each launch is named by its kernel and template arguments.
    text = KERNELS.read_text() if kernels_source is None else kernels_source
    source = _host_source(text).replace("namespace {", "inline namespace sim_anon {")
    (workdir / "kernels_host.cpp").write_text(source)
    exe = workdir / "launches"
    cmd = [CXX, "-std=c++20", "-O0", "-pthread", "-w", "-rdynamic", f"-I{workdir / 'include'}", f"-I{SIM}",
           f"-I{workdir}", f"-I{ROOT / 'csrc' / 'bilateral_slice'}", str(SIM / "launches.cpp"), "-o", str(exe), "-ldl"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, f"the launch lister did not compile:\n{done.stderr[-3000:]}"
    return exe


def launches(exe):
    """{case: [launch, ...]} as the host code makes them."""
    table = cases()
    done = subprocess.run([str(exe)], input="\n".join(table.values()) + "\n", capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    blocks = done.stdout.split("end\n")
    assert len(blocks) == len(table) + 1 and blocks[-1] == "", done.stdout[-2000:]
    return {name: [_short(line) for line in block.splitlines()] for name, block in zip(table, blocks)}


def _short(line):
    """'void bilateral_slice::cuda::sim_anon::k<T, ...>(params) | grid | block | smem' as
    'k<T, ...> | grid | block | smem'."""
    name, rest = line.split(" | ", 1)
    return name.removeprefix("void ").split("(")[0].replace("bilateral_slice::cuda::sim_anon::", "") + " | " + rest


@pytest.fixture(scope="module")
def listed(tmp_path_factory):
    if CXX is None:
        pytest.skip("no g++ on this machine: the host simulation of the CUDA kernels needs one")
    return launches(build(tmp_path_factory.mktemp("cuda_launches")))


def test_the_table_covers_every_case():
    assert set(json.loads(FIXTURE.read_text())) == set(cases())


@pytest.mark.parametrize("case", sorted(cases()))
def test_launches_are_main_default_path(listed, case):
    want = json.loads(FIXTURE.read_text())[case]
    assert listed[case] == want


def test_every_kernel_family_is_in_the_table():
    # The table must exercise each of the launch paths a default run can take.
    kernels = {line.split("<")[0].split("::")[-1] for lines in json.loads(FIXTURE.read_text()).values()
               for line in lines}
    assert {"transpose_kernel", "forward_kernel", "forward_rows_kernel", "backward_pixels_rows_kernel",
            "backward_grid_kernel", "grid_grad_finish_kernel"} <= kernels, kernels


if __name__ == "__main__" and sys.argv[1:2] == ["--write"]:
    # python -m tests.test_cuda_launch_plan --write [COMMIT]: the table from the kernel file
    # as it is, or as it was at COMMIT.
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        FIXTURE.write_text(json.dumps(launches(build(d, sys.argv[2] if sys.argv[2:] else None)), indent=1) + "\n")
    print(f"wrote {FIXTURE}")


def test_no_environment_variable_reaches_the_compiled_code():
    # Kernel variants are chosen by the launch plan from the shape, the dtype and
    # cuda::LaunchOptions (set through the private ops), never by the environment.
    readers = [str(p.relative_to(ROOT)) for p in (ROOT / "csrc").rglob("*")
               if p.is_file() and "getenv" in p.read_text(errors="replace")]
    assert readers == []
