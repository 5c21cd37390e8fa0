"""python -m bench op | encoder | sweep | evaluate | train [--device cpu|cuda] ...   (see bench/README.md)

  floors    this machine's fp32 GEMM rate, copy bandwidth and fma rate: bench op's and bilagrid's floors
  op        the op, every backend side by side (--configs llt,hdrnet,llt-camera)
  encoder   the GAVE encoder, fused against materialised slicing
  sweep     n_grid x n_group at op and encoder level, with plots (--quick)
  evaluate  gave.evaluate of one checkpoint on real held-out pairs, stage by stage
  train     gave.train's step on real pairs: samples/s, peak memory, stage by stage
  identity  digests of the op's outputs and gradients, to compare two builds bit for bit
  bilagrid  bilateral_slice.bilagrid (3DGS bilateral grids) against lib_bilagrid's formula and fused-bilagrid
  system    this machine as the tables name it, and which CUDA paths a card has measured (printed only)
  register  gave.register's methods frame to frame on the shared 7-Scenes frames: pairs/s each

Each prints Markdown and writes it, with the raw numbers as JSON, under
bench/results/<machine>/ (the card or the CPU).
"""

import argparse
import json
import os
import sys

import importlib.util

from gave.config import MAX_SIZE, whole_number
from gave.models import MODELS

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")



