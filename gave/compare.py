"""The paper's central comparison in miniature: python -m gave.compare

GAVE (fusion "llt") against the paper's baselines UR&R (RGB) and UR&R (RGB-D) (UR&R's
encoder on RGB and on RGB-D, gave.urr), and the fusion ablations "concat" (GAVE's encoder
on RGB-D concatenated at the input), "none" and "affine", each trained unsupervised with
the same budget and seeds, evaluated by the same code (boosted alignment) on held-out
pairs of each dataset, with SIFT + RANSAC, the identity pose and (where open3d is
installed) Open3D's odometry and FPFH + RANSAC, each also refined by ICP, as rows; with
--refine icp every method and baseline has its "+ ICP" row. Writes per-run records, mean
and spread over seeds (Markdown + JSON) and CDF plots of rotation and translation errors
into --out."""

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np
import torch

from . import evaluate, open3d_baselines, refinement
from .checkpoint import LAST, load_model, pick_device
from .clone import SEVEN_SCENES
from .config import MAX_SIZE, DataConfig, TrainConfig, device_flag, whole_number
from .data import InMemory, build_dataset
from .errors import add_debug_flag, reported
from .run_folder import require_writable
from .train import train, training_set

# key -> (row name, model, fusion)
METHODS = {"gave": ("GAVE", "gave", "llt"), "urr-rgb": ("UR&R (RGB)", "urr-rgb", "llt"),
           "urr-rgbd": ("UR&R (RGB-D)", "urr-rgbd", "llt"), "gave-concat": ("GAVE, fusion concat", "gave", "concat"),
           "none": ("GAVE, fusion none", "gave", "none"), "affine": ("GAVE, fusion affine", "gave", "affine")}
DEFAULT_METHODS = ("gave", "urr-rgb", "urr-rgbd", "gave-concat", "none", "affine")
DATASETS = {
    # name -> (training pairs, held-out pairs); the 7-Scenes root comes from --7scenes-root
    "synthetic": (DataConfig(dataset="synthetic", split="train", scenes=64, pairs_per_scene=8),
                  DataConfig(dataset="synthetic", split="test", scenes=16, pairs_per_scene=4)),
    "7scenes": (DataConfig(dataset="3dmatch", frames="0:0.7"), DataConfig(dataset="3dmatch", frames="0.7:1")),
}
KEYS = ("rotation_mean", "rotation_median", "rotation_acc@5", "rotation_acc@10", "translation_mean",
        "translation_median", "translation_acc@5", "translation_acc@10", "chamfer_mean", "chamfer_median",
        "feature_match_recall", "correspondence_acc@4px")


def data_configs(dataset, args):
    """(training, held-out) DataConfig of a dataset at the run's size and roots."""
    root = args.root_7scenes if dataset == "7scenes" else None
    return tuple(dataclasses.replace(d, size=args.size, root=root) for d in DATASETS[dataset])


def train_config(dataset, method, seed, args, device):
    _, model, fusion = METHODS[method]
    out = os.path.join(args.runs, dataset, method, f"seed{seed}")
    return TrainConfig(model=model, fusion=fusion, data=data_configs(dataset, args)[0], batch_size=args.batch_size,
                       steps=args.steps, seed=seed, device=str(device), amp=args.amp, out=out, log_every=10,
                       checkpoint_every=args.steps, workers=args.workers, cache=True, overwrite=args.overwrite)


