"""Evaluation: python -m gave.evaluate --checkpoint runs/gave/last.pt --baselines identity,sift

Every method (trained checkpoints, the authors' released GAVE checkpoints, and the
identity, oracle, SIFT + RANSAC and Open3D baselines) runs on the same pairs, and with
--refine icp each also refined by ICP (a row "NAME + ICP" after its own); prints the
paper's Table 1 (pose and Chamfer accuracies and errors) and Table 2 (feature match
recall, correspondence accuracy) layouts as Markdown and writes them as JSON and CSV."""

import argparse
import csv
import hashlib
import json
import os
import re
import sys

import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from . import metrics, open3d_baselines, refinement
from bilateral_slice import BACKENDS

from .checkpoint import load_model, pick_device
from .config import ConfigError, DataConfig, add_options, data_from_args, device_flag, whole_number
from .data import build_dataset
from .geometry import backproject
from .errors import add_debug_flag, reported
from .pipeline import ALIGNMENTS
from .run_folder import require_writable
from .sift import ransac_rigid, sift_matches

BASELINES = ("identity", "oracle", "sift") + open3d_baselines.NAMES
OPEN3D_RESOLUTIONS = ("eval", "full")
# What evaluation reads by default: held-out synthetic scenes.
EVAL_DATA = DataConfig(split="test", scenes=16, pairs_per_scene=4)


def _pixel_centres(idx, W):
    return torch.stack([(idx % W).float() + 0.5, torch.div(idx, W, rounding_mode="floor").float() + 0.5], -1)


class ViewFeatures:
    """model.features of a batch's two views, each distinct view through the encoder once:
    a sequence's pairs share frames (frame j is view 1 of the pair from j - spacing and
    view 0 of the pair to j + spacing), so they need about half the encodings. It keeps
    the views of the batch before (pairs come in sequence order), known by a hash of their
    rgb and depth (BLAKE2b). The model must not change while it is used."""

    def __init__(self, model):
        self.model, self.known = model, {}  # {hash of a view: its features}

    @staticmethod
    def _key(rgb, depth):
        h = hashlib.blake2b(rgb.cpu().numpy().tobytes(), digest_size=16)
        h.update(depth.cpu().numpy().tobytes())
        return h.digest()

    def __call__(self, b):
        B = b["rgb0"].shape[0]
        views = [(b[f"rgb{v}"][k], b[f"depth{v}"][k]) for v in (0, 1) for k in range(B)]
        keys = [self._key(*view) for view in views]
        new = {}  # hash: the first of the views not seen before
        for key, view in zip(keys, views):
            if key not in self.known:
                new.setdefault(key, view)
        known = dict(self.known)
        if new:
            rgb, depth = (torch.stack([view[j] for view in new.values()]) for j in (0, 1))
            known.update(zip(new, self.model.features(rgb, depth)))
        feats = torch.stack([known[key] for key in keys])
        self.known = {key: known[key] for key in keys}
        return feats[:B], feats[B:]


class ModelMethod:
    """A Registration model as an evaluate() method; alignment names the randomized
    Procrustes' subsets (gave.pipeline.ALIGNMENTS: "boost", the paper's evaluation, or
    "train", those of training). Each distinct frame goes through the encoder once
    (ViewFeatures)."""

    def __init__(self, model, alignment="boost", seed=0):
        if alignment not in ALIGNMENTS:
            raise ValueError(f"alignment must be one of {sorted(ALIGNMENTS)}, got {alignment!r}")
        self.model, self.alignment, self.seed = model.eval(), alignment, seed
        self.view_features = ViewFeatures(self.model)

    @torch.no_grad()
    def __call__(self, b, batch_index):
        g = torch.Generator().manual_seed(self.seed + batch_index)
        out = self.model(b["rgb0"], b["depth0"], b["rgb1"], b["depth1"], b["K"], alignment=self.alignment,
                         generator=g, features=self.view_features(b))
        H, W = b["depth0"].shape[2:]
        p0, p1 = backproject(b["depth0"], b["K"]), backproject(b["depth1"], b["K"])
        take = lambda p, i: p.gather(1, i[..., None].expand(*i.shape, 3))  # noqa: E731
        # Matches at pixels without depth have no 3-D point: they are left out (none correct).
        has_depth = lambda d, i: (d[:, 0].flatten(1) > 0).gather(1, i)  # noqa: E731
        valid = has_depth(b["depth0"], out["idx0"]) & has_depth(b["depth1"], out["idx1"])
        matches = [(take(p0, out["idx0"])[k][valid[k]], take(p1, out["idx1"])[k][valid[k]],
                    _pixel_centres(out["idx1"][k], W)[valid[k]]) for k in range(len(p0))]
        return out["Rt"], matches


