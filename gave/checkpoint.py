"""Checkpoints, the one home of their formats (described in docs/checkpoints.md), and the
models built from them.

- gave.train's checkpoints ("gave-train-1"): a dict of the model's state dict, the
  optimiser's (absent in shared exports), the step and the TrainConfig as a dict; written
  atomically, read with torch.load(weights_only=True), so that a file cannot run code.
- The authors' released GAVE checkpoints (GAVE_3dmatch.pkl, GAVE_scannet.pkl): torch.save'd
  dicts whose "model" holds a DataParallel state dict of the whole registration model
  ("module.encode.*" is the GAVE encoder) and "cfg" a pickled yacs CfgNode. They are read by
  a restricted unpickler that admits only what that format holds (tensors and their
  storages, ordered dicts, the CfgNode as a plain dict), so yacs need not be installed and a
  planted payload is refused by name, never run.

Train, evaluate, compare and demo build their models and pick their device here.
"""

import collections
import dataclasses
import glob
import os
import pickle
import shutil

import torch

from .config import ConfigError, TrainConfig, pick_device, train_config_from_dict  # noqa: F401 (pick_device: re-exported)
from .encoder import GAVEEncoder
from .errors import UserError, first_line
from .models import build_encoder
from .pipeline import Registration

FORMAT = "gave-train-1"
LAST = "last.pt"
RELEASED_PREFIX = "module.encode."
# Modules the released code builds but never uses in its forward pass.
RELEASED_UNUSED = ("layer3.", "layer4.", "dlayer3.", "dlayer4.", "se1.", "se2.", "se3.", "se4.",
                   "outconv2.", "doutconv.", "dencoder.", "depthencoder.")


class CheckpointError(UserError, ValueError):
    """A file that is not a checkpoint this code reads, or one that does not fit its model."""


class NotTrainFormat(CheckpointError):
    """A file that is not in gave.train's format at all (it may be a released one)."""


def build_model(config: TrainConfig):
    encoder = build_encoder(config.model, config.fusion, config.n_grid, config.n_group, config.scales,
                            config.backend)
    return Registration(encoder, amp=config.amp)


# --- gave.train's format

class SaveError(UserError, OSError):
    """A checkpoint could not be written (a full disk, no permission); the previous one stays."""


def save_atomic(obj, path):
    """torch.save to a temporary file in the same folder, flushed, then renamed over
    `path`: a crash leaves either the old checkpoint or the new one, never half of one. A
    failed write is a SaveError naming the file and the cause (torch's own message for a
    full disk names neither)."""
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:
        folder = os.path.dirname(os.path.abspath(path))
        try:
            free = f"{shutil.disk_usage(folder).free / 2**20:.1f} MiB free there"
        except OSError:
            free = "its disk could not be asked how much is free"
        kept = "the previous file is kept" if os.path.exists(path) else "no earlier file existed"
        raise SaveError(f"could not write {path} ({first_line(e)}; {free}); {kept}") from e
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def remove_stale_temporaries(folder):
    """The temporaries that a process killed while saving left in `folder` (none of them
    is a checkpoint: the rename never happened)."""
    for tmp in glob.glob(os.path.join(glob.escape(folder), "*.pt.tmp-*")):
        os.remove(tmp)


def training_checkpoint(model, optimiser, step, config):
    return {"format": FORMAT, "model": model.state_dict(), "optimizer": optimiser.state_dict(), "step": step,
            "config": dataclasses.asdict(config)}


