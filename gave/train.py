"""Training: python -m gave.train [--config file.yaml] [--flag value ...]

Unsupervised (UR&R's losses) or supervised (ground-truth pose), GAVE with any fusion or
UR&R's encoders, on CPU or CUDA, one process or many (torchrun: DistributedDataParallel,
rank-0 logging and checkpoints). Checkpoints (gave/checkpoint.py) are written atomically
and hold model, optimiser, step and config; --resume continues exactly with the
checkpoint's config (the data order and the alignment's random subsets are functions of
(seed, step), not of a running state). A folder that holds a run is never overwritten
unless --overwrite says so, one process owns a run folder while it trains (its lock), and
nothing else is written before the data and model are ready.
"""

import argparse
import contextlib
import csv
import dataclasses
import os
import shutil
import sys
import time
import warnings

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import ConcatDataset, DataLoader, DistributedSampler
from tqdm import tqdm

from .checkpoint import (LAST, CheckpointError, build_model, check_weights, checkpoint_config, load_checkpoint,
                         pick_device, remove_stale_temporaries, save_atomic, training_checkpoint)
from . import curve
from .config import RESUMABLE, ConfigError, add_arguments, check_sets, config_from, given_values
from .data import InMemory, build_dataset, loader_workers
from .errors import UserError, add_debug_flag, first_line, reported
from .run_folder import keep_rows_until, owned
from .sources import TABLES, difference

class OutOfMemory(UserError):
    """The run does not fit in the device's memory; the message says what to lower."""


class Diverged(UserError):
    """The loss or the weights became non-finite: the run cannot go on as configured."""


def _step_generator(config, step, rank):
    # The alignment's random subsets depend only on (seed, step, rank): resumable exactly.
    return torch.Generator().manual_seed(config.seed * 1_000_003 + step * 7919 + rank)


def make_optimiser(model, config, device, state=None):
    """Adam with the config's settings: fused (one kernel for all parameters) on CUDA, torch's
    default implementation elsewhere. state: an optimiser state to continue (a checkpoint's);
    the implementation stays this device's, not that of the run that saved it."""
    fused = True if torch.device(device).type == "cuda" else None
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr, eps=config.eps, weight_decay=config.weight_decay,
                                 fused=fused)
    if state is not None:  # (the saved groups' flag decides where the loaded state goes: set it first)
        optimiser.load_state_dict(dict(state, param_groups=[dict(g, fused=fused) for g in state["param_groups"]]))
    return optimiser


def training_step(net, optimiser, batch, config, step, rank=0):
    """One optimisation step on a batch already on the device (bench train times this very
    function); returns the model's output dict."""
    out = net(batch["rgb0"], batch["depth0"], batch["rgb1"], batch["depth1"], batch["K"], Rt_gt=batch["Rt"],
              supervised=config.supervised, generator=_step_generator(config, step, rank))
    loss = out["loss"]
    if not torch.isfinite(loss):
        raise FloatingPointError(f"step {step}: the loss is {loss.item()}")
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    optimiser.step()
    return out


class Logger:
    """CSV always, TensorBoard event files when tensorboard is installed (rank 0 only)."""

    FIELDS = ("step", "loss", "photometric", "depth", "correspondence", "samples_per_s", "elapsed_s")

    def __init__(self, out, resume_step=None):
        """resume_step: the checkpoint's step when resuming (rows after it, logged before a
        kill, are dropped from log.csv and, by TensorBoard's purge_step, from the event
        files: the resumed run logs those steps again), else None (a new log)."""
        self.csv_path = os.path.join(out, LOG)
        new = resume_step is None or not os.path.exists(self.csv_path) or os.path.getsize(self.csv_path) == 0
        if not new:
            keep_rows_until(self.csv_path, resume_step)
        self.file = open(self.csv_path, "w" if new else "a", newline="", encoding="utf-8")
        self.csv = csv.DictWriter(self.file, self.FIELDS)
        if new:
            self.csv.writeheader()
            self.file.flush()  # a run killed before its first row still leaves a header
        try:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resume_step is None else resume_step + 1
            self.tb = SummaryWriter(os.path.join(out, EVENTS), purge_step=purge)
        except ImportError:
            self.tb = None
            warnings.warn("tensorboard is not installed: logging to CSV only (pip install tensorboard)")

    def log(self, row):
        self.csv.writerow({k: row.get(k, "") for k in self.FIELDS})
        self.file.flush()
        if self.tb:
            for k, v in row.items():
                if k != "step" and v != "":
                    self.tb.add_scalar(f"train/{k}", v, row["step"])

    def close(self):
        self.file.close()
        if self.tb:
            self.tb.close()