def fixed_pose_method(kind):
    """The "oracle" (the true pose) or "identity" baseline as an evaluate() method."""
    def method(b, batch_index):
        B = b["Rt"].shape[0]
        Rt = b["Rt"] if kind == "oracle" else torch.eye(3, 4, device=b["Rt"].device).expand(B, 3, 4)
        return Rt, None
    return method


def sift_method(seed):
    """SIFT + RANSAC as an evaluate() method, its RANSAC seeded per pair."""
    def method(b, batch_index):
        Rts, matches = [], []
        for k in range(b["Rt"].shape[0]):
            p0, p1, uv1 = sift_matches(b["rgb0"][k], b["depth0"][k], b["rgb1"][k], b["depth1"][k], b["K"][k])
            g = torch.Generator().manual_seed(seed + batch_index * 1000 + k)
            Rts.append(ransac_rigid(p0, p1, generator=g).to(b["Rt"].device))
            matches.append((p0, p1, uv1))
        return torch.stack(Rts), matches
    return method


def open3d_method(name, seed, resolution="eval"):
    """An Open3D baseline (gave.open3d_baselines.NAMES) as an evaluate() method, on the pairs
    at the evaluation size or (resolution "full") at the frames' own resolution; one
    named "+icp" is its baseline's method Refined."""
    base, refine = refinement.split(name)
    if refine != "none":
        return Refined(open3d_method(base, seed, resolution), refine)

    def method(b, batch_index):
        pairs = b["full"] if resolution == "full" else b
        Rts = [torch.tensor(open3d_baselines.register(
            name, pairs["rgb0"][k], pairs["depth0"][k], pairs["rgb1"][k], pairs["depth1"][k], pairs["K"][k],
            seed + batch_index * 1000 + k)) for k in range(b["Rt"].shape[0])]
        return torch.stack(Rts), None
    method.resolution = resolution  # where a refinement of its poses takes its points
    return method


class Refined:
    """A method's poses refined (gave.refinement: "icp") as an evaluate() method: each pair's
    pose refined on the points of the pairs the method ran on (its `resolution`: "full"
    for an Open3D baseline at the frames' own, else those of the batch). It returns no
    matches: the correspondences are the method's (its own Table 2 row)."""

    def __init__(self, method, refine):
        refinement.require(refine)  # here, not at the first pair: icp without open3d is named before any work
        if refine == "none":
            raise ValueError("Refined: refine 'none' refines nothing; use the method itself")
        self.method, self.refine = method, refine
        self.resolution = getattr(method, "resolution", "eval")

    def refined(self, b, output):
        """(Rt (B, 3, 4) float64, None): the poses of the method's output (Rt, matches) on
        the batch b, refined."""
        Rt = output[0].detach().cpu().double()
        pairs = b["full"] if self.resolution == "full" else b
        out = []
        for k in range(len(Rt)):
            p0, p1 = (open3d_baselines.points(pairs[f"depth{v}"][k], pairs["K"][k]) for v in (0, 1))
            out.append(torch.tensor(refinement.refine_pose(self.refine, p0, p1, Rt[k].numpy())))
        return torch.stack(out), None

    def __call__(self, b, batch_index):
        return self.refined(b, self.method(b, batch_index))


