"""Run configuration: the data options (DataConfig, shared by training, evaluation and the
comparison) and the training options (TrainConfig, which holds a DataConfig): the paper's
defaults, a YAML or TOML file on top, command-line flags on top of that. Every option is
checked where it is read (its type and valid range), for flags and files alike."""

import argparse
import dataclasses
import math
import os
import re
from dataclasses import dataclass, field, fields
from typing import Optional

import torch

from bilateral_slice import BACKENDS

from .encoder import FUSIONS
from .errors import UserError
from .models import MODELS


def _option(default, help=None, low=None, high=None, choices=None, check=None):
    """A field with what the command line and files need to know of it: its valid range
    (low and high inclusive), its choices, or a check(value) that returns an error or None."""
    return field(default=default, metadata={"help": help, "low": low, "high": high, "choices": choices,
                                            "check": check})


def check_frames(text):
    """None when text is a START:STOP fraction range (0 <= START < STOP <= 1), else what is wrong."""
    try:
        start, stop = (float(x) for x in text.split(":"))
    except ValueError:
        return "expected START:STOP fractions such as 0:0.7"
    if not 0 <= start < stop <= 1:
        return f"expected 0 <= START < STOP <= 1, got {text}"
    return None


def parse_intrinsics(text):
    """'fx,fy,cx,cy' -> four floats: fx, fy positive, all within gave.data.io's MAX_INTRINSIC."""
    from .data.io import MAX_INTRINSIC

    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        values = ()
    if (len(values) != 4 or not all(math.isfinite(v) and abs(v) <= MAX_INTRINSIC for v in values)
            or min(values[:2]) <= 0):
        raise ValueError(f"expected fx,fy,cx,cy (four finite numbers within {MAX_INTRINSIC:g} pixels, fx and fy "
                         f"positive), got {text!r}")
    return values


def _check_intrinsics(text):
    try:
        parse_intrinsics(text)
    except ValueError as e:
        return str(e)
    return None


# Bounds beyond which no run fits in memory: the pairs' tensors grow with size squared
# (a 4096x4096 pair is 0.5 GiB before the encoder's activations, many times that), GAVE's
# grid layers with n_grid (the paper uses 2 to 4; 64 bins make its geometric layers 20x
# the released model's). Within them a run that still does not fit is named by
# gave.train's out-of-memory error, which says what to lower.
MAX_SIZE, MAX_N_GRID = 4096, 64
DATASETS = ("synthetic", "scannet", "3dmatch", "tum")
# The split names of the datasets that have splits; the recorded sequences (3dmatch, tum)
# have none (--frames takes a part of each) and accept any of these.
ALL_SPLITS = ("train", "valid", "test", "all")


def dataset_splits(dataset):
    """The --split values a dataset takes (imported here: gave.data imports this module)."""
    from .data.readers import SCANNET_SPLIT_FILES
    from .data.synthetic import SPLITS

    return {"synthetic": SPLITS, "scannet": tuple(SCANNET_SPLIT_FILES) + ("all",)}.get(dataset, ALL_SPLITS)


def check_device(name):
    """None for auto, cpu, cuda or cuda:N, else what is wrong."""
    return None if re.fullmatch(r"auto|cpu|cuda(:[0-9]+)?", name) else f"expected auto, cpu, cuda or cuda:N, got {name!r}"


def pick_device(name, local_rank=0):
    """torch.device for "auto" (CUDA when visible), "cpu", "cuda" (this process's GPU under
    torchrun) or "cuda:N"; another name, or CUDA where none is visible, is a ConfigError."""
    problem = check_device(name)
    if problem:
        raise ConfigError(f"--device: {problem}")
    given = name
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{local_rank}"
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {given}: no CUDA device is visible (torch {torch.__version__}, "
                          f"CUDA {torch.version.cuda or 'not built'})")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ConfigError(f"--device {given}: torch sees {torch.cuda.device_count()} CUDA devices (cuda:0 to "
                          f"cuda:{torch.cuda.device_count() - 1})")
    return device