def _clone_paths():
    """This clone's gave/clone.py, read by path: another checkout's gave, older than that
    module, may come first on the path (bench evaluate and train run one that way)."""
    spec = importlib.util.spec_from_file_location("_bench_clone_paths", os.path.join(HERE, "..", "gave", "clone.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# bench evaluate's defaults: the committed 128x128 GAVE and the shared 7-Scenes frames beside a clone.
_paths = _clone_paths()
COMMITTED_GAVE, SEVEN_SCENES = _paths.COMMITTED_GAVE_128, _paths.SEVEN_SCENES


def _device(text):
    """--device: cpu, cuda or cuda:N, and a CUDA device only where torch sees one."""
    from gave.config import check_device

    problem = "expected cpu, cuda or cuda:N, got 'auto'" if text == "auto" else check_device(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    if text.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise argparse.ArgumentTypeError(f"{text}: torch sees no CUDA device here (a CPU build of torch, "
                                             "or no driver)")
    return text


def _sizes(text):
    """--sizes: HxW[,HxW...], positive."""
    try:
        sizes = [tuple(int(v) for v in hw.split("x")) for hw in text.split(",")]
        if all(len(hw) == 2 and min(hw) >= 1 for hw in sizes):
            return sizes
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"expected HxW[,HxW...], e.g. 480x640, got {text!r}")


def _frames(text):
    """--frames: START:STOP fractions of a sequence (gave.config's check)."""
    from gave.config import check_frames

    error = check_frames(text)
    if error:
        raise argparse.ArgumentTypeError(error)
    return text


def _grids(text):
    """--grids: n_grid values of the sweep's plan."""
    from .sweep import N_GRIDS

    try:
        grids = [int(v) for v in text.split(",")]
        if all(g in N_GRIDS for g in grids):
            return grids
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"expected n_grid values among {N_GRIDS}, e.g. 4, got {text!r}")


def _backends(text):
    """--backends: peers of bench op (the op's backends, reference+compile, fused-bilagrid)."""
    from bilateral_slice import BACKENDS

    known = BACKENDS + ("reference+compile", "fused-bilagrid")
    names = [n for n in text.split(",") if n]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated peers from {list(known)}, got {text!r}")
    return names


def _parser():
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    op = sub.add_parser("op", help="time and memory of the op, every backend side by side")
    op.add_argument("--device", type=_device, default="cpu")
    op.add_argument("--configs", default=None,
                    help="comma-separated names (default: all of the device's configs)")
    op.add_argument("--compile-reference", action="store_true",
                    help="also time torch.compile of the reference")
    op.add_argument("--backends", type=_backends, default=None,
                    help="comma-separated peers to time (default: every one available)")
    op.add_argument("--measure-floors", action="store_true",
                    help="measure this machine's floors in this run (python -m bench floors' defaults) "
                         "rather than read floors_<device>.json from --out")
    op.add_argument("--baseline", default=None, metavar="JSON",
                    help="an op_<device>.json of another build on this machine, shown beside this run")
    op.add_argument("--baseline-label", default="baseline",
                    help="what to call the baseline's rows, e.g. the commit it was built from")
    op.add_argument("--warmup", type=whole_number(0), default=3)
    op.add_argument("--repeat", type=whole_number(1), default=10)
    op.add_argument("--out", default=None, help="results folder (default bench/results/<machine>)")
    fl = sub.add_parser("floors", help="this machine's fp32 GEMM rate, copy bandwidth and fma rate")
    fl.add_argument("--device", type=_device, default="cpu")
    fl.add_argument("--gemm-n", type=whole_number(1), default=None,
                    help="matrix size (default: bench/floors.py's PLAN)")
    fl.add_argument("--copy-mib", type=whole_number(1), default=None, help="MiB copied (default: the PLAN's)")
    fl.add_argument("--fma-iters", type=whole_number(1), default=None,
                    help="rounds of the CPU's fma loop, or each CUDA element's chain (default: the PLAN's)")
    fl.add_argument("--warmup", type=whole_number(0), default=3)
    fl.add_argument("--repeat", type=whole_number(1), default=10)
    fl.add_argument("--out", default=None, help="results folder (default bench/results/<machine>)")
    enc = sub.add_parser("encoder", help="GAVE encoder forward+backward of both views: fused vs reference slicing")
    enc.add_argument("--device", type=_device, default="cpu")
    enc.add_argument("--batch", type=whole_number(1), default=None, help="default: 8 on CUDA, 2 on the CPU")
    enc.add_argument("--size", type=whole_number(16, MAX_SIZE), default=128)
    enc.add_argument("--out", default=None, help="results folder (default bench/results/<machine>)")
    sw = sub.add_parser("sweep", help="n_grid x n_group sweep of the op and the encoder, with plots")
    sw.add_argument("--device", type=_device, default="cpu")
    sw.add_argument("--quick", action="store_true", help="tiny sizes, a couple of minutes on a CPU")
    sw.add_argument("--compile-reference", action="store_true")
    sw.add_argument("--out", default=None, help="results folder (default bench/results/<machine>)")
    sw.add_argument("--sizes", type=_sizes, default=None,
                    help="only these op sizes, e.g. 480x640 (a part of the plan)")
    sw.add_argument("--grids", type=_grids, default=None, help="only these n_grid values in the op part, e.g. 4")
    sw.add_argument("--no-encoder", action="store_true", help="skip the encoder part")
    sw.add_argument("--from-json", nargs="+", default=None, metavar="PATH",
                    help="only write the tables and plots of saved sweeps (e.g. a _partial.json); "
                         "several runs of parts of one plan are merged")
    sw.add_argument("--stem", default=None,
                    help="file name stem of what --from-json writes (default: the first file's)")
    ev = sub.add_parser("evaluate", help="gave.evaluate of one checkpoint on real held-out pairs, stage by stage")
    ev.add_argument("--device", type=_device, default="cpu")
    ev.add_argument("--checkpoint", default=COMMITTED_GAVE, help="default: the committed 128x128 GAVE")
    ev.add_argument("--root", default=SEVEN_SCENES,
                    help="an RGB-D sequence in the 3DMatch layout (default: the shared 7-Scenes frames)")
    ev.add_argument("--frames", type=_frames, default="0.7:1", help="the held-out part of the sequence")
    ev.add_argument("--size", type=whole_number(16, MAX_SIZE), default=128)
    ev.add_argument("--limit", type=whole_number(1), default=None, help="the first N pairs only")
    ev.add_argument("--batch-size", type=whole_number(1), default=8)
    ev.add_argument("--baseline", default=None, metavar="JSON",
                    help="an evaluate_<device>.json of another checkout on this machine, shown beside this run")
    ev.add_argument("--baseline-label", default="baseline", help="what to call the baseline, e.g. its commit")
    ev.add_argument("--out", default=None, help="results folder (default bench/results/<machine>)")
    tr = sub.add_parser("train", help="gave.train's step on real pairs: samples/s, peak memory, stage by stage")
    tr.add_argument("--device", type=_device, default="cpu")
    tr.add_argument("--root", default=SEVEN_SCENES,
                    help="an RGB-D sequence in the 3DMatch layout (default: the shared 7-Scenes frames)")
    tr.add_argument("--frames", type=_frames, default="0:0.7", help="the training part of the sequence")
    tr.add_argument("--size", type=whole_number(16, MAX_SIZE), default=128)
    tr.add_argument("--batch-size", type=whole_number(1), default=8)
    tr.add_argument("--model", default="gave", choices=MODELS)
    tr.add_argument("--workers", type=whole_number(0), default=4, help="data-loading processes of the real loader")
    tr.add_argument("--precisions", default=None,
                    help="float32,bfloat16 (default: both on CUDA, float32 on the CPU)")
    tr.add_argument("--warmup", type=whole_number(0), default=5)
    tr.add_argument("--repeat", type=whole_number(1), default=20)
    tr.add_argument("--curve-steps", type=whole_number(0), default=0,
                    help="also record the loss of an N-step run from the initial weights (plotted against "
                         "the baseline's)")
    tr.add_argument("--profile", action="store_true",
                    help="also torch.profiler of fixed-pairs float32 steps: top kernels, launches and host "
                         "synchronisations per step (train_<device>_profile.md)")
    tr.add_argument("--baseline", default=None, metavar="JSON",
                    help="a train_<device>.json of another checkout on this machine, shown beside this run")
    tr.add_argument("--baseline-label", default="baseline", help="what to call the baseline, e.g. its commit")
    tr.add_argument("--out", default=None, help="results folder (default bench/results/<machine>)")
    bgp = sub.add_parser("bilagrid", help="bilateral_slice.bilagrid against lib_bilagrid's formula "
                                          "(and fused-bilagrid on CUDA)")
    bgp.add_argument("--device", type=_device, default="cpu")
    bgp.add_argument("--quick", action="store_true", help="the 600x600 image and N = 250 only")
    bgp.add_argument("--measure-floors", action="store_true",
                     help="measure this machine's floors in this run (python -m bench floors' defaults) "
                          "rather than read floors_<device>.json from --out")
    bgp.add_argument("--warmup", type=whole_number(0), default=2)
    bgp.add_argument("--repeat", type=whole_number(1), default=5)
    bgp.add_argument("--out", default=None, help="results folder (default bench/results/<machine>)")
    sy = sub.add_parser("system", help="this machine, and which CUDA paths a card has measured")
    sy.add_argument("--device", type=_device, default="cpu")
    reg = sub.add_parser("register", help="gave.register's methods frame to frame on real frames: pairs/s each")
    reg.add_argument("--device", type=_device, default="cpu")
    reg.add_argument("--root", default=SEVEN_SCENES,
                     help="an RGB-D sequence in the 3DMatch layout (default: the shared 7-Scenes frames)")
    reg.add_argument("--methods", default=None, help="comma-separated (default: every gave.register method)")
    reg.add_argument("--spacing", type=whole_number(1), default=5, help="files between the frames of a pair")
    reg.add_argument("--warmup", type=whole_number(0), default=2)
    reg.add_argument("--repeat", type=whole_number(1), default=10)
    reg.add_argument("--out", default=None, help="results folder (default bench/results/<machine>)")
    idn = sub.add_parser("identity", help="digests of the native op's outputs and gradients (bit identity of builds)")
    idn.add_argument("--device", type=_device, default="cpu")
    idn.add_argument("--out", default=None, metavar="JSON", help="where this build's digests go")
    idn.add_argument("--compare", nargs=2, default=None, metavar=("OLD", "NEW"),
                     help="two digest files: write the table of what differs (to --markdown)")
    idn.add_argument("--labels", default="old,new", help="what to call OLD and NEW in the table")
    idn.add_argument("--markdown", default=None, metavar="MD", help="with --compare: where the table goes")
    for writer in (op, fl, enc, sw, ev, tr, bgp):
        writer.add_argument("--replace", action="store_true",
                            help="replace the table in --out even where it holds rows (or other settings) this run "
                                 "does not measure")
    return p


def run_register(args):
    import torch

    from gave.register import METHODS

    from . import register, system

    if not os.path.isdir(args.root):
        sys.exit(f"bench register: --root: no folder {args.root} (the shared 7-Scenes frames are not beside this clone)")
    methods = args.methods.split(",") if args.methods else list(METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        sys.exit(f"bench register: --methods: unknown {unknown}; choose from {', '.join(METHODS)}")
    device = torch.device(args.device)
    info = system.describe(device)
    load_before = os.getloadavg()[0]
    result = {"methods": register.run(methods, args.root, device, args.spacing, args.warmup, args.repeat,
                                      lambda m: print(m, file=sys.stderr, flush=True)),
              "system": info, "root": os.path.basename(os.path.normpath(args.root)), "spacing": args.spacing,
              "size": 128, "checkpoint": "gave/weights (the shipped GAVE)",
              "load_average_1min": [load_before, os.getloadavg()[0]]}
    title = (f"# gave.register, frame to frame ({device.type}): {result['root']} every {args.spacing}th file, "
             f"128x128, {args.repeat} pairs a method after {args.warmup} of warm-up")
    load = (f"The machine's load average (1 min) was {load_before:.1f} before and {os.getloadavg()[0]:.1f} after, "
            f"on {os.cpu_count()} cores: where it exceeds them, wall time holds waits for other processes, CPU time not.")
    markdown = "\n".join([title, "", system.markdown_header(info), "", load, "", register.markdown(result["methods"]),
                          ""])
    print(markdown)
    _write(args.out or os.path.join(RESULTS, system.machine_slug(info)), f"register_{device.type}", markdown, result)


def run_floors(args):
    import torch

    from . import floors, system

    device = torch.device(args.device)
    info = system.describe(device)
    plan = {k: v for k, v in (("gemm_n", args.gemm_n), ("copy_mib", args.copy_mib), ("fma_iters", args.fma_iters))
            if v is not None}
    result = floors.measure(device, plan, args.warmup, args.repeat,
                            progress=lambda m: print(f"[bench] {m}", file=sys.stderr, flush=True))
    result["system"] = info
    load = result["load_average_1min"]
    markdown = "\n".join([f"# Floors of this machine ({device.type}): fp32 GEMM, copy bandwidth, fma rate", "",
                          system.markdown_header(info), "",
                          f"Medians of {args.repeat} calls after {args.warmup}. The load average (1 min) was "
                          f"{load[0]:.1f} before and {load[1]:.1f} after, on {os.cpu_count()} cores: where it "
                          "exceeds them, other processes shared the machine and the rates read low.", "",
                          floors.markdown(result), ""])
    print(markdown)
    _write(args.out or os.path.join(RESULTS, system.machine_slug(info)), f"floors_{device.type}", markdown, result,
           args.replace)


def _floors_for(args, device, info, out):
    """(floors, where they came from) for bench op's and bilagrid's x floor column: measured in this
    run with --measure-floors, else the floors table of `out` where it is of this machine."""
    from . import floors

    if args.measure_floors:
        found = floors.measure(device, progress=lambda m: print(f"[bench] {m}", file=sys.stderr, flush=True))
        return dict(found, system=info), "this run (--measure-floors)"
    return floors.load(out, device, info)


def run_bilagrid(args):
    import torch

    from . import bilagrid, floors, system

    device = torch.device(args.device)
    info = system.describe(device)
    out = args.out or os.path.join(RESULTS, system.machine_slug(info))
    found, source = _floors_for(args, device, info, out)
    result = bilagrid.run(device, args.quick, args.warmup, args.repeat,
                          progress=lambda m: print(f"[bench] {m}", file=sys.stderr, flush=True))
    work = {}
    for r in result["rows"]:
        row = bilagrid.Row(r["grid"], r["image"], r["xy"])
        name = f"{row.grid} {row.image} xy {'None' if row.xy == 'centres' else 'explicit'}"
        work[name] = floors.of(bilagrid.work(row), found) if found else bilagrid.work(row)
        floors.annotate(r, work[name])
    result.update(system=info, warmup=args.warmup, repeat=args.repeat,
                  floors={"source": source, "table": found, "configs": work})
    stem = f"bilagrid_{device.type}"
    markdown = "\n".join([f"# bilateral_slice.bilagrid ({device.type}): 3DGS bilateral grids, one grid and one "
                           "image, float32", "", system.markdown_header(info), "",
                           f"Medians of {args.repeat} calls after {args.warmup}; peak: one forward+backward above "
                           "its inputs. vs formula: the formula's time (memory) over the row's; memory: the "
                           "row's over the formula's.", "", bilagrid.markdown(result), "",
                           floors.note(found, source) + " The TV loss has no floor here.", "",
                           "FLOP and byte counts (bench/counts.py) and floors of each row's call (the grid's and "
                           "rgb's gradients):", "", floors.counts_markdown(work, "grid, image, xy"), "",
                           f"Plot: {stem}.png", ""])
    print(markdown)
    _write(out, stem, markdown, result, args.replace)
    bilagrid.plot(result, os.path.join(out, stem + ".png"))


def run_identity(args):
    from . import identity

    if args.compare:
        old, new = (_read_baseline("bench identity", path, "--compare") for path in args.compare)
        labels = args.labels.split(",")
        if len(labels) != 2:
            sys.exit("bench identity: --labels: expected OLD,NEW")
        verdict, table = identity.compare(old["digests"], new["digests"])
        markdown = "\n".join([f"# Bit identity of the native op: {labels[1]} against {labels[0]}", "",
                               f"Devices: {old['system'].get('gpu') or old['system']['cpu']} (both runs). "
                               f"{labels[0]}: commit {old['system'].get('commit')}; {labels[1]}: commit "
                               f"{new['system'].get('commit')}.", "", verdict, "", table, ""])
        print(markdown)
        if args.markdown:
            with open(args.markdown, "w", encoding="utf-8") as f:
                f.write(markdown)
        sys.exit(0 if verdict.startswith("All") else 1)
    if not args.out:
        sys.exit("bench identity: give --out JSON (this build's digests) or --compare OLD NEW")
    import torch

    from . import system

    device = torch.device(args.device)
    result = {"system": system.describe(device), "bilateral_slice": identity.bilateral_slice.__file__,
              "digests": identity.digests(device, progress=lambda m: print(f"[bench] {m}", file=sys.stderr))}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    print(f"[bench] wrote {len(result['digests'])} cases to {args.out}", file=sys.stderr)


def run_train(args):
    import torch

    from gave.config import DataConfig, TrainConfig

    from . import system, train

    baseline = _read_baseline("bench train", args.baseline)
    device = torch.device(args.device)
    precisions = (args.precisions.split(",") if args.precisions
                  else list(train.PRECISIONS) if device.type == "cuda" else ["float32"])
    unknown = [p for p in precisions if p not in train.PRECISIONS]
    if unknown:
        sys.exit(f"bench train: --precisions: unknown {unknown}; choose from {list(train.PRECISIONS)}")
    if device.type != "cuda" and "bfloat16" in precisions:
        sys.exit("bench train: --precisions bfloat16 is the trainer's --amp, which needs a CUDA device")
    if not os.path.isdir(args.root):
        sys.exit(f"bench train: --root: no folder {args.root} (the shared 7-Scenes frames are not beside this clone)")
    info = system.describe(device)
    config = TrainConfig(model=args.model, batch_size=args.batch_size, workers=args.workers,
                         data=DataConfig(dataset="3dmatch", root=args.root, frames=args.frames, size=args.size))
    result = train.run(config, device, precisions, args.warmup, args.repeat, args.curve_steps,
                       progress=lambda m: print(f"[bench] {m}", file=sys.stderr, flush=True))
    result.update(system=info, model=args.model, batch_size=args.batch_size, size=args.size, frames=args.frames,
                  warmup=args.warmup, repeat=args.repeat, workers=args.workers)
    title = (f"# gave.train's step ({device.type}): {args.model}, batch {args.batch_size}, {args.size}x{args.size}, "
             f"{os.path.basename(os.path.normpath(args.root))} frames {args.frames}")
    text = [title, "", system.markdown_header(info), "",
            f"Medians of {args.repeat} steps after {args.warmup}; the real loader with {args.workers} workers.", "",
            train.markdown(result, baseline, args.baseline_label), ""]
    out = args.out or os.path.join(RESULTS, system.machine_slug(info))
    stem = f"train_{device.type}"
    if result.get("curve"):
        from .writer import check

        check(os.path.join(out, stem + ".json"), result, args.replace)  # before the plot beside it
        os.makedirs(out, exist_ok=True)
        train.plot_curves(result, baseline, args.baseline_label, os.path.join(out, stem + "_loss.png"))
        text += [f"Loss curves of {args.curve_steps} steps (same seed and data): {stem}_loss.png", ""]
    if baseline:
        result["baseline"] = dict(baseline, label=args.baseline_label)
    markdown = "\n".join(text)
    print(markdown)
    _write(out, stem, markdown, result, args.replace)
    if args.profile:
        prof = train.profile(config, device, progress=lambda m: print(f"[bench] {m}", file=sys.stderr, flush=True))
        markdown = "\n".join([title + ": profile", "", system.markdown_header(info), "",
                               train.profile_markdown(prof), ""])
        print(markdown)
        _write(out, stem + "_profile", markdown, dict(prof, system=info), args.replace)


def _read_baseline(command, path, flag="--baseline", needs=None):
    """The results JSON `path` names (None for none), a dict with the entries `needs`
    (default: those the command's baseline tables read); what is wrong with it is one line
    naming the flag and the file."""
    if not path:
        return None
    needs = needs if needs is not None else BASELINE_NEEDS[command]
    if not os.path.isfile(path):
        sys.exit(f"{command}: {flag}: no file {path}")
    try:
        with open(path, encoding="utf-8") as f:
            result = json.load(f)
    except (OSError, UnicodeDecodeError, ValueError) as e:
        sys.exit(f"{command}: {flag}: {path} is not a results JSON ({e})")
    missing = [k for k in needs if not isinstance(result, dict) or k not in result]
    if missing:
        sys.exit(f"{command}: {flag}: {path} has no {', '.join(repr(k) for k in missing)}: not a results JSON of "
                 f"{command}")
    return result


# What each command's comparison with a --baseline reads of it.
BASELINE_NEEDS = {"bench op": ("rows",), "bench train": ("rows", "stages"),
                  "bench evaluate": ("stages", "wall_s", "metrics"), "bench identity": ("system", "digests")}


def run_evaluate(args):
    import torch

    from gave.config import DataConfig

    from . import evaluate, system

    if not os.path.isfile(args.checkpoint):
        sys.exit(f"bench evaluate: --checkpoint: no file {args.checkpoint}")
    if not os.path.isdir(args.root):
        sys.exit(f"bench evaluate: --root: no folder {args.root} (the shared 7-Scenes frames are not beside this clone)")
    baseline = _read_baseline("bench evaluate", args.baseline)
    device = torch.device(args.device)
    info = system.describe(device)
    data = DataConfig(dataset="3dmatch", root=args.root, frames=args.frames, size=args.size)
    result = evaluate.run(args.checkpoint, data, device, args.limit, args.batch_size)
    result.update(system=info, checkpoint=os.path.relpath(args.checkpoint, os.path.join(HERE, "..")),
                  frames=args.frames, size=args.size)
    title = (f"# gave.evaluate, stage by stage ({device.type}): {os.path.basename(args.checkpoint)}, "
             f"{result['pairs']} pairs of {os.path.basename(os.path.normpath(args.root))} frames {args.frames} "
             f"at {args.size}x{args.size}, boosted alignment, batch {args.batch_size}")
    text = [title, "", system.markdown_header(info), "",
            evaluate.markdown(result, baseline, args.baseline_label), ""]
    if baseline:
        result["baseline"] = dict(baseline, label=args.baseline_label)
    markdown = "\n".join(text)
    print(markdown)
    out = args.out or os.path.join(RESULTS, system.machine_slug(info))
    _write(out, f"evaluate_{device.type}", markdown, result, args.replace)


def run_sweep(args):
    import torch

    from . import sweep, system

    if args.from_json:
        runs = []
        for path in args.from_json:
            with open(path, encoding="utf-8") as f:
                runs.append(json.load(f))
        result = sweep.merge(runs)
        result["headline"] = sweep.headline(result["encoder"])
        first = args.from_json[0]
        stem = args.stem or os.path.basename(first).removesuffix(".json").removesuffix("_partial")
        _render_sweep(result, args.out or os.path.dirname(os.path.abspath(first)), stem, args.replace)
        return
    sizes, grids = args.sizes, args.grids
    device = torch.device(args.device)
    info = system.describe(device)
    stem = f"sweep_{device.type}" + ("_quick" if args.quick else "")
    if sizes or args.no_encoder:  # a part of the plan: its own files (merge them with --from-json)
        stem += "_" + ("-".join(f"{h}x{w}" for h, w in sizes) if sizes else "op")
    if grids:
        stem += "_grid" + "-".join(map(str, grids))
    out = args.out or os.path.join(RESULTS, system.machine_slug(info))

    def partial(result):  # what a run cut short leaves behind
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, stem + "_partial.json"), "w", encoding="utf-8") as f:
            json.dump(dict(result, system=info), f, indent=2)

    result = sweep.run(device, quick=args.quick, compile_reference=args.compile_reference,
                       progress=lambda m: print(f"[bench] {m}", file=sys.stderr, flush=True), partial=partial,
                       sizes=sizes, encoder_part=not args.no_encoder, grids=grids)
    result["system"] = info
    _render_sweep(result, out, stem, args.replace)
    os.remove(os.path.join(out, stem + "_partial.json"))