def check_logs(out, resume):
    """Before the first step: log.csv and curve.csv must be files and tensorboard/ a folder
    where they exist, and, for a resumed run, each CSV the one this training wrote (a header
    row of Logger.FIELDS, gave.curve.FIELDS); else a UserError naming it. An empty CSV
    (killed before the header reached the disk) is started again."""
    events = os.path.join(out, EVENTS)
    problem = None
    if os.path.lexists(events) and not os.path.isdir(events):
        path, problem = events, "is not a folder"
    for name, fields in ((LOG, Logger.FIELDS), (curve.CURVE, curve.FIELDS)):
        if problem:
            break
        path = os.path.join(out, name)
        if os.path.lexists(path) and not os.path.isfile(path):
            problem = "is not a file"
        elif resume and os.path.isfile(path):
            problem = _csv_problem(path, fields)
    if problem:
        what = "--resume" if resume else "--out"
        raise UserError(f"{what}: {path} {problem}: it is not a log this training wrote; move it away"
                        + (" to resume with a new log, or start again with --overwrite" if resume else ""))


def _csv_problem(path, fields):
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))  # all of it, as keep_rows_until reads it after the first step
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        return f"does not read as CSV text ({first_line(e)})"
    if rows and tuple(rows[0]) != fields:  # empty: it is started again
        return f"does not start with the header {','.join(fields)}"
    return None


# What a run writes into its folder; a folder holding any of them is a run (one killed
# before its first checkpoint too), which a new run must not mix its logs into.
LOG, EVENTS = "log.csv", "tensorboard"


def existing_run(out):
    """What the run in `out` is ("a checkpoint at step N", "an unreadable checkpoint", "a
    run without a checkpoint (log.csv, tensorboard/)"), None when it holds none."""
    path = os.path.join(out, LAST)
    if not os.path.exists(path):
        logs = [name + ("/" if name == EVENTS else "") for name in (LOG, curve.CURVE, EVENTS)
                if os.path.lexists(os.path.join(out, name))]
        return f"a run without a checkpoint ({', '.join(logs)}: stopped before its first save)" if logs else None
    try:
        return f"a checkpoint at step {load_checkpoint(path)['step']}"
    except CheckpointError:
        return "an unreadable checkpoint"


def resumed_config(config, given, source):
    """(The config a resumed run continues with, the checkpoint): the checkpoint's config,
    with those given options that may change on resume (RESUMABLE); another given option
    that contradicts the checkpoint is an error naming it."""
    last = os.path.join(config.out, LAST)
    if not os.path.exists(last):
        raise FileNotFoundError(f"--resume: no checkpoint at {last}")
    ckpt = load_checkpoint(last)
    saved = checkpoint_config(ckpt, last)
    flat_saved = dict(dataclasses.asdict(saved), **dataclasses.asdict(saved.data))
    given = dict(given)
    if isinstance(given.get("data"), dict):  # a config file's [data] table
        given.update(given.pop("data"))
    given = {name.replace("-", "_"): value for name, value in given.items()}
    for key in TABLES:  # a config file's [[sources]] or [[heldout]], as `config` holds them resolved
        if given.pop(key, None) is not None and (apart := difference(key, getattr(config, key), getattr(saved, key))):
            raise ConfigError(f"{source}: the config file's {key} differ from the checkpoint's ({apart}): --resume "
                              f"continues the run on the data it was trained and measured on")
    for name, value in given.items():
        if name in RESUMABLE or name in ("out", "config", "overwrite"):
            continue
        if flat_saved.get(name) != value:
            raise ConfigError(
                f"{source}: --{name.replace('_', '-')} {value!r} contradicts the checkpoint's {flat_saved.get(name)!r}: "
                f"--resume continues the run as it was trained; only {', '.join('--' + n.replace('_', '-') for n in RESUMABLE)} "
                f"may change")
    kept = {name: value for name, value in given.items() if name in RESUMABLE}
    resumed = dataclasses.replace(saved, out=config.out, resume=True, **{k: v for k, v in kept.items() if k != "resume"})
    return check_sets(resumed, source), ckpt


def batches(dataset, config, world, rank, start_step):
    """(step, batch) from start_step on: each epoch's order is DistributedSampler's for
    (seed, epoch), so a resumed run sees exactly the batches it would have seen."""
    per_epoch = len(dataset) // (config.batch_size * world)
    sampler = DistributedSampler(dataset, world, rank, shuffle=True, seed=config.seed, drop_last=True)
    step = start_step
    while True:
        epoch, skip = divmod(step, per_epoch)
        sampler.set_epoch(epoch)
        order = list(sampler)[skip * config.batch_size:per_epoch * config.batch_size]
        loader = DataLoader(dataset, config.batch_size, sampler=order,
                            num_workers=loader_workers(dataset, config.workers), drop_last=True, persistent_workers=False)
        for batch in loader:
            yield step, batch
            step += 1