@dataclass
class DataConfig:
    """Which RGB-D pairs: the one set of data options, passed whole to build_dataset."""

    dataset: str = _option("synthetic", "synthetic | scannet | 3dmatch | tum", choices=DATASETS)
    root: Optional[str] = _option(None, "the dataset's folder (all but synthetic)")
    split: str = _option("train", "synthetic: train | test; scannet: train | valid | test | all", choices=ALL_SPLITS)
    frames: str = _option("0:1", "fraction range of each sequence's frames, e.g. 0:0.7", check=check_frames)
    spacing: int = _option(20, "frames between the two views of a pair", low=1)
    size: int = _option(128, "square image size, a multiple of 8", low=16, high=MAX_SIZE,
                        check=lambda v: None if v % 8 == 0 else f"must be a multiple of 8, got {v}")
    scenes: int = _option(64, "synthetic: scenes", low=1)
    pairs_per_scene: int = _option(8, "synthetic: pairs a scene", low=1)
    intrinsics: Optional[str] = _option(None, "fx,fy,cx,cy of a TUM sequence whose folder name names no camera",
                                        check=_check_intrinsics)
    skip_invalid: bool = _option(False, "skip pairs without enough valid depth (counted) instead of stopping")


@dataclass
class TrainConfig:
    # model
    model: str = _option("gave", "gave | urr-rgb | urr-rgbd (UR&R's RGB and RGB-D encoders)", choices=MODELS)
    fusion: str = _option("llt", "GAVE's fusion strategy", choices=FUSIONS)
    n_grid: int = _option(3, "GAVE: depth bins of the bilateral grids", low=1, high=MAX_N_GRID)
    n_group: int = _option(16, "GAVE: channel groups of the LLT layers (divides 64)", low=1,
                           check=lambda v: None if 64 % v == 0 else f"must divide 64, got {v}")
    scales: int = _option(2, "GAVE: scales of LLT fusion", low=1, high=3)
    backend: str = _option("auto", "bilateral_slice backend of the LLT layers", choices=("auto",) + BACKENDS)
    supervised: bool = _option(False, "ground-truth pose loss instead of UR&R's losses")
    # data
    data: DataConfig = field(default_factory=DataConfig)
    # Several sources of training pairs ([[sources]] tables of a config file, each a
    # DataConfig): the training set is all their pairs; empty, it is `data`'s alone.
    sources: list = field(default_factory=list)
    # The learning curve's held-out sets ([[heldout]] tables): {name: DataConfig}.
    heldout: dict = field(default_factory=dict)
    workers: int = _option(0, "data-loading processes", low=0)
    cache: bool = _option(False, "load every pair once into memory (with --workers processes)")
    # optimisation (the paper's: Adam, lr 1e-4, eps 1e-4, weight decay 1e-6, batch 8)
    batch_size: int = _option(8, "pairs a step, per process", low=1)
    steps: int = _option(1000, "steps in all (on resume: the total to reach)", low=1)
    lr: float = _option(1e-4, "Adam's learning rate", check=lambda v: None if v > 0 else "must be > 0")
    eps: float = _option(1e-4, "Adam's eps", check=lambda v: None if v > 0 else "must be > 0")
    weight_decay: float = _option(1e-6, "Adam's weight decay", low=0.0)
    seed: int = _option(0, "initial weights, synthetic scenes, data order and the alignment's subsets", low=0)
    device: str = _option("auto", "auto | cpu | cuda | cuda:N", check=check_device)
    amp: bool = _option(False, "bfloat16 autocast of the encoder (CUDA)")
    # output
    out: str = _option("runs/gave", "the run's folder: checkpoint, logs",
                       check=lambda v: None if v.strip() else "must name a folder, got ''")
    log_every: int = _option(10, "steps between log rows", low=1)
    curve_every: int = _option(0, "steps between learning-curve points on the held-out sets (curve.csv, curve.png); "
                                  "0: no curve", low=0)
    curve_pairs: int = _option(16, "the learning curve's pairs per held-out set at most (spread over the set)", low=1)
    checkpoint_every: int = _option(100, "steps between checkpoints", low=1)
    resume: bool = _option(False, "continue the run in --out where it stopped")
    overwrite: bool = _option(False, "start again in an --out that holds a run (its checkpoint and logs go)")