def _render_sweep(result, out, stem, replace=False):
    from . import sweep, system

    markdown = "\n".join([f"# n_grid x n_group sweep ({result['system']['device']})", "",
                          system.markdown_header(result["system"]), "", sweep.markdown(result), ""])
    print(markdown)
    _write(out, stem, markdown, result, replace)
    sweep.plot(result, os.path.join(out, stem + ".png"))
    sweep.plot_op(result, os.path.join(out, stem + "_op.png"))
    print(f"[bench] wrote {os.path.join(out, stem)}.png and {stem}_op.png", file=sys.stderr)


def _write(out, stem, markdown, result, replace=False):
    """stem.md and stem.json in `out`, and the table's line in its system.txt (bench.writer:
    never an empty table, never one replacing a larger one unless --replace)."""
    from .writer import write

    write(out, stem, markdown, result, replace)


def run_encoder(args):
    import torch

    from . import encoder, system

    device = torch.device(args.device)
    B = args.batch or (8 if device.type == "cuda" else 2)
    info = system.describe(device)
    rows = encoder.run(device, B, args.size)
    markdown = "\n".join([f"# GAVE encoder benchmark ({device.type})", "", system.markdown_header(info),
                          "", encoder.markdown(rows), ""])
    print(markdown)
    _write(args.out or os.path.join(RESULTS, system.machine_slug(info)), f"encoder_{device.type}",
           markdown, {"system": info, "rows": rows}, args.replace)


