"""Where a training step spends its time (python -m bench train): gave.train's own step
(training_step) on real RGB-D pairs, by default the training part of the shared 7-Scenes
frames at 128x128, batch 8.

- "fixed pairs": one batch loaded onto the device once, then steps on it (no loading);
  the median step of --repeat after --warmup, samples/s and peak memory.
- "real loader": gave.train's batches (the data set read and resized each step, with
  --workers processes), the same medians.
- The stages of a fixed-pairs step, timed where they enter the code (as bench evaluate
  does, so another checkout's gave runs under this benchmark, bench/README.md): gave.pipeline's
  preprocess_depth, the encoder module's forward, correspondences, randomized_procrustes,
  render_points, the losses; the backward until the gradient reaches the encoder's
  outputs ("backward: losses to features") and from there ("backward: encoder"); the
  optimiser's step. Each timed call is bracketed by synchronisations, so their sum is
  above the plain step's time.
- --profile: torch.profiler over a few fixed-pairs float32 steps: the kernels that take
  the device's time, the launches per step, and the host synchronisations per step by
  the line of code that asked for them (torch.cuda.set_sync_debug_mode's warnings).
- --curve-steps N: the losses of an N-step run from the initial weights on the real loader,
  for the loss-curve plot against a baseline's.
"""

import collections
import contextlib
import os
import statistics
import time
import warnings
from unittest import mock

import torch

from .evaluate import Clock, applied

STAGES = ("depth preprocessing", "encoder forward", "correspondences (k-NN)", "alignment", "rendering", "losses",
          "backward: losses to features", "backward: encoder", "optimizer", "other")
LOSSES = ("photometric_loss", "depth_loss", "correspondence_loss")
PRECISIONS = {"float32": False, "bfloat16": True}  # the trainer's --amp


class _GradientArrives(torch.autograd.Function):
    """Identity on the encoder's output whose backward notes when the first gradient
    reaches an encoder output in this step."""

    @staticmethod
    def forward(ctx, x, clock):
        ctx.clock = clock
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        clock = ctx.clock
        if clock.arrived is None:
            clock.sync()
            clock.arrived = time.perf_counter()
        return grad, None


@contextlib.contextmanager
def _timed_stages(clock, model, optimiser):
    import gave.pipeline

    start, seconds = {}, clock.seconds
    clock.arrived = None

    def before(module, args):
        clock.sync()
        start["encoder"] = time.perf_counter()

    def after(module, args, output):
        clock.sync()
        seconds["encoder forward"] += time.perf_counter() - start["encoder"]
        return _GradientArrives.apply(output, clock) if output.requires_grad else output

    backward = torch.Tensor.backward

    def timed_backward(tensor, *args, **kwargs):
        clock.sync()
        begin, clock.arrived = time.perf_counter(), None
        backward(tensor, *args, **kwargs)
        clock.sync()
        end = time.perf_counter()
        arrived = clock.arrived or end
        seconds["backward: losses to features"] += arrived - begin
        seconds["backward: encoder"] += end - arrived

    hooks = [model.encoder.register_forward_pre_hook(before), model.encoder.register_forward_hook(after)]
    patches = [mock.patch.object(gave.pipeline, name, clock.timed(stage, getattr(gave.pipeline, name)))
               for name, stage in (("preprocess_depth", "depth preprocessing"),
                                   ("correspondences", "correspondences (k-NN)"),
                                   ("randomized_procrustes", "alignment"), ("render_points", "rendering"))]
    patches += [mock.patch.object(gave.pipeline, name, clock.timed("losses", getattr(gave.pipeline, name)))
                for name in LOSSES]
    patches += [mock.patch.object(torch.Tensor, "backward", timed_backward),
                mock.patch.object(optimiser, "step", clock.timed("optimizer", optimiser.step))]
    with applied(patches, hooks):
        yield


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _fresh(config, device, amp):
    """The model and optimiser gave.train starts with."""
    import gave.train
    from gave.checkpoint import build_model

    import dataclasses

    torch.manual_seed(config.seed)
    model = build_model(dataclasses.replace(config, amp=amp)).to(device)
    model.amp = amp  # (checkouts before Registration(amp=...) took it after construction)
    model.train()
    make = getattr(gave.train, "make_optimiser", None)  # checkouts before it built Adam so
    if make is None:
        optimiser = torch.optim.Adam(model.parameters(), lr=config.lr, eps=config.eps, weight_decay=config.weight_decay)
    else:
        optimiser = make(model, config, device)
    return model, optimiser