# What a resumed run may change: how far it goes and how it reports, not what it trains.
RESUMABLE = ("steps", "workers", "cache", "device", "log_every", "checkpoint_every", "resume", "backend",
             "curve_every")


def check_value(f, value):
    """None when value suits field f, else what is wrong (type, range, choices)."""
    meta, default = f.metadata, f.default
    if value is None:
        return None if default is None else "must be given"
    kind = type(default) if default is not None and default is not dataclasses.MISSING else str
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is str and isinstance(value, (int, float)) and not isinstance(value, bool):
        return f"must be text, got the number {value!r} (quote it in a file: \"...\")"
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        return f"must be {kind.__name__}, got {value!r}"
    if kind is float and not math.isfinite(value):
        return f"must be finite, got {value!r}"
    if meta.get("low") is not None and value < meta["low"]:
        return f"must be >= {meta['low']}, got {value!r}"
    if meta.get("high") is not None and value > meta["high"]:
        return f"must be <= {meta['high']}, got {value!r}"
    if meta.get("choices") and value not in meta["choices"]:
        return f"must be one of {list(meta['choices'])}, got {value!r}"
    return meta["check"](value) if meta.get("check") else None


# TrainConfig's fields that hold data sets rather than one option (no flag of their own).
SET_FIELDS = ("data", "sources", "heldout")


def _option_fields(cls):
    return [f for f in fields(cls) if f.name not in SET_FIELDS]


DATA_FIELDS = {f.name for f in fields(DataConfig)}


class ConfigError(UserError, ValueError):
    """An option (flag, file entry or checkpoint value) that cannot be used; the message
    names it and what is expected."""


def merge(config, values, source):
    """A copy of config (TrainConfig or DataConfig) with `values` applied: names flat, or
    nested under "data"; unknown names, wrong types and values out of range are errors."""
    nested = isinstance(config, TrainConfig)
    out = dataclasses.replace(config, data=dataclasses.replace(config.data)) if nested else dataclasses.replace(config)
    own = {f.name: f for f in _option_fields(type(config))}
    data = {f.name: f for f in fields(DataConfig)}
    for name, value in values.items():
        key = name.replace("-", "_")
        if nested and key == "data" and isinstance(value, dict):
            out.data = merge(out.data, value, source)
            continue
        if key in own:
            target, f = out, own[key]
        elif nested and key in data:
            target, f = out.data, data[key]
        else:
            raise ConfigError(f"{source}: unknown option {name!r}; known: {sorted(set(own) | set(data))}")
        problem = check_value(f, value)
        if problem:
            raise ConfigError(f"{source}: option {name!r} {problem}")
        if isinstance(f.default, float) and isinstance(value, int):
            value = float(value)
        setattr(target, key, value)
    return out


_YAML_INT, _YAML_FLOAT = "tag:yaml.org,2002:int", "tag:yaml.org,2002:float"