def load_checkpoint(path, map_location="cpu"):
    """A gave.train checkpoint, read without running code from the file; what is wrong with
    a file that is not one is a CheckpointError naming it (NotTrainFormat where the file is
    not in this format at all)."""
    if os.path.isfile(path) and os.path.getsize(path) == 0:
        raise CheckpointError(f"{path} is empty (0 bytes): not a checkpoint (a copy or save that never finished?)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:
        raise NotTrainFormat(f"{path} is not a gave.train checkpoint that loads safely: {first_line(e)}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise NotTrainFormat(f"{path} is not a checkpoint written by gave.train (format {FORMAT})")
    for key, kind, what in (("model", dict, "the model's state dict"), ("step", int, "the step"),
                            ("config", dict, "the training config")):
        if not isinstance(ckpt.get(key), kind):
            found = "missing" if key not in ckpt else f"a {type(ckpt[key]).__name__}"
            raise CheckpointError(f"{path}: its {key!r} entry ({what}) is {found}: the file is damaged or was "
                                  f"edited")
    return ckpt


def checkpoint_config(ckpt, source):
    """The TrainConfig a checkpoint was trained with."""
    try:
        return train_config_from_dict(ckpt["config"], f"{source}'s config")
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{source}: its config does not load: {e}") from e


def export_weights(checkpoint_path, path, dtype=torch.float16):
    """A small copy of a training checkpoint for sharing: the model's weights in `dtype`
    (float16 halves them), its config and step, no optimiser state. It loads like any
    checkpoint (model_from_checkpoint, gave.evaluate); weights come back as float32."""
    ckpt = load_checkpoint(checkpoint_path)
    model = {k: v.to(dtype) if v.is_floating_point() else v for k, v in ckpt["model"].items()}
    save_atomic({"format": FORMAT, "model": model, "step": ckpt["step"], "config": ckpt["config"]}, path)


def check_weights(state, source):
    """A state dict's weights must be a mapping of names to tensors, all finite: a
    CheckpointError naming `source` otherwise (NaN weights would end in the alignment's
    SVD, far from the file)."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{source}: its 'model' entry is a {type(state).__name__}, not a state dict of "
                              f"names and tensors")
    for key, value in state.items():
        if not isinstance(key, str) or not torch.is_tensor(value):
            raise CheckpointError(f"{source}: its 'model' entry holds {key!r}: {type(value).__name__}; a state dict "
                                  f"maps names (text) to tensors")
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"non-finite weights in {source}: {len(bad)} tensors hold NaN or inf "
                              f"({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''})")
    return state


def model_from_checkpoint(path_or_checkpoint, backend=None, source=None):
    """(Registration model with the checkpoint's weights, its TrainConfig), from a path
    or an already loaded checkpoint dict."""
    if isinstance(path_or_checkpoint, str):
        source = source or path_or_checkpoint
        ckpt = load_checkpoint(path_or_checkpoint)
    else:
        ckpt = path_or_checkpoint
    config = checkpoint_config(ckpt, source or "the checkpoint")
    check_weights(ckpt["model"], source or "the checkpoint")
    if backend:
        config.backend = backend
    model = build_model(config)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise CheckpointError(f"{source or 'the checkpoint'}: its weights do not fit the model its config describes "
                              f"({config.model}, fusion {config.fusion}, n_grid {config.n_grid}, n_group "
                              f"{config.n_group}, scales {config.scales}): {first_line(e)}") from e
    return model, config


# --- the authors' released format

class _Cfg(dict):
    """yacs' CfgNode, as a plain dict of what it held."""

    def __setstate__(self, state):
        if isinstance(state, dict):
            self.update(state)


# What a released checkpoint's pickle may name, and nothing else.
_RELEASED_GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): torch._utils._rebuild_parameter,
    ("yacs.config", "CfgNode"): _Cfg,
    **{("torch", name): getattr(torch, name) for name in (
        "FloatStorage", "DoubleStorage", "HalfStorage", "BFloat16Storage", "LongStorage", "IntStorage",
        "ShortStorage", "CharStorage", "ByteStorage", "BoolStorage")},
}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        try:
            return _RELEASED_GLOBALS[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"refusing to load {module}.{name}: a released GAVE checkpoint holds only tensors, dicts and "
                f"its yacs config, so this file is not one (it may run code when unpickled)") from None


class _RestrictedPickle:
    """What torch.load(pickle_module=...) needs: Unpickler and load."""

    Unpickler = _RestrictedUnpickler

    @staticmethod
    def load(f, **kwargs):
        return _RestrictedUnpickler(f, **kwargs).load()


def read_released(path):
    """A released GAVE checkpoint's dict, through the restricted unpickler."""
    try:
        return torch.load(path, map_location="cpu", pickle_module=_RestrictedPickle, weights_only=False)
    except FileNotFoundError:
        raise
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{path}: {e}") from e
    except Exception as e:
        raise CheckpointError(f"{path} is not a released GAVE checkpoint: {first_line(e)}") from e


def released_encoder_state(state):
    """The encoder's entries of a released model state dict, prefix removed, unused
    modules dropped."""
    out = {}
    for key, value in state.items():
        if not key.startswith(RELEASED_PREFIX):
            continue
        name = key[len(RELEASED_PREFIX):]
        if not name.startswith(RELEASED_UNUSED):
            out[name] = value
    if not out:
        raise CheckpointError(f"no '{RELEASED_PREFIX}*' entries in the checkpoint: not a released GAVE model")
    return out


def load_released_encoder(path_or_checkpoint, backend="auto", source=None):
    """A GAVEEncoder (released defaults) with the weights of a released checkpoint; a
    missing, misshapen or non-finite weight is an error naming it and the file (`source`
    where a loaded dict is given)."""
    if isinstance(path_or_checkpoint, str):
        source = source or path_or_checkpoint
        ckpt = read_released(path_or_checkpoint)
    else:
        ckpt = path_or_checkpoint
    source = source or "the checkpoint"
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise CheckpointError(f"{source}: a released GAVE checkpoint is a dict with a 'model' state dict")
    try:
        state = released_encoder_state(check_weights(ckpt["model"], source))
    except CheckpointError as e:
        if source in str(e):
            raise
        raise CheckpointError(f"{source}: {e}") from None
    encoder = GAVEEncoder(backend=backend)
    try:
        missing, unexpected = encoder.load_state_dict(state, strict=False)
    except RuntimeError as e:  # a weight of the wrong shape
        detail = " ".join(str(e).split("\n")[1:]).strip() or first_line(e)  # the lines naming the weights
        raise CheckpointError(f"{source}: does not fit the GAVE encoder: {detail[:500]}") from None
    if missing or unexpected:
        raise CheckpointError(f"{source}: does not fit the GAVE encoder: missing {missing}, unexpected {unexpected}")
    return encoder


def load_model(path, backend="auto"):
    """A Registration model from a gave.train checkpoint or a released GAVE .pkl, read
    without running code from the file either way."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint file {path}")
    try:
        return model_from_checkpoint(path, backend or None)[0]
    except NotTrainFormat as ours:
        try:
            released = read_released(path)
        except CheckpointError as theirs:
            raise CheckpointError(f"{path} is neither a gave.train checkpoint ({ours}) nor a released GAVE "
                                  f"checkpoint ({theirs})") from None
    return Registration(load_released_encoder(released, backend=backend, source=path))