def _peak_mib(device):
    return torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None


def _time_steps(model, optimiser, next_batch, config, device, warmup, repeat):
    """Median step ms (the batch's loading included) and the peak memory of the timed steps."""
    from gave.train import training_step

    times = []
    for step in range(warmup + repeat):
        if step == warmup and device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        _sync(device)
        t0 = time.perf_counter()
        training_step(model, optimiser, next_batch(), config, step)
        _sync(device)
        if step >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), _peak_mib(device)


def _stage_ms(model, optimiser, batch, config, device, repeat):
    """Milliseconds per step of each stage, the mean of `repeat` instrumented steps."""
    from gave.train import training_step

    clock = Clock(device, STAGES)
    with _timed_stages(clock, model, optimiser):
        _sync(device)
        t0 = time.perf_counter()
        for step in range(repeat):
            training_step(model, optimiser, batch, config, step)
        _sync(device)
        wall = time.perf_counter() - t0
    s = clock.seconds
    s["other"] = wall - sum(v for k, v in s.items() if k != "other")
    return {k: 1e3 * v / repeat for k, v in s.items()}, 1e3 * wall / repeat


def _loader(dataset, config, device):
    from gave.train import batches, to_device

    stream = batches(dataset, config, 1, 0, 0)
    return lambda: to_device(next(stream)[1], device)


def run(config, device, precisions, warmup=5, repeat=20, curve_steps=0, progress=print):
    """{"rows": [...], "stages": {precision: {stage: ms}}, "curve": [...]} for a
    gave.config.TrainConfig `config` (its data, model and batch size)."""
    from gave.data import build_dataset
    from gave.train import to_device

    dataset = build_dataset(config.data, seed=config.seed)
    if len(dataset) < config.batch_size:
        raise ValueError(f"the data set has {len(dataset)} pairs, fewer than one batch of {config.batch_size}")
    fixed = to_device(torch.utils.data.default_collate([dataset[i] for i in range(config.batch_size)]), device)
    rows, stages = [], {}
    for precision in precisions:
        amp = PRECISIONS[precision]
        for data in ("fixed pairs", "real loader"):
            progress(f"{precision}, {data}")
            model, optimiser = _fresh(config, device, amp)
            next_batch = (lambda: fixed) if data == "fixed pairs" else _loader(dataset, config, device)
            ms, peak = _time_steps(model, optimiser, next_batch, config, device, warmup, repeat)
            rows.append({"precision": precision, "data": data, "step_ms": ms,
                         "samples_per_s": 1e3 * config.batch_size / ms, "peak_mib": peak})
        progress(f"{precision}, stages")
        stages[precision], wall = _stage_ms(model, optimiser, fixed, config, device, repeat)
        stages[precision]["instrumented step"] = wall
    result = {"rows": rows, "stages": stages}
    if curve_steps:
        progress(f"loss curve, {curve_steps} steps")
        result["curve"] = loss_curve(config, device, dataset, curve_steps)
    return result