def _yaml_without_duplicates(stream, path):
    """yaml.safe_load, except that a key given twice in one mapping is an error naming it
    (YAML would keep the last silently; TOML refuses it itself)."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    # Numbers as YAML 1.2 (and the README) write them: 1e-4 is a float (YAML 1.1 wants
    # 1.0e-4 and reads 1e-4 as text), 0:0.7 and 1:30 are text, not base-60 numbers.
    Loader.yaml_implicit_resolvers = {
        first: [(tag, rx) for tag, rx in resolvers if tag not in (_YAML_INT, _YAML_FLOAT)]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
    Loader.add_implicit_resolver(_YAML_INT, re.compile(r"^[-+]?[0-9]+$"), list("-+0123456789"))
    Loader.add_implicit_resolver(_YAML_FLOAT, re.compile(
        r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"),
        list("-+0123456789."))
    Loader.add_constructor(_YAML_INT, lambda loader, node: int(loader.construct_scalar(node), 10))

    def mapping(loader, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=deep)
            if key in seen:
                raise ConfigError(f"{path}, line {key_node.start_mark.line + 1}: option {key!r} is given twice "
                                  f"(first on line {seen[key]})")
            seen[key] = key_node.start_mark.line + 1
        return loader.construct_mapping(node, deep=deep)

    Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    return yaml.load(stream, Loader=Loader)


def read_file(path):
    if not os.path.isfile(path):
        raise ConfigError(f"config file not found: {path}")
    try:
        if path.endswith(".toml"):
            import tomllib

            with open(path, "rb") as f:
                data = tomllib.load(f)
        elif path.endswith((".yaml", ".yml")):
            with open(path, encoding="utf-8") as f:
                data = _yaml_without_duplicates(f, path) or {}
        else:
            raise ConfigError(f"config file must be .yaml, .yml or .toml, got {path}")
    except (OSError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"{path}: cannot read it: {e}") from e
    except Exception as e:  # yaml's own errors
        raise ConfigError(f"{path}: cannot read it: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of option names to values")
    return data


# The options only some models or datasets use: one of them set (to other than its
# default) for a model or dataset that does not use it is refused, not recorded unused.
USED_BY = {"fusion": ("model", ("gave",)), "n_grid": ("model", ("gave",)), "n_group": ("model", ("gave",)),
           "scales": ("model", ("gave",)), "backend": ("model", ("gave",)),
           "scenes": ("dataset", ("synthetic",)), "pairs_per_scene": ("dataset", ("synthetic",)),
           "root": ("dataset", ("scannet", "3dmatch", "tum")), "frames": ("dataset", ("scannet", "3dmatch", "tum")),
           "spacing": ("dataset", ("scannet", "3dmatch", "tum")),
           "skip_invalid": ("dataset", ("scannet", "3dmatch", "tum")), "intrinsics": ("dataset", ("tum",))}


def check_data(data, source="command line"):
    """The checks across data options, once every source is merged: the split must be one
    of the dataset's, and a recorded dataset needs its root folder."""
    splits = dataset_splits(data.dataset)
    if data.split not in splits:
        raise ConfigError(f"{source}: option 'split' must be one of {list(splits)} for the {data.dataset} dataset, "
                          f"got {data.split!r}")
    if data.dataset != "synthetic" and not data.root:
        raise ConfigError(f"{source}: option 'root' must be given for the {data.dataset} dataset: --root FOLDER "
                          f"(the folder that holds its frames)")
    return data


def check_used(config, given, defaults, source="command line"):
    """Refuses an option of `given` ({name: value}) that config's model or dataset does
    not use (USED_BY), unless it is the default's (`defaults`: a config of config's type)
    anyway; config: a TrainConfig or a DataConfig."""
    data = config.data if isinstance(config, TrainConfig) else config
    default_data = defaults.data if isinstance(defaults, TrainConfig) else defaults
    for name, value in given.items():
        name = name.replace("-", "_")
        if name not in USED_BY:
            continue
        owner, users = USED_BY[name]
        chosen = config.model if owner == "model" else data.dataset
        default = getattr(default_data if name in DATA_FIELDS else defaults, name)
        if chosen not in users and value != default:
            raise ConfigError(f"{source}: option {name!r} ({value!r}) is not used by the {owner} {chosen!r} (only "
                              f"by {', '.join(users)}): leave it out")


def _flag_type(f):
    """An argparse type that checks the field's range, so that a bad flag is an argparse
    error (exit status 2) naming the flag and its valid values."""
    default = f.default

    def parse(text):
        kind = int if isinstance(default, int) else float if isinstance(default, float) else str
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
        problem = check_value(f, value)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return value

    return parse


