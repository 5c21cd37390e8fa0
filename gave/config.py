"""Training configuration: the paper's defaults, a YAML or TOML file on top, command-line
flags on top of that."""

import argparse
import dataclasses
import os
from dataclasses import dataclass, fields
from typing import Optional


@dataclass
class TrainConfig:
    # model
    model: str = "gave"  # gave | urr-rgb | urr-rgbd
    fusion: str = "llt"  # GAVE's fusion strategy (gave.encoder.FUSIONS)
    n_grid: int = 3
    n_group: int = 16
    scales: int = 2
    backend: str = "auto"  # bilateral_slice backend of the LLT layers
    supervised: bool = False  # ground-truth pose loss instead of UR&R's losses
    # data
    dataset: str = "synthetic"  # synthetic | scannet | 3dmatch | tum
    root: Optional[str] = None
    split: str = "train"
    frames: str = "0:1"  # fraction range of each sequence's frames
    spacing: int = 20
    size: int = 128
    scenes: int = 64  # synthetic only
    pairs_per_scene: int = 8  # synthetic only
    workers: int = 0  # data-loading processes
    cache: bool = False  # load every pair once into memory (with `workers` processes)
    # optimisation (the paper's: Adam, lr 1e-4, eps 1e-4, weight decay 1e-6, batch 8)
    batch_size: int = 8  # per process
    steps: int = 1000
    lr: float = 1e-4
    eps: float = 1e-4
    weight_decay: float = 1e-6
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    amp: bool = False  # bfloat16 autocast of the encoder, CUDA only
    # output
    out: str = "runs/gave"
    log_every: int = 10
    checkpoint_every: int = 100
    resume: bool = False


def _read_file(path):
    if not os.path.isfile(path):
        raise FileNotFoundError(f"config file not found: {path}")
    if path.endswith(".toml"):
        import tomllib

        with open(path, "rb") as f:
            data = tomllib.load(f)
    elif path.endswith((".yaml", ".yml")):
        import yaml

        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f) or {}
    else:
        raise ValueError(f"config file must be .yaml, .yml or .toml, got {path}")
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of option names to values")
    return data


def merge(config, values, source):
    """A copy of config with `values` applied; unknown names and wrong types are errors."""
    known = {f.name: f for f in fields(config)}
    out = dataclasses.replace(config)
    for name, value in values.items():
        key = name.replace("-", "_")
        if key not in known:
            raise ValueError(f"{source}: unknown option {name!r}; known: {sorted(known)}")
        default = getattr(TrainConfig, key) if hasattr(TrainConfig, key) else None
        if value is not None and default is not None and not isinstance(value, type(default)):
            if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            else:
                raise ValueError(f"{source}: option {name!r} must be {type(default).__name__}, "
                                 f"got {value!r}")
        setattr(out, key, value)
    return out


def _flag_type(f):
    default = f.default
    if isinstance(default, bool):
        return None
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    return str


def add_arguments(parser):
    parser.add_argument("--config", help="YAML or TOML file of options (flags override it)")
    for f in fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        if isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None,
                                help=f"(default {f.default})")
        else:
            parser.add_argument(flag, type=_flag_type(f), default=None, help=f"(default {f.default})")
    return parser


def from_args(args):
    """Defaults, then --config's file, then the flags that were given."""
    config = TrainConfig()
    if args.config:
        config = merge(config, _read_file(args.config), args.config)
    given = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if getattr(args, f.name) is not None}
    return merge(config, given, "command line")
