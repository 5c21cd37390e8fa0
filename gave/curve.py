"""The learning curve of a training run (gave.train --curve-every N): the model measured on
each held-out set (TrainConfig.heldout) at step 0 and every N steps, by gave.evaluate's
default evaluation of a checkpoint (ModelMethod with the paper's boost alignment, then
evaluate()'s metrics, in its batches of 8), so that a point is what `python -m
gave.evaluate --seed SEED` gives on the same pairs with that step's weights. A set of more
than --curve-pairs pairs is measured on that many, spread evenly over it.

Rows go to <out>/curve.csv (one a set and step, appended as they come; a resumed run drops
those after its checkpoint's step, as it does log.csv's), and the whole curve to
<out>/curve.png after each point (both accuracies against the step, one line a set)."""

import csv
import glob
import os
import warnings

import torch
from torch.utils.data import Subset

from . import metrics
from .data import DataError, InMemory, build_dataset
from .run_folder import keep_rows_until

CURVE, PLOT = "curve.csv", "curve.png"
ROTATION, TRANSLATION = metrics.ROTATION_THRESHOLDS[0], metrics.TRANSLATION_THRESHOLDS[0]  # 5 degrees, 5 cm
KEYS = (f"rotation_acc@{ROTATION:g}", f"translation_acc@{TRANSLATION:g}", "rotation_median", "translation_median")
FIELDS = ("step", "set", "pairs") + KEYS
# gave.evaluate's default --batch-size: the boost's random subsets are seeded per batch, so
# a point equals evaluate's result only in its batches.
BATCH = 8


def spread(n, k):
    """k indices spread evenly over range(n) (all of them when n <= k)."""
    return list(range(n)) if n <= k else [i * n // k for i in range(k)]


def heldout_sets(config, progress=False):
    """{name: the pairs of each held-out set that the curve measures, in memory}: read once,
    before training (a set that cannot be read stops the run before anything is written)."""
    sets = {}
    with torch.random.fork_rng(devices=[]):  # (loading draws worker seeds: training's stay as they were)
        for name, data in config.heldout.items():
            try:
                pairs = build_dataset(data, seed=config.seed)
            except DataError as e:
                raise DataError(f"held-out set {name!r}: {e}") from e
            picked = Subset(pairs, spread(len(pairs), config.curve_pairs))
            sets[name] = InMemory(picked, 0, progress, desc=f"held-out {name}")
    return sets


def measure(model, sets, device, seed):
    """The rows (without their step) of `model` on each of `sets`, in eval mode without
    gradients; the model's mode and the random generators' states are left as they were."""
    from .evaluate import ModelMethod, evaluate  # (its baselines' imports only when a curve is asked for)

    was_training = model.training
    rows = []
    try:
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []), torch.no_grad():
            for name, pairs in sets.items():
                result = evaluate({name: ModelMethod(model, "boost", seed)}, pairs, device, BATCH, progress=False)
                rows.append({"set": name, "pairs": result[name]["pairs"], **{k: result[name][k] for k in KEYS}})
    finally:
        model.train(was_training)
    return rows


def steps_measured(out, sets):
    """The steps at which curve.csv holds a row of every one of `sets`."""
    path = os.path.join(out, CURVE)
    if not os.path.isfile(path):
        return set()
    seen = {}
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            if (row.get("step") or "").isdigit():
                seen.setdefault(int(row["step"]), set()).add(row.get("set"))
    return {step for step, names in seen.items() if names >= set(sets)}


class CurveLog:
    """curve.csv, appended a point at a time, and curve.png drawn from it."""

    def __init__(self, out, keep_until=None):
        """keep_until: a resumed run's last step whose rows stay (the rest are measured
        again), else None (a new curve)."""
        self.path, self.plot_path = os.path.join(out, CURVE), os.path.join(out, PLOT)
        for tmp in glob.glob(glob.escape(self.plot_path) + ".tmp-*"):  # of a process killed while drawing
            os.remove(tmp)
        new = keep_until is None or not os.path.exists(self.path) or os.path.getsize(self.path) == 0
        if not new:
            keep_rows_until(self.path, keep_until)
        self.file = open(self.path, "w" if new else "a", newline="", encoding="utf-8")
        self.csv = csv.DictWriter(self.file, FIELDS)
        if new:
            self.csv.writeheader()
            self.file.flush()
        self.warned = False

    def write(self, step, rows):
        self.csv.writerows({"step": step, **row} for row in rows)
        self.file.flush()
        try:
            plot(self.path, self.plot_path)
        except ImportError:
            if not self.warned:
                warnings.warn("matplotlib is not installed: the curve is in curve.csv only (pip install matplotlib)")
                self.warned = True

    def close(self):
        self.file.close()


def plot(csv_path, png_path):
    """curve.png of curve.csv: the rotation and the translation accuracy against the step,
    one line a held-out set; written to a temporary file, then renamed over png_path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401 (matplotlib.ticker below)

    curves = {}  # set: [(step, row)]
    with open(csv_path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            curves.setdefault(row["set"], []).append((int(row["step"]), row))
    # A colour a scene and a line style a spacing (the sets of one table are scene@spacing).
    scenes = list(dict.fromkeys(name.split("@")[0] for name in curves))
    styles, nth = ("-", "--", ":", "-."), {}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2 + 0.25 * len(curves) / 3), sharex=True)
    for ax, key, what in ((axes[0], KEYS[0], f"rotation error < {ROTATION:g}°"),
                          (axes[1], KEYS[1], f"translation error < {TRANSLATION:g} cm")):
        for name, points in curves.items():
            scene = name.split("@")[0]
            k = nth.setdefault(name, sum(n.split("@")[0] == scene for n in nth))
            ax.plot([s for s, _ in points], [float(r[key]) for _, r in points], marker="o", ms=3, lw=1.3,
                    color=f"C{scenes.index(scene) % 10}", ls=styles[k % len(styles)],
                    label=f"{name} ({points[-1][1]['pairs']} pairs)")
        ax.set_xlabel("step")
        ax.set_ylabel(f"pairs with {what} (%)")
        ax.set_ylim(-3, 103)
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    fig.suptitle("held-out pairs during training (gave.evaluate's boost alignment)", fontsize=10)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.03 + 0.045 * ((len(curves) + 2) // 3), 1, 1))
    tmp = f"{png_path}.tmp-{os.getpid()}.png"
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, png_path)