def device_flag(text):
    """An argparse type for --device: auto, cpu, cuda or cuda:N, CUDA only where torch
    sees it (a usage error, exit status 2, like every option's)."""
    problem = check_device(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    try:
        pick_device(text)
    except ConfigError as e:  # argparse names the flag itself
        raise argparse.ArgumentTypeError(str(e).removeprefix(f"--device {text}: ")) from None
    return text


def whole_number(low, high=None):
    """An argparse type: a whole number >= low (and <= high where given; an argparse error
    naming the flag otherwise)."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < low or (high is not None and value > high):
            within = f">= {low}" if high is None else f"from {low} to {high}"
            raise argparse.ArgumentTypeError(f"expected a whole number {within}, got {text!r}")
        return value
    return parse


def add_options(parser, cls, defaults=None, skip=()):
    """A flag for each of cls's options (TrainConfig or DataConfig), with its help and
    the default of `defaults` (an instance) where given."""
    for f in _option_fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name) if defaults is not None else f.default
        text = f"{f.metadata.get('help') or ''} (default {default})".strip()
        if isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            parser.add_argument(flag, type=_flag_type(f), default=None, help=text)
    return parser


def add_arguments(parser):
    """The training command line: --config and every TrainConfig and DataConfig option."""
    parser.add_argument("--config", help="YAML or TOML file of options (flags override it)")
    add_options(parser, TrainConfig)
    add_options(parser, DataConfig)
    return parser


def given_options(args, cls):
    return {f.name: getattr(args, f.name) for f in _option_fields(cls)
            if getattr(args, f.name, None) is not None}


def given_values(args):
    """What a training command line gives: its --config file's options (read here, once)
    and its flags, which override them."""
    return {"file": read_file(args.config) if args.config else {}, "source": args.config,
            "flags": dict(given_options(args, TrainConfig), **given_options(args, DataConfig))}


def check_sets(config, source="command line"):
    """The checks across a run's data sets: every source and held-out set at the run's size
    (a batch stacks pairs of one size), and held-out sets for a learning curve to measure."""
    for what, data in [(f"sources[{i}]", d) for i, d in enumerate(config.sources)] + [
            (f"held-out set {name!r}", d) for name, d in config.heldout.items()]:
        if data.size != config.data.size:
            raise ConfigError(f"{source}: {what} has size {data.size}, the run {config.data.size}: one size for all")
    if config.curve_every and not config.heldout:
        raise ConfigError(f"{source}: option 'curve_every' ({config.curve_every}) needs held-out sets: [[heldout]] "
                          f"tables in the config file (or --curve-every 0)")
    return config


def config_from(given):
    """The TrainConfig of given_values(args): the defaults, the file, then the flags; a
    file's [[sources]] and [[heldout]] tables as gave.sources reads them."""
    from .sources import TABLES, sets_from_file

    file = dict(given["file"])
    tables = {key: file.pop(key) for key in TABLES if key in file}
    flat = dict(file)
    flat.update(flat.pop("data", None) or {})
    config = TrainConfig()
    if given["source"]:
        config = merge(config, file, given["source"])
    config = merge(config, given["flags"], "command line")
    if tables:
        config = dataclasses.replace(config, **sets_from_file(tables, flat, given["flags"], given["source"]))
    if not config.resume:  # a resumed run takes the checkpoint's config, checked when it was trained
        if config.sources:  # each source's data options were checked with it
            flat, flags = ({k: v for k, v in d.items() if k.replace("-", "_") not in DATA_FIELDS}
                           for d in (flat, given["flags"]))
        else:
            check_data(config.data)
            flags = given["flags"]
        check_used(config, flat, TrainConfig(), given["source"])
        check_used(config, flags, TrainConfig())
        check_sets(config, given["source"] or "command line")
    return config


def from_args(args, parser=None):
    """Defaults, then --config's file, then the flags that were given. With a parser, a
    bad file or value is its error (exit status 2, no traceback)."""
    try:
        return config_from(given_values(args))
    except ConfigError as e:
        if parser is None:
            raise
        parser.error(str(e))


def data_from_args(args, defaults, parser=None):
    """The DataConfig of a command line made with add_options(parser, DataConfig, defaults)."""
    try:
        given = given_options(args, DataConfig)
        data = check_data(merge(defaults, given, "command line"))
        check_used(data, given, defaults)
        return data
    except ConfigError as e:
        if parser is None:
            raise
        parser.error(str(e))


def train_config_from_dict(values, source):
    """A TrainConfig from a checkpoint's saved config: nested (this format) or flat (the
    data options beside the others, as checkpoints before DataConfig hold them)."""
    from .sources import TABLES, sets_from_checkpoint

    values = dict(values)
    values.pop("boost_alignment", None)
    sets = sets_from_checkpoint({key: values.pop(key) for key in TABLES if key in values}, source)
    return dataclasses.replace(merge(TrainConfig(), values, source), **sets)
