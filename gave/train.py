"""Training: python -m gave.train [--config file.yaml] [--flag value ...]

Unsupervised (UR&R's losses) or supervised (ground-truth pose), GAVE with any fusion or
UR&R's encoders, on CPU or CUDA, one process or many (torchrun: DistributedDataParallel,
rank-0 logging and checkpoints). Checkpoints are written atomically and hold model,
optimiser, step and config; --resume continues exactly: the data order and the
alignment's random subsets are functions of (seed, step), not of a running state.
"""

import argparse
import csv
import dataclasses
import os
import sys
import time
import warnings

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from .config import TrainConfig, add_arguments, from_args
from .data import InMemory, build_dataset
from .models import build_encoder
from .pipeline import Registration

CHECKPOINT_FORMAT = "gave-train-1"
LAST = "last.pt"


def pick_device(name, local_rank=0):
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{local_rank}"
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {name!r} asked for, but no CUDA device is visible")
    return device


def save_atomic(obj, path):
    """torch.save to a temporary file in the same folder, flushed, then renamed over
    `path`: a crash leaves either the old checkpoint or the new one, never half of one."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def build_model(config):
    encoder = build_encoder(config.model, config.fusion, config.n_grid, config.n_group, config.scales,
                            config.backend)
    return Registration(encoder)


def load_checkpoint(path, map_location="cpu"):
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a checkpoint written by gave.train")
    return ckpt


def export_weights(checkpoint_path, path, dtype=torch.float16):
    """A small copy of a training checkpoint for sharing: the model's weights in `dtype`
    (float16 halves them), its config and step, no optimiser state. It loads like any
    checkpoint (model_from_checkpoint, gave.evaluate); weights come back as float32."""
    ckpt = load_checkpoint(checkpoint_path)
    model = {k: v.to(dtype) if v.is_floating_point() else v for k, v in ckpt["model"].items()}
    save_atomic({"format": CHECKPOINT_FORMAT, "model": model, "step": ckpt["step"], "config": ckpt["config"]},
                path)


def model_from_checkpoint(path_or_checkpoint, backend=None):
    """(Registration model with the checkpoint's weights, its TrainConfig), from a path
    or an already loaded checkpoint dict."""
    ckpt = load_checkpoint(path_or_checkpoint) if isinstance(path_or_checkpoint, str) else path_or_checkpoint
    config = TrainConfig(**ckpt["config"])
    if backend:
        config.backend = backend
    model = build_model(config)
    model.load_state_dict(ckpt["model"])
    return model, config


def _step_generator(config, step, rank):
    # The alignment's random subsets depend only on (seed, step, rank): resumable exactly.
    return torch.Generator().manual_seed(config.seed * 1_000_003 + step * 7919 + rank)


class Logger:
    """CSV always, TensorBoard event files when tensorboard is installed (rank 0 only)."""

    FIELDS = ("step", "loss", "photometric", "depth", "correspondence", "samples_per_s", "elapsed_s")

    def __init__(self, out, resume):
        self.csv_path = os.path.join(out, "log.csv")
        new = not (resume and os.path.exists(self.csv_path))
        self.file = open(self.csv_path, "w" if new else "a", newline="", encoding="utf-8")
        self.csv = csv.DictWriter(self.file, self.FIELDS)
        if new:
            self.csv.writeheader()
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(os.path.join(out, "tensorboard"))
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


def _batches(dataset, config, world, rank, start_step):
    """(step, batch) from start_step on: each epoch's order is DistributedSampler's for
    (seed, epoch), so a resumed run sees exactly the batches it would have seen."""
    per_epoch = len(dataset) // (config.batch_size * world)
    if per_epoch == 0:
        raise ValueError(f"the dataset has {len(dataset)} pairs, fewer than one batch of "
                         f"{config.batch_size} per process x {world} processes")
    sampler = DistributedSampler(dataset, world, rank, shuffle=True, seed=config.seed, drop_last=True)
    step = start_step
    while True:
        epoch, skip = divmod(step, per_epoch)
        sampler.set_epoch(epoch)
        order = list(sampler)[skip * config.batch_size:per_epoch * config.batch_size]
        workers = 0 if isinstance(dataset, InMemory) else config.workers  # nothing left to load
        loader = DataLoader(dataset, config.batch_size, sampler=order, num_workers=workers,
                            drop_last=True, persistent_workers=False)
        for batch in loader:
            yield step, batch
            step += 1


def _to(batch, device):
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def training_set(config, progress=True):
    """The training pairs that `config` names, in memory if config.cache."""
    dataset = build_dataset(config.dataset, config.root, config.split, config.size, config.spacing,
                            config.frames, config.scenes, config.pairs_per_scene, config.seed)
    return InMemory(dataset, config.workers, progress) if config.cache else dataset


def train(config, progress=True, dataset=None):
    """Train and return the (unwrapped) Registration model. Under torchrun (WORLD_SIZE > 1)
    each process trains its shard: NCCL on CUDA, gloo on CPU. `dataset`, when given, is
    training_set(config) made earlier (runs that share their pairs load them once)."""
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
        raise ValueError("--amp needs a CUDA device")
    is_main = rank == 0
    torch.manual_seed(config.seed)  # the same initial weights on every rank
    model = build_model(config).to(device)
    model.amp = config.amp
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr, eps=config.eps,
                                 weight_decay=config.weight_decay)
    os.makedirs(config.out, exist_ok=True)
    last = os.path.join(config.out, LAST)
    step = 0
    if config.resume:
        if not os.path.exists(last):
            raise FileNotFoundError(f"--resume: no checkpoint at {last}")
        ckpt = load_checkpoint(last)
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimizer"])
        step = ckpt["step"]
    if dataset is None:
        dataset = training_set(config, progress=is_main and progress)
    net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None) \
        if distributed else model

    def checkpoint():
        if is_main:
            save_atomic({"format": CHECKPOINT_FORMAT, "model": model.state_dict(),
                         "optimizer": optimiser.state_dict(), "step": step,
                         "config": dataclasses.asdict(config)}, last)

    logger = Logger(config.out, config.resume) if is_main else None
    bar = tqdm(total=config.steps, initial=step, disable=not (is_main and progress), unit="step",
               dynamic_ncols=True, file=sys.stderr)
    model.train()
    start, done_samples = time.perf_counter(), 0
    try:
        if step < config.steps:
            for step_now, batch in _batches(dataset, config, world, rank, step):
                b = _to(batch, device)
                out = net(b["rgb0"], b["depth0"], b["rgb1"], b["depth1"], b["K"], Rt_gt=b["Rt"],
                          supervised=config.supervised, generator=_step_generator(config, step_now, rank))
                loss = out["loss"]
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"step {step_now}: the loss is {loss.item()}")
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                optimiser.step()
                step = step_now + 1
                done_samples += config.batch_size * world
                rate = done_samples / (time.perf_counter() - start)
                bar.update(1)
                bar.set_postfix(loss=f"{loss.item():.4f}", samples_per_s=f"{rate:.1f}")
                if is_main and (step % config.log_every == 0 or step == config.steps or step == 1):
                    row = {"step": step, "loss": loss.item(), "samples_per_s": rate,
                           "elapsed_s": time.perf_counter() - start}
                    row.update({k: v.item() for k, v in out.get("losses", {}).items()})
                    logger.log(row)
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
        if logger:
            logger.close()
    if is_main and progress:
        peak = (f"; peak GPU memory {torch.cuda.max_memory_allocated(device) / 2**20:.0f} MiB"
                if device.type == "cuda" else "")
        print(f"trained {step} steps; checkpoint {last}, logs {os.path.join(config.out, 'log.csv')}{peak}",
              file=sys.stderr)
    return model


def main(argv=None):
    parser = add_arguments(argparse.ArgumentParser(
        prog="python -m gave.train", description="Train GAVE (or a UR&R baseline) on RGB-D pairs."))
    config = from_args(parser.parse_args(argv))
    try:
        train(config)
    except KeyboardInterrupt:
        sys.exit(130)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    main()
