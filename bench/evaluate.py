"""Stage by stage, where gave.evaluate spends its time: one checkpoint on real held-out
RGB-D pairs (by default the committed 128x128 GAVE on the last 30% of the shared 7-Scenes
frames), run through gave.evaluate.evaluate itself.

Each stage is timed where it enters the code, so the same benchmark times another
checkout's gave (run from its folder, bench/README.md) as long as these entry points keep their names: the data set's
items (loading), gave.pipeline's preprocess_depth (depth preprocessing), the encoder
module (encoder), gave.pipeline's correspondences (the k-NN and the match weights) and
randomized_procrustes (alignment), and gave.metrics (metrics). "other" is the rest of the
wall time (back-projection, batching, bookkeeping)."""

import contextlib
import time
from unittest import mock

import torch
from torch.utils.data import Dataset, Subset

STAGES = ("loading", "depth preprocessing", "encoder", "correspondences (k-NN)", "alignment", "metrics", "other")
METRICS = ("rotation_error", "translation_error", "chamfer", "correspondence_accuracy", "feature_match_recall",
           "summary")


class Clock:
    """Seconds per stage; on CUDA each timed call is bracketed by synchronisations."""

    def __init__(self, device, stages=STAGES):
        self.seconds = dict.fromkeys(stages, 0.0)
        self.sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def timed(self, stage, fn):
        def wrapper(*args, **kwargs):
            self.sync()
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.sync()
                self.seconds[stage] += time.perf_counter() - start
        return wrapper


class _TimedItems(Dataset):
    def __init__(self, data, clock):
        self.data, self.get = data, clock.timed("loading", data.__getitem__)

    def __len__(self):
        return len(self.data)

    def __getitem__(self, i):
        return self.get(i)


@contextlib.contextmanager
def applied(patches, hooks):
    """The patches in force and the module hooks kept until the block ends."""
    with contextlib.ExitStack() as stack:
        for p in patches:
            stack.enter_context(p)
        try:
            yield
        finally:
            for h in hooks:
                h.remove()


@contextlib.contextmanager
def _timed_stages(clock, model):
    import gave.metrics
    import gave.pipeline

    start, seconds = {}, clock.seconds

    def before(module, args):
        clock.sync()
        start["encoder"] = time.perf_counter()

    def after(module, args, output):
        clock.sync()
        seconds["encoder"] += time.perf_counter() - start["encoder"]

    hooks = [model.encoder.register_forward_pre_hook(before), model.encoder.register_forward_hook(after)]
    patches = [mock.patch.object(gave.pipeline, name, clock.timed(stage, getattr(gave.pipeline, name)))
               for name, stage in (("preprocess_depth", "depth preprocessing"),
                                   ("correspondences", "correspondences (k-NN)"),
                                   ("randomized_procrustes", "alignment"))]
    patches += [mock.patch.object(gave.metrics, name, clock.timed("metrics", getattr(gave.metrics, name)))
                for name in METRICS]
    with applied(patches, hooks):
        yield


def run(checkpoint, data, device, limit=None, batch_size=8):
    """{"stages": {stage: seconds}, "wall_s", "pairs", "metrics"} of one timed evaluation of
    `checkpoint` on the pairs `data` (a gave.config.DataConfig) names, after an untimed
    warm-up pair."""
    from gave import evaluate
    from gave.checkpoint import load_model
    from gave.data import build_dataset

    dataset = build_dataset(data)
    if limit:
        dataset = Subset(dataset, range(min(limit, len(dataset))))
    method = evaluate.ModelMethod(load_model(checkpoint).to(device), "boost", 0)
    evaluate.evaluate({"m": method}, Subset(dataset, [0]), device, batch_size, progress=False)
    method = evaluate.ModelMethod(method.model, "boost", 0)  # warm, but no frame features kept from the warm-up
    clock = Clock(device)
    with _timed_stages(clock, method.model):
        start = time.perf_counter()
        metrics = evaluate.evaluate({"m": method}, _TimedItems(dataset, clock), device, batch_size)["m"]
        wall = time.perf_counter() - start
    stages = clock.seconds
    stages["other"] = wall - sum(v for k, v in stages.items() if k != "other")
    return {"stages": stages, "wall_s": wall, "pairs": len(dataset), "metrics": metrics}


def markdown(result, baseline=None, label="baseline"):
    """The stage table; with a baseline (another run's result), its seconds beside these,
    the speed-up, and whether the two runs' metrics are the same numbers."""
    s, pairs = result["stages"], result["pairs"]
    if baseline is None:
        lines = ["| stage | s | share |", "|---|---|---|"]
        lines += [f"| {k} | {s[k]:.2f} | {100 * s[k] / result['wall_s']:.0f}% |" for k in STAGES]
        lines.append(f"| **total** ({pairs} pairs) | **{result['wall_s']:.2f}** | 100% |")
        return "\n".join(lines)
    b = baseline["stages"]
    lines = [f"Seconds per stage of {label} (another checkout, run before this one on the same machine) and of "
             "this checkout.", "",
             f"| stage | {label} s | share | this s | share | speed-up |", "|---|---|---|---|---|---|"]
    for k in STAGES:
        lines.append(f"| {k} | {b[k]:.2f} | {100 * b[k] / baseline['wall_s']:.0f}% | {s[k]:.2f} | "
                     f"{100 * s[k] / result['wall_s']:.0f}% | {b[k] / max(s[k], 1e-9):.1f}x |")
    lines.append(f"| **total** ({pairs} pairs) | **{baseline['wall_s']:.2f}** | 100% | **{result['wall_s']:.2f}** | "
                 f"100% | **{baseline['wall_s'] / result['wall_s']:.2f}x** |")
    changed = {k: (baseline["metrics"].get(k), v) for k, v in result["metrics"].items()
               if baseline["metrics"].get(k) != v}
    lines.append("")
    if changed:
        lines.append(f"Metrics that differ from {label}'s: "
                     + ", ".join(f"{k} {a} -> {v}" for k, (a, v) in sorted(changed.items())) + ".")
    else:
        lines.append(f"The evaluation's metrics are the same numbers as {label}'s "
                     f"(all {len(result['metrics'])} of them, compared exactly).")
    return "\n".join(lines)