def with_refined(methods, refine, rows=None):
    """methods ({row: evaluate() method}) with, after each row (of `rows`; default every
    one) that is not refined yet, that row's method Refined by `refine` as the row
    gave.refinement.row names ("GAVE" -> "GAVE + ICP"); none where that refinement of the
    method is a row already (o3d-fpfh beside o3d-fpfh+icp). Refine "none" adds nothing. A
    new row's name taken by another row is a ConfigError."""
    refinement.check(refine)
    if refine == "none":
        return dict(methods)
    already = {id(m.method) for m in methods.values() if isinstance(m, Refined) and m.refine == refine}
    out = {}
    for name, method in methods.items():
        out[name] = method
        if (rows is None or name in rows) and not isinstance(method, Refined) and id(method) not in already:
            new = refinement.row(name, refine)
            if new in methods:
                raise ConfigError(f"--refine {refine}: the row {name!r} refined is the row {new!r}, a name another "
                                  f"row has: name the rows otherwise (--checkpoint NAME=PATH)")
            out[new] = Refined(method, refine)
    return out


def _output(method, b, batch_index, outputs):
    """method's (Rt, matches) on the batch, each method run once a batch (outputs: {id of a
    method: its output}): a Refined row refines the very poses of its method's row, which
    a second run could change (Open3D's RANSAC runs on several threads)."""
    if id(method) not in outputs:
        outputs[id(method)] = (method.refined(b, _output(method.method, b, batch_index, outputs))
                               if isinstance(method, Refined) else method(b, batch_index))
    return outputs[id(method)]


def evaluate(methods, dataset, device, batch_size=8, progress=True, per_pair=False):
    """{method: flat dict of the paper's metrics} over every pair of `dataset` (with
    per_pair, also "per_pair": each pair's rotation, translation and Chamfer errors; a
    Refined row's dict also says "refine": its refinement).
    methods: {name: callable(batch, batch_index) -> (Rt (B, 3, 4), matches or None)},
    matches per pair (p0 (M, 3), p1 (M, 3), uv1 (M, 2)); each runs once a batch, however
    many rows (Refined ones included) share it."""
    rows = {name: {"rot": [], "trans": [], "chamfer": [], "corr": [], "fmr": []} for name in methods}
    loader = DataLoader(dataset, batch_size)
    bar = tqdm(total=len(dataset) * len(methods), disable=not progress, unit="pair", file=sys.stderr)
    for bi, batch in enumerate(loader):
        b = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
        p0, p1 = backproject(b["depth0"], b["K"]).cpu(), backproject(b["depth1"], b["K"]).cpu()
        v0, v1 = (b["depth0"][:, 0] > 0).flatten(1).cpu(), (b["depth1"][:, 0] > 0).flatten(1).cpu()
        Rt_gt = b["Rt"].cpu().double()
        outputs = {}
        for name, method in methods.items():
            Rt, matches = _output(method, b, bi, outputs)
            Rt = Rt.cpu().double()
            r = rows[name]
            r["rot"].append(metrics.rotation_error(Rt[:, :, :3], Rt_gt[:, :, :3]))
            r["trans"].append(metrics.translation_error(Rt[:, :, 3], Rt_gt[:, :, 3]))
            for k in range(len(Rt)):
                if v0[k].any() and v1[k].any():
                    r["chamfer"].append(metrics.chamfer(p0[k][v0[k]][None].double(), p1[k][v1[k]][None].double(),
                                                        Rt[k:k + 1], Rt_gt[k:k + 1]))
                else:  # no valid points: no distance to measure, never a success
                    r["chamfer"].append(torch.full((1,), float("inf"), dtype=torch.float64))
                if matches is not None:
                    m0, m1, uv1 = (x.cpu() for x in matches[k])
                    if len(m0):
                        r["corr"].append(metrics.correspondence_accuracy(uv1[None], m0[None].double(), Rt_gt[k:k + 1],
                                                                         b["K"][k:k + 1].cpu().double()))
                        r["fmr"].append(metrics.feature_match_recall(m0[None].double(), m1[None].double(),
                                                                     Rt_gt[k:k + 1]))
                    else:  # no matches at all: none is correct
                        r["corr"].append({t: 0.0 for t in metrics.PIXEL_THRESHOLDS})
                        r["fmr"].append(0.0)
            bar.update(len(Rt))
    bar.close()
    out = {}
    for name, r in rows.items():
        rot, trans, cham = torch.cat(r["rot"]), torch.cat(r["trans"]), torch.cat(r["chamfer"])
        s = metrics.summary(rot, trans, cham)
        s["pairs"] = len(dataset)
        if isinstance(methods[name], Refined):
            s["refine"] = methods[name].refine
        if per_pair:
            s["per_pair"] = {"rotation": rot.flatten().tolist(), "translation": trans.flatten().tolist(),
                             "chamfer": cham.flatten().tolist()}
        if r["fmr"]:
            s["feature_match_recall"] = sum(r["fmr"]) / len(r["fmr"])
            for t in metrics.PIXEL_THRESHOLDS:
                s[f"correspondence_acc@{t:g}px"] = sum(c[t] for c in r["corr"]) / len(r["corr"])
        out[name] = s
    return out