def to_device(batch, device):
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def training_set(config, progress=True):
    """The training pairs that `config` names (those of all its sources, one after the
    other, where it has sources), in memory if config.cache."""
    parts = [build_dataset(data, seed=config.seed) for data in config.sources or [config.data]]
    dataset = parts[0] if len(parts) == 1 else ConcatDataset(parts)
    return InMemory(dataset, config.workers, progress) if config.cache else dataset


def train(config, progress=True, dataset=None, checkpoint=None):
    """Train and return the (unwrapped) Registration model. Under torchrun (WORLD_SIZE > 1)
    each process trains its shard: NCCL on CUDA, gloo on CPU. `dataset`, when given, is
    training_set(config) made earlier (runs that share their pairs load them once);
    `checkpoint`, with config.resume, the one resumed_config read. Rank 0 owns config.out
    for the run (gave.run_folder): a second run into it is refused."""
    rank = int(os.environ.get("RANK", "0"))
    with owned(config.out) if rank == 0 else contextlib.nullcontext():
        try:
            return _train(config, progress, dataset, checkpoint)
        except (RuntimeError, MemoryError) as e:  # torch.OutOfMemoryError is a RuntimeError
            if not (isinstance(e, (torch.OutOfMemoryError, MemoryError)) or "can't allocate memory" in str(e)):
                raise
            raise OutOfMemory(f"out of memory ({first_line(e)}): lower --batch-size ({config.batch_size}), --size "
                              f"({config.data.size})" + (f" or --n-grid ({config.n_grid})" if config.model == "gave"
                                                         else "")) from e


def _train(config, progress, dataset, checkpoint):
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = pick_device(config.device, local_rank)
    distributed = world > 1
    if distributed and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if config.amp and device.type != "cuda":
        raise ConfigError(f"--amp needs a CUDA device (bfloat16 autocast), not {device}")
    is_main = rank == 0
    check_sets(config, "the config")
    last = os.path.join(config.out, LAST)
    ckpt = None
    if config.resume:
        if not os.path.exists(last):
            raise FileNotFoundError(f"--resume: no checkpoint at {last}")
        ckpt = checkpoint if checkpoint is not None else load_checkpoint(last)
    elif not config.overwrite and (held := existing_run(config.out)) is not None:
        resume = "" if held.startswith("a run without") else "--resume to continue it, "
        raise FileExistsError(f"{config.out} holds {held}: pass {resume}--overwrite to start again there, or choose "
                              f"another --out")
    if is_main:
        check_logs(config.out, config.resume)
    torch.manual_seed(config.seed)  # the same initial weights on every rank
    model = build_model(config).to(device)
    optimiser = make_optimiser(model, config, device)
    step = 0
    if ckpt is not None:
        check_weights(ckpt["model"], last)
        try:
            model.load_state_dict(ckpt["model"])
            optimiser = make_optimiser(model, config, device, ckpt["optimizer"])
        except (KeyError, RuntimeError, ValueError) as e:
            raise CheckpointError(f"{last}: does not resume this model and optimiser ({first_line(e)})") from e
        step = ckpt["step"]
    # The data before anything is written: a run that cannot read its data leaves the folder as it was.
    if dataset is None:
        dataset = training_set(config, progress=is_main and progress)
    if len(dataset) < config.batch_size * world:
        raise ConfigError(f"--batch-size {config.batch_size}: the dataset has {len(dataset)} pairs, fewer than one "
                          f"batch of {config.batch_size} per process x {world} processes")
    sets = curve.heldout_sets(config) if config.curve_every and is_main else {}
    # The curve's point at the first step (0, or the checkpoint's where it has no point yet:
    # a run stopped while measuring it); the rows from it on are measured again.
    measure_now = bool(sets) and step % config.curve_every == 0 and (
        not config.resume or step not in curve.steps_measured(config.out, sets))
    curve_kept = step - 1 if measure_now else step
    state = {"logger": None, "curve": None, "points": []}

    def prepare_output():
        """The run's folder, made ready before the first write (after the first step, or on
        Ctrl-C): the data and model have then loaded and run."""
        if state["logger"] is None and is_main:
            os.makedirs(config.out, exist_ok=True)
            remove_stale_temporaries(config.out)
            if config.overwrite and not config.resume:
                _clear_run(config.out)
            state["logger"] = Logger(config.out, start_step if config.resume else None)
            if sets or (config.resume and os.path.isfile(os.path.join(config.out, curve.CURVE))):
                state["curve"] = curve.CurveLog(config.out, curve_kept if config.resume else None)
        if state["curve"] is not None:  # the points measured before the folder was ready, too
            while state["points"]:
                state["curve"].write(*state["points"].pop(0))
        return state["logger"]

    def curve_point(at):
        state["points"].append((at, curve.measure(model, sets, device, config.seed)))
        if at > start_step:  # a step has run: the folder may be written
            prepare_output()

    start_step = step
    if measure_now:
        curve_point(step)
    net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None) \
        if distributed else model

    def checkpoint():
        if is_main:
            prepare_output()
            save_atomic(training_checkpoint(model, optimiser, step, config), last)

    bar = tqdm(total=config.steps, initial=step, disable=not (is_main and progress), unit="step",
               dynamic_ncols=True, file=sys.stderr)
    model.train()
    start, done_samples = time.perf_counter(), 0
    try:
        if step < config.steps:
            for step_now, batch in batches(dataset, config, world, rank, step):
                try:
                    out = training_step(net, optimiser, to_device(batch, device), config, step_now, rank)
                except (FloatingPointError, torch.linalg.LinAlgError) as e:  # diverged: NaN loss or weights
                    raise Diverged(f"the loss is nan at step {step_now + 1} ({first_line(e)}): the training "
                                   f"diverged; lower --lr ({config.lr:g}) or check the data") from e
                loss = out["loss"]
                step = step_now + 1
                done_samples += config.batch_size * world
                rate = done_samples / (time.perf_counter() - start)
                bar.update(1)
                bar.set_postfix(loss=f"{loss.item():.4f}", samples_per_s=f"{rate:.1f}")
                if is_main and (step % config.log_every == 0 or step == config.steps or step == 1):
                    row = {"step": step, "loss": loss.item(), "samples_per_s": rate,
                           "elapsed_s": time.perf_counter() - start}
                    row.update({k: v.item() for k, v in out.get("losses", {}).items()})
                    prepare_output().log(row)
                if sets and step % config.curve_every == 0:  # before the checkpoint: a resume from it has it
                    curve_point(step)
                if step % config.checkpoint_every == 0:
                    checkpoint()
                if step >= config.steps:
                    break
        if distributed:
            # DDP broadcasts rank 0's BatchNorm statistics before each forward; after the
            # last one every rank updated its own: end on rank 0's, as the checkpoint has.
            for buf in model.buffers():
                dist.broadcast(buf, 0)
        checkpoint()
    except KeyboardInterrupt:
        checkpoint()
        if is_main:
            print(f"\ninterrupted at step {step}: checkpoint saved to {last}; continue with --resume",
                  file=sys.stderr)
        raise
    finally:
        bar.close()
        for log in (state["logger"], state["curve"]):
            if log:
                log.close()
    if is_main and progress:
        peak = (f"; peak GPU memory {torch.cuda.max_memory_allocated(device) / 2**20:.0f} MiB"
                if device.type == "cuda" else "")
        curves = f", learning curve {os.path.join(config.out, curve.CURVE)} (.png)" if sets else ""
        print(f"trained {step} steps; checkpoint {last}, logs {os.path.join(config.out, LOG)}{curves}{peak}",
              file=sys.stderr)
    return model