def profile(config, device, steps=3, top=20, progress=print):
    """{"kernels": [(name, ms per step, calls per step)], "launches_per_step", "device_ms_per_step",
    "wall_ms_per_step", "syncs": [(file:line, per step)]} of fixed-pairs float32 steps."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    from gave.data import build_dataset
    from gave.train import to_device, training_step

    dataset = build_dataset(config.data, seed=config.seed)
    batch = to_device(torch.utils.data.default_collate([dataset[i] for i in range(config.batch_size)]), device)
    model, optimiser = _fresh(config, device, False)
    for step in range(3):  # warm-up: allocator, cuDNN's choices, lazy initialisation
        training_step(model, optimiser, batch, config, step)
    _sync(device)
    cuda = device.type == "cuda"
    progress(f"profiling {steps} steps")
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if cuda:
            torch.cuda.set_sync_debug_mode("warn")
        try:
            with torch_profile(activities=activities) as prof:
                t0 = time.perf_counter()
                for step in range(steps):
                    training_step(model, optimiser, batch, config, 3 + step)
                _sync(device)
                wall = time.perf_counter() - t0
        finally:
            if cuda:
                torch.cuda.set_sync_debug_mode(0)
    syncs = collections.Counter(f"{_short_path(w.filename)}:{w.lineno}" for w in caught
                                if "synchroniz" in str(w.message))
    kernels = [e for e in prof.key_averages() if e.device_type == torch.autograd.DeviceType.CUDA]
    kernels.sort(key=lambda e: e.self_device_time_total, reverse=True)
    return {"steps": steps, "wall_ms_per_step": 1e3 * wall / steps,
            "device_ms_per_step": sum(e.self_device_time_total for e in kernels) / 1e3 / steps,
            "launches_per_step": sum(e.count for e in kernels) / steps,
            "kernels": [(e.key, e.self_device_time_total / 1e3 / steps, e.count / steps) for e in kernels[:top]],
            "syncs": [(where, n / steps) for where, n in syncs.most_common()]}


def _short_path(path):
    parts = os.path.normpath(path).split(os.sep)
    for root in ("gave", "bench", "torch"):
        if root in parts:
            return "/".join(parts[len(parts) - 1 - parts[::-1].index(root):])
    return os.path.basename(path)


def profile_markdown(p):
    lines = [f"Per fixed-pairs float32 step ({p['steps']} steps profiled): {p['wall_ms_per_step']:.1f} ms of wall "
             f"time, {p['device_ms_per_step']:.1f} ms of kernel time, {p['launches_per_step']:.0f} kernel launches, "
             f"{sum(n for _, n in p['syncs']):.0f} host synchronisations.", "",
             "| kernel | ms per step | launches per step |", "|---|---|---|"]
    lines += [f"| `{name[:90]}` | {ms:.2f} | {n:.0f} |" for name, ms, n in p["kernels"]]
    lines += ["", "| host synchronisation asked for at | per step |", "|---|---|"]
    lines += [f"| {where} | {n:.0f} |" for where, n in p["syncs"]] or ["| (none) | 0 |"]
    return "\n".join(lines)


def loss_curve(config, device, dataset, steps):
    """The loss of each step of a run from the initial weights (float32, the real loader)."""
    from gave.train import training_step

    model, optimiser = _fresh(config, device, False)
    next_batch = _loader(dataset, config, device)
    return [training_step(model, optimiser, next_batch(), config, step)["loss"].item() for step in range(steps)]


def _stage_lines(stages, baseline, label):
    precisions = list(stages)
    head = "| stage |" + "".join(f" {p} ms |" for p in precisions)
    rule = "|---|" + "---|" * len(precisions)
    if baseline:
        head = "| stage |" + "".join(f" {label} {p} ms | this {p} ms | speed-up |" for p in precisions
                                     if p in baseline["stages"])
        rule = "|---|" + "---|---|---|" * sum(p in baseline["stages"] for p in precisions)
    lines = [head, rule]
    for k in STAGES + ("instrumented step",):
        cells = ""
        for p in precisions:
            if baseline and p in baseline["stages"]:
                b = baseline["stages"][p].get(k, float("nan"))
                cells += f" {b:.1f} | {stages[p][k]:.1f} | {b / max(stages[p][k], 1e-9):.1f}x |"
            elif not baseline:
                cells += f" {stages[p][k]:.1f} |"
        lines.append(f"| {k} |{cells}")
    return lines


def markdown(result, baseline=None, label="baseline"):
    rows = result["rows"]
    if baseline:
        old = {(r["precision"], r["data"]): r for r in baseline["rows"]}
        lines = [f"| precision | data | {label} samples/s | this samples/s | speed-up | {label} peak MiB | "
                 "this peak MiB |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            b = old.get((r["precision"], r["data"]))
            if b is None:
                continue
            lines.append(f"| {r['precision']} | {r['data']} | {b['samples_per_s']:.1f} | {r['samples_per_s']:.1f} | "
                         f"{r['samples_per_s'] / b['samples_per_s']:.2f}x | {_mib(b['peak_mib'])} | "
                         f"{_mib(r['peak_mib'])} |")
    else:
        lines = ["| precision | data | step ms | samples/s | peak MiB |", "|---|---|---|---|---|"]
        lines += [f"| {r['precision']} | {r['data']} | {r['step_ms']:.1f} | {r['samples_per_s']:.1f} | "
                  f"{_mib(r['peak_mib'])} |" for r in rows]
    lines += ["", "Milliseconds per fixed-pairs step, by stage (each stage bracketed by synchronisations):", ""]
    lines += _stage_lines(result["stages"], baseline, label)
    return "\n".join(lines)


def _mib(v):
    return "n/a" if v is None else f"{v:.0f}"


def plot_curves(result, baseline, label, path):
    """The loss per step of this run's curve and, when given, the baseline's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for curve, name in ((baseline.get("curve") if baseline else None, label), (result.get("curve"), "this checkout")):
        if curve:
            ax.plot(range(1, len(curve) + 1), curve, label=name, linewidth=1)
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.set_title("Training loss, same seed and data")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