def _fmt(v):
    return "-" if v is None else f"{v:.1f}" if abs(v) >= 0.1 or v == 0 else f"{v:.2g}"


def table1(results):
    head = ["method"]
    keys = []
    for name, ths, unit in (("rotation", metrics.ROTATION_THRESHOLDS, "°"),
                            ("translation", metrics.TRANSLATION_THRESHOLDS, "cm"),
                            ("chamfer", metrics.CHAMFER_THRESHOLDS, "")):
        head += [f"{name[:5]}. acc@{t:g}{unit}" for t in ths] + [f"{name[:5]}. mean", f"{name[:5]}. median"]
        keys += [f"{name}_acc@{t:g}" for t in ths] + [f"{name}_mean", f"{name}_median"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method, s in results.items():
        lines.append("| " + " | ".join([method] + [_fmt(s.get(k)) for k in keys]) + " |")
    return "\n".join(lines)


def table2(results):
    keys = ["feature_match_recall"] + [f"correspondence_acc@{t:g}px" for t in metrics.PIXEL_THRESHOLDS]
    head = ["method", "feature match recall"] + [f"corr. acc@{t:g}px" for t in metrics.PIXEL_THRESHOLDS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method, s in results.items():
        if "feature_match_recall" in s:
            lines.append("| " + " | ".join([method] + [_fmt(s[k]) for k in keys]) + " |")
    return "\n".join(lines)


def markdown(results, title):
    return "\n".join([f"# {title}", "", "## Pose and Chamfer (the paper's Table 1 layout)", "",
                      "Accuracies in percent; rotation in degrees, translation in cm, Chamfer x 1e-3.", "",
                      table1(results), "", "## Correspondences (the paper's Table 2 layout)", "",
                      "Percent; feature match recall at 5 cm inlier distance and 0.5 inlier ratio.", "",
                      table2(results), ""])


def print_text(text):
    """print, replacing what the terminal's encoding cannot show (an ASCII locale: the
    tables' degree and plus-minus signs) rather than failing after the work is done."""
    encoding = sys.stdout.encoding or "utf-8"
    print(text.encode(encoding, "replace").decode(encoding))


def write(results, out, md):
    """results.md (the tables `md`, as markdown() made them), .json and .csv in `out`."""
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "results.md"), "w", encoding="utf-8") as f:
        f.write(md)
    with open(os.path.join(out, "results.json"), "w", encoding="utf-8") as f:
        json.dump(results, f, indent=2)
    keys = sorted({k for s in results.values() for k in s if k != "per_pair"})
    with open(os.path.join(out, "results.csv"), "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["method"] + keys)
        for method, s in results.items():
            w.writerow([method] + [s.get(k, "") for k in keys])


def _parser():
    p = argparse.ArgumentParser(prog="python -m gave.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", action="append", default=[],
                   help="a gave.train checkpoint or a released GAVE .pkl; NAME=PATH names its row (repeatable)")
    p.add_argument("--baselines", default="identity,sift", help=f"comma-separated, from {BASELINES} ('' for none)")
    p.add_argument("--open3d-resolution", choices=OPEN3D_RESOLUTIONS, default="eval",
                   help="the Open3D baselines' frames: at the evaluation size (default) or the frames' own (full)")
    refinement.add_flag(p, refinement.ROWS_HELP)
    add_options(p, DataConfig, EVAL_DATA)
    p.add_argument("--limit", type=whole_number(1), default=None, help="evaluate the first N pairs only")
    p.add_argument("--batch-size", type=whole_number(1), default=8)
    p.add_argument("--alignment", choices=sorted(ALIGNMENTS), default="boost",
                   help="the randomized Procrustes' subsets: boost (the paper's evaluation, 100 of 20; default) "
                        "or train (those of training)")
    p.add_argument("--backend", default="auto", choices=("auto",) + BACKENDS,
                   help="bilateral_slice backend of GAVE's LLT layers")
    p.add_argument("--device", type=device_flag, default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--seed", type=whole_number(0), default=0)
    p.add_argument("--out", default="results/eval", help="where the tables go (checked to be writable first)")
    return add_debug_flag(p)


# A row name before "=" in --checkpoint NAME=PATH: no path separator, no "=".
_ROW_NAME = re.compile(r"[^=/\\]+")


def checkpoint_rows(specs):
    """{row name: path} of --checkpoint values, PATH or NAME=PATH: a value that is an
    existing file is a path whole (runs/lr=1e-4/last.pt), else it splits at its first "="
    where what comes before is a name. A row name defaults to the checkpoint's folder's
    name; two rows of one name are an error naming both files."""
    rows, sources = {}, {}
    for spec in specs:
        name, sep, rest = spec.partition("=")
        if os.path.isfile(spec) or not sep or not _ROW_NAME.fullmatch(name):
            name, path = None, spec
        else:
            path = rest
        if not os.path.isfile(path):
            raise ConfigError(f"--checkpoint: no file {path}" + (f" (from {spec!r})" if path != spec else ""))
        name = name or os.path.basename(os.path.dirname(os.path.abspath(path))) or path
        if name in rows:
            raise ConfigError(f"--checkpoint: two rows would be named {name!r} ({sources[name]} and {spec}): "
                              f"name them, --checkpoint NAME=PATH")
        rows[name], sources[name] = path, spec
    return rows


def methods_for(checkpoints, baselines, device, alignment="boost", backend="auto", seed=0, open3d_resolution="eval",
                refine="none"):
    """{row name: method} of checkpoints ({name: path}) and baselines (names of BASELINES),
    with refine "icp" each row followed by its method refined (with_refined: "NAME + ICP");
    an Open3D baseline at the frames' own resolution gets the row "NAME (full resolution)".
    An Open3D baseline "+icp" is the method of its baseline without, Refined: where both
    are rows, that method runs once for both. Every row name is one method's: a
    checkpoint's row named as a baseline's or as a refined row, or a baseline given twice,
    is a ConfigError (before any model loads)."""
    unknown = [b for b in baselines if b not in BASELINES]
    if unknown:
        raise ValueError(f"unknown baselines {unknown}; choose from {BASELINES}")
    if open3d_resolution not in OPEN3D_RESOLUTIONS:
        raise ValueError(f"open3d_resolution must be one of {OPEN3D_RESOLUTIONS}, got {open3d_resolution!r}")
    refinement.require(refine)
    rows = {b: b if b not in open3d_baselines.NAMES or open3d_resolution == "eval" else f"{b} (full resolution)"
            for b in baselines}
    twice = sorted({b for b in baselines if baselines.count(b) > 1})
    if twice:
        raise ConfigError(f"--baselines: {', '.join(twice)} given twice: each row once")
    clash = sorted(set(checkpoints) & set(rows.values()))
    if clash:  # one row would silently replace the other
        raise ConfigError(f"--checkpoint: the row name {clash[0]!r} ({checkpoints[clash[0]]}) is also a baseline's "
                          f"row: name the checkpoint's row otherwise, --checkpoint NAME=PATH")
    made = {}  # baseline name: its method

    def method_of(b):
        if b not in made:
            base, refine_b = refinement.split(b)
            if refine_b != "none":
                made[b] = Refined(method_of(base), refine_b)
            elif b in open3d_baselines.NAMES:
                open3d_baselines.require()
                made[b] = open3d_method(b, seed, open3d_resolution)
            else:
                made[b] = sift_method(seed) if b == "sift" else fixed_pose_method(b)
        return made[b]

    baseline_methods = {name: method_of(b) for b, name in rows.items()}
    # The refined rows' names checked before a model loads: a placeholder for each checkpoint's method.
    with_refined({**{name: object() for name in checkpoints}, **baseline_methods}, refine)
    methods = {name: ModelMethod(load_model(path, backend).to(device), alignment, seed)
               for name, path in checkpoints.items()}
    methods.update(baseline_methods)
    return with_refined(methods, refine)


def evaluate_and_write(methods, data, device, out, title, seed=0, limit=None, batch_size=8, full_resolution=False):
    """Every method on the pairs `data` names; the tables printed and written to `out`.
    full_resolution: the items also hold the pairs at the frames' own resolution."""
    dataset = build_dataset(data, seed=seed, full_resolution=full_resolution)
    if limit:
        dataset = Subset(dataset, range(min(limit, len(dataset))))
    require_writable(out)  # before the work: a run must not end in a folder it cannot write
    results = evaluate(methods, dataset, device, batch_size)
    md = markdown(results, title.format(pairs=len(dataset)))
    print_text(md)  # the tables first, whatever the writing does
    write(results, out, md)
    print(f"wrote {out}/results.md, results.json, results.csv", file=sys.stderr)
    return results


def run(argv=None):
    """The command line's work; returns {method: metrics}."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        refinement.require(args.refine)  # before any model loads or pair is read
    except ImportError as e:
        parser.error(f"--{e}")
    data = data_from_args(args, EVAL_DATA, parser)
    baselines = [b for b in args.baselines.split(",") if b]
    if not args.checkpoint and not baselines:
        parser.error("nothing to evaluate: give --checkpoint and/or --baselines")
    try:
        checkpoints = checkpoint_rows(args.checkpoint)
    except ConfigError as e:
        parser.error(str(e))
    full = args.open3d_resolution == "full" and any(b in open3d_baselines.NAMES for b in baselines)
    if args.open3d_resolution == "full" and not full:  # an option nothing here would use
        parser.error(f"--open3d-resolution full: no Open3D baseline ({', '.join(open3d_baselines.NAMES)}) is in "
                     f"--baselines")
    if not checkpoints and (args.alignment != "boost" or args.backend != "auto"):
        parser.error("--alignment and --backend choose how checkpoints run: give --checkpoint, or leave them out")
    if full and data.dataset == "synthetic":
        parser.error("--open3d-resolution full: the synthetic pairs exist at the evaluation size only")
    device = pick_device(args.device)
    try:
        methods = methods_for(checkpoints, baselines, device, args.alignment, args.backend, args.seed,
                              args.open3d_resolution, args.refine)
    except (ValueError, ImportError) as e:  # a bad checkpoint or baseline name
        parser.error(str(e))
    title = (f"Evaluation on {data.dataset} ({data.split}, {{pairs}} pairs, {data.size}x{data.size}, "
             f"{args.alignment} alignment)")
    return evaluate_and_write(methods, data, device, args.out, title, args.seed, args.limit, args.batch_size, full)


@reported("python -m gave.evaluate")
def main(argv=None):
    run(argv)  # console scripts exit with main()'s return value: keep it None


if __name__ == "__main__":
    main()