def run_one(dataset, method, seed, args, device, pairs=None):
    config = train_config(dataset, method, seed, args, device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    train(config, progress=not args.quiet, dataset=pairs)
    wall = time.perf_counter() - start
    peak = torch.cuda.max_memory_allocated() if device.type == "cuda" else None
    return {"dataset": dataset, "method": METHODS[method][0], "seed": seed, "steps": args.steps, "batch_size": args.batch_size,
            "size": args.size, "train_wall_s": wall, "peak_bytes": peak, "checkpoint": os.path.join(config.out, LAST),
            "config": dataclasses.asdict(config)}


def held_out(dataset, args):
    data = build_dataset(data_configs(dataset, args)[1], seed=0)
    if args.limit:
        data = torch.utils.data.Subset(data, range(min(args.limit, len(data))))
    return InMemory(data, args.workers, progress=not args.quiet, desc=f"{dataset}: held-out pairs")


def aggregate(records):
    """Mean and standard deviation over seeds of each metric, per (dataset, method)."""
    out = {}
    for r in records:
        out.setdefault((r["dataset"], r["method"]), []).append(r["metrics"])
    table = {}
    for (dataset, method), runs in out.items():
        entry = {"seeds": len(runs)}
        for k in KEYS:
            vals = [m[k] for m in runs if k in m]
            if vals:
                entry[k] = {"mean": float(np.mean(vals)), "std": float(np.std(vals))}
        table.setdefault(dataset, {})[method] = entry
    return table


def ordering(table):
    """Is the paper's ordering (GAVE < UR&R RGB-D < UR&R RGB in mean rotation error) seen?"""
    verdict = {}
    for dataset, rows in table.items():
        names = ("GAVE", "UR&R (RGB-D)", "UR&R (RGB)")
        if not all(n in rows for n in names):
            continue
        errs = [rows[n]["rotation_mean"]["mean"] for n in names]
        verdict[dataset] = {"rotation_mean": dict(zip(names, errs)), "holds": errs[0] < errs[1] < errs[2],
                            "gave_vs_urr_rgb_pct": 100 * (errs[0] / errs[2] - 1)}
    return verdict


def markdown(table, verdict, args, device):
    lines = [f"# GAVE vs UR&R, miniature ({args.steps} steps of batch {args.batch_size} at {args.size}x{args.size}, "
             f"seeds {args.seeds}, {device})", "",
             "Mean ± standard deviation over seeds; rotation in degrees, translation in cm, Chamfer x 1e-3, "
             "accuracies in percent; boosted alignment (100 x 20)."
             + (f" A row '... + ICP' is its method's poses refined by point-to-plane ICP (--refine {args.refine})."
                if args.refine != "none" else ""), ""]
    for dataset, rows in table.items():
        lines += [f"## {dataset}", "", "| method | seeds | " + " | ".join(KEYS) + " |", "|" + "---|" * (len(KEYS) + 2)]
        for method, e in rows.items():
            cells = [f"{e[k]['mean']:.2f} ± {e[k]['std']:.2f}" if k in e else "-" for k in KEYS]
            lines.append(f"| {method} | {e['seeds']} | " + " | ".join(cells) + " |")
        if dataset in verdict:
            v = verdict[dataset]
            lines += ["", f"Paper's ordering GAVE < UR&R (RGB-D) < UR&R (RGB) in mean rotation error: "
                      f"{'holds' if v['holds'] else 'does not hold'} here "
                      f"(GAVE {v['gave_vs_urr_rgb_pct']:+.1f}% against UR&R RGB)."]
        lines.append("")
    return "\n".join(lines)


def plot_cdfs(per_pair, path):
    """Error CDFs per method (all seeds pooled), rotation and translation, one row per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = list(per_pair)
    fig, axes = plt.subplots(len(datasets), 2, figsize=(11, 4 * len(datasets)), squeeze=False)
    for i, dataset in enumerate(datasets):
        for j, (key, label, limit) in enumerate((("rotation", "rotation error (degrees)", 30),
                                                 ("translation", "translation error (cm)", 60))):
            ax = axes[i][j]
            everything = []
            for method, errs in per_pair[dataset].items():
                e = np.sort(np.asarray(errs[key]))
                everything.append(e)
                ax.plot(e, np.arange(1, len(e) + 1) / len(e), label=method)
            # Up to the largest error seen (easy pairs would otherwise crowd into the left edge).
            seen = float(np.concatenate(everything).max()) if everything else limit
            ax.set_xlim(0, min(limit, max(1.0, 1.05 * seen)))
            ax.set_ylim(0, 1)
            ax.set_xlabel(label)
            ax.set_ylabel("share of pairs")
            ax.set_title(dataset)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _parser():
    p = argparse.ArgumentParser(prog="python -m gave.compare", description=__doc__.split("\n\n")[0])
    p.add_argument("--datasets", default="synthetic,7scenes", help=f"from {list(DATASETS)}")
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS), help=f"from {list(METHODS)}")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=whole_number(1), default=300)
    p.add_argument("--batch-size", type=whole_number(1), default=8)
    p.add_argument("--size", type=whole_number(16, MAX_SIZE), default=128)
    p.add_argument("--device", type=device_flag, default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--amp", action="store_true")
    p.add_argument("--runs", default="runs/compare", help="checkpoints and training logs")
    p.add_argument("--out", default="results/comparison", help="tables, JSON and plots")
    p.add_argument("--7scenes-root", dest="root_7scenes", default=SEVEN_SCENES,
                   help="the 7-Scenes sequence in the 3DMatch layout (default: the shared data beside a clone)")
    p.add_argument("--overwrite", action="store_true", help="train again where --runs holds runs of this plan")
    p.add_argument("--limit", type=whole_number(1), default=None, help="evaluate the first N held-out pairs only")
    p.add_argument("--workers", type=whole_number(0), default=0, help="data-loading processes (pairs are loaded once)")
    p.add_argument("--quiet", action="store_true", help="no per-run progress bars")
    p.add_argument("--baselines", default=None,
                   help=f"comma-separated rows from {list(BASELINE_ROWS)} ('' for none; default: sift and identity, "
                        f"and the Open3D ones where open3d is installed)")
    refinement.add_flag(p, refinement.ROWS_HELP)
    return add_debug_flag(p)


# Baselines' rows: --baselines name -> row name.
BASELINE_ROWS = {"sift": "SIFT + RANSAC", "identity": "identity", **open3d_baselines.LABELS}


def baseline_methods(names, device, refine="none"):
    """{row name: evaluate() method} of the baselines named (keys of BASELINE_ROWS), with
    refine "icp" each followed by its "+ ICP" row (evaluate.with_refined: an Open3D one's
    is its "+icp" baseline's row)."""
    rows = {BASELINE_ROWS[name]: method for name, method in evaluate.methods_for({}, names, device).items()}
    return evaluate.with_refined(rows, refine)


def run(argv=None):
    """The command line's work; returns (table, ordering verdict)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.size % 8:
        parser.error(f"argument --size: must be a multiple of 8, got {args.size}")
    datasets = [d for d in args.datasets.split(",") if d]
    methods = [m for m in args.methods.split(",") if m]
    for flag, names, known in (("--datasets", datasets, DATASETS), ("--methods", methods, METHODS)):
        bad = [n for n in names if n not in known]
        if bad or (flag == "--datasets" and not names) or len(set(names)) < len(names):
            parser.error(f"argument {flag}: {f'unknown {bad}; ' if bad else ''}expected distinct names from "
                         f"{list(known)}, got {','.join(names)!r}")
    if "7scenes" in datasets and not os.path.isdir(args.root_7scenes):
        raise SystemExit(f"7scenes: the sequence is not at {args.root_7scenes}; pass --7scenes-root "
                         "or --datasets synthetic")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0 or len(set(seeds)) < len(seeds):
        parser.error(f"argument --seeds: expected distinct whole numbers >= 0 separated by commas, got {args.seeds!r}")
    if args.baselines is None:
        baselines = ["sift", "identity"] + (list(open3d_baselines.NAMES) if open3d_baselines.available() else [])
    else:
        baselines = [b for b in args.baselines.split(",") if b]
    unknown = [b for b in baselines if b not in BASELINE_ROWS]
    if unknown:
        parser.error(f"argument --baselines: unknown {unknown}; choose from {list(BASELINE_ROWS)}")
    if len(set(baselines)) < len(baselines):
        parser.error(f"argument --baselines: each once, got {args.baselines!r}")
    if any(b in open3d_baselines.NAMES for b in baselines):
        try:
            open3d_baselines.require()
        except ImportError as e:
            parser.error(f"argument --baselines: {e}")
    try:
        refinement.require(args.refine)
    except ImportError as e:
        parser.error(f"argument --{e}")
    device = pick_device(args.device)
    if args.amp and device.type != "cuda":
        parser.error(f"argument --amp: needs a CUDA device (bfloat16 autocast), not {device}")
    for folder, option in ((args.out, "--out"), (args.runs, "--runs")):  # before the work, not after it
        require_writable(folder, option)
    records, per_pair = [], {}
    total = len(datasets) * len(methods) * len(seeds)
    for dataset in datasets:
        test = held_out(dataset, args)
        per_pair[dataset] = {}
        pairs = {}  # seed -> the training pairs, loaded once for all methods
        for method in methods:
            name = METHODS[method][0]
            pooled = {}  # row (the method's, and with --refine its refined one): errors of every seed's pairs
            for seed in seeds:
                done = sum("train_wall_s" in r for r in records)  # the training runs so far
                print(f"[compare] {done + 1}/{total}: {dataset} / {method} / seed {seed}", file=sys.stderr)
                if seed not in pairs:
                    pairs[seed] = training_set(train_config(dataset, method, seed, args, device),
                                               progress=not args.quiet)
                rec = run_one(dataset, method, seed, args, device, pairs[seed])
                model = load_model(rec["checkpoint"]).to(device)
                rows = evaluate.with_refined({name: evaluate.ModelMethod(model, "boost", seed)}, args.refine)
                results = evaluate.evaluate(rows, test, device, progress=False, per_pair=True)
                for row, res in results.items():
                    for k in ("rotation", "translation"):
                        pooled.setdefault(row, {"rotation": [], "translation": []})[k] += res["per_pair"][k]
                    metrics = {k: v for k, v in res.items() if k != "per_pair"}
                    if row == name:
                        rec["metrics"] = metrics
                        records.append(rec)
                    else:  # the refined poses of this run's model
                        records.append({"dataset": dataset, "method": row, "seed": seed, "refine": args.refine,
                                        "refines": name, "checkpoint": rec["checkpoint"], "metrics": metrics})
                with open(os.path.join(args.out, "runs.json"), "w", encoding="utf-8") as f:  # after every run: nothing lost
                    json.dump(records, f, indent=2)
            per_pair[dataset].update(pooled)
        base = evaluate.evaluate(baseline_methods(baselines, device, args.refine), test, device, progress=False,
                                 per_pair=True)
        for name, res in base.items():
            per_pair[dataset][name] = {k: res["per_pair"][k] for k in ("rotation", "translation")}
            records.append({"dataset": dataset, "method": name, "seed": None,
                            "metrics": {k: v for k, v in res.items() if k != "per_pair"}})
    table = aggregate(records)
    verdict = ordering(table)
    md = markdown(table, verdict, args, device)
    with open(os.path.join(args.out, "comparison.md"), "w", encoding="utf-8") as f:
        f.write(md)
    with open(os.path.join(args.out, "comparison.json"), "w", encoding="utf-8") as f:
        json.dump({"table": table, "ordering": verdict, "args": vars(args), "device": str(device),
                   "torch": torch.__version__, "per_pair": per_pair}, f, indent=2)
    with open(os.path.join(args.out, "runs.json"), "w", encoding="utf-8") as f:
        json.dump(records, f, indent=2)
    plot_cdfs(per_pair, os.path.join(args.out, "error_cdfs.png"))
    evaluate.print_text(md)
    print(f"[compare] wrote {args.out}/comparison.md, comparison.json, runs.json, error_cdfs.png", file=sys.stderr)
    return table, verdict


@reported("python -m gave.compare")
def main(argv=None):
    run(argv)


if __name__ == "__main__":
    main()