def run_op(args):
    import torch

    from . import configs, counts, floors, op, system

    device = torch.device(args.device)
    table = configs.configs_for(device.type)
    names = args.configs.split(",") if args.configs else list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        sys.exit(f"unknown config(s) {unknown}; choose from {list(table)}")
    backends = args.backends
    if backends:
        here = {p.label for n in names for p in op.peers(device, args.compile_reference, table[n])}
        absent = [b for b in backends if b not in here]
        if absent:  # they would measure nothing
            without = "" if args.compile_reference else ", without --compile-reference"
            sys.exit(f"bench op: --backends: {absent} cannot run here ({device.type}, configs {names}{without}); "
                     f"available: {sorted(here)}")
    baseline = _read_baseline("bench op", args.baseline)
    info = system.describe(device)
    out = args.out or os.path.join(RESULTS, system.machine_slug(info))
    found, source = _floors_for(args, device, info, out)
    rows = []
    for name in names:
        cfg = table[name]
        rows += op.run_config(cfg, device, compile_reference=args.compile_reference,
                              warmup=args.warmup, repeat=args.repeat, backends=backends,
                              progress=lambda m: print(f"[bench] {m}", file=sys.stderr, flush=True))
    text = [f"# bilateral_slice op benchmark ({device.type})", "", system.markdown_header(info), ""]
    text += [f"- {table[n].label()}" for n in names] + [""]
    shown = rows
    if baseline:
        shown = op.with_baseline(rows, baseline["rows"], args.baseline_label)
        text += [op.baseline_note(baseline, args.baseline_label), ""]
    work = {n: floors.of(counts.op(table[n]), found) if found else counts.op(table[n]) for n in names}
    for r in shown:  # the baseline's rows too: the same work on the same machine
        if "error" not in r:
            floors.annotate(r, work.get(r["config"]))
    text += [op.markdown(shown, gpu=device.type == "cuda"), "", floors.note(found, source), "",
             "FLOP and byte counts (bench/counts.py) and floors of each configuration, float32:", "",
             floors.counts_markdown(work)]
    if baseline:
        text += ["", op.baseline_markdown(rows, baseline["rows"], args.baseline_label)]
    result = {"system": info, "configs": {n: vars(table[n]) for n in names}, "rows": rows,
              "floors": {"source": source, "table": found, "configs": work}}
    if baseline:
        result["baseline"] = {"label": args.baseline_label, "system": baseline.get("system"),
                              "rows": baseline["rows"]}
    markdown = "\n".join(text) + "\n"
    print(markdown)
    _write(out, f"op_{device.type}", markdown, result, args.replace)


def main():
    from .writer import RefusedWrite

    from gave.errors import environment_problem

    args = _parser().parse_args()
    problem = environment_problem()
    if problem:
        print(f"python -m bench: error: {problem}", file=sys.stderr)
        sys.exit(2)
    try:
        _run(args)
    except RefusedWrite as e:
        sys.exit(f"bench {args.command}: {e}")


def _run(args):
    if args.command == "op":
        run_op(args)
    elif args.command == "floors":
        run_floors(args)
    elif args.command == "encoder":
        run_encoder(args)
    elif args.command == "sweep":
        run_sweep(args)
    elif args.command == "evaluate":
        run_evaluate(args)
    elif args.command == "train":
        run_train(args)
    elif args.command == "identity":
        run_identity(args)
    elif args.command == "bilagrid":
        run_bilagrid(args)
    elif args.command == "system":
        from . import system

        print(system.report(args.device))
    elif args.command == "register":
        run_register(args)


if __name__ == "__main__":
    main()