def _clear_run(out):
    """--overwrite: the previous run's checkpoint and logs go (only those: other files stay)."""
    for name in (LAST, LOG, curve.CURVE, curve.PLOT):
        if os.path.isfile(os.path.join(out, name)) or os.path.islink(os.path.join(out, name)):
            os.remove(os.path.join(out, name))
    shutil.rmtree(os.path.join(out, EVENTS), ignore_errors=True)


@reported("python -m gave.train")
def main(argv=None):
    parser = add_debug_flag(add_arguments(argparse.ArgumentParser(
        prog="python -m gave.train", description="Train GAVE (or a UR&R baseline) on RGB-D pairs.",
        epilog="--resume continues the run in --out with its checkpoint's config; of the options only "
               + ", ".join("--" + n.replace("_", "-") for n in RESUMABLE) + " may change then.")))
    args = parser.parse_args(argv)
    try:
        given = given_values(args)  # the --config file is read here, once
        config = config_from(given)
    except ConfigError as e:
        parser.error(str(e))
    if config.resume and config.overwrite:
        parser.error("--resume continues a run and --overwrite starts one again: pass one of them")
    try:
        device = pick_device(config.device, int(os.environ.get("LOCAL_RANK", "0")))  # usage errors, before any work
    except ConfigError as e:
        parser.error(str(e))
    if config.amp and device.type != "cuda":
        parser.error(f"--amp needs a CUDA device (bfloat16 autocast), not {device}")
    try:
        # Rank 0 owns the folder before it reads the checkpoint it resumes (train() holds it again).
        with owned(config.out) if int(os.environ.get("RANK", "0")) == 0 else contextlib.nullcontext():
            checkpoint = None
            if config.resume:
                try:
                    config, checkpoint = resumed_config(config, dict(given["file"], **given["flags"]), "--resume")
                except ConfigError as e:
                    parser.error(str(e))
            train(config, checkpoint=checkpoint)
    except KeyboardInterrupt:
        sys.exit(130)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    main()
