"""Loading the authors' released GAVE checkpoints (GAVE_3dmatch.pkl, GAVE_scannet.pkl).

They are torch.save'd dicts: "model" holds a DataParallel state dict of the whole
registration model ("module.encode.*" is the GAVE encoder), "cfg" a pickled yacs CfgNode.
yacs need not be installed: classes that cannot be imported unpickle as plain stand-ins.
"""

import pickle

import torch

from .encoder import GAVEEncoder

PREFIX = "module.encode."
# Modules the released code builds but never uses in its forward pass.
UNUSED = ("layer3.", "layer4.", "dlayer3.", "dlayer4.", "se1.", "se2.", "se3.", "se4.",
          "outconv2.", "doutconv.", "dencoder.", "depthencoder.")


class _StandIn(dict):
    """Whatever a missing class (yacs' CfgNode) held, as a dict."""

    def __setstate__(self, state):
        if isinstance(state, dict):
            self.update(state)

    def __reduce__(self):
        return (dict, (dict(self),))


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        try:
            return super().find_class(module, name)
        except (ImportError, AttributeError):
            return _StandIn


class _PickleModule:
    """What torch.load(pickle_module=...) needs: Unpickler and load."""

    Unpickler = _Unpickler

    @staticmethod
    def load(f, **kwargs):
        return _Unpickler(f, **kwargs).load()


def read_checkpoint(path):
    """The checkpoint's dict, without importing yacs."""
    return torch.load(path, map_location="cpu", pickle_module=_PickleModule, weights_only=False)


def encoder_state_dict(state):
    """The encoder's entries of a released model state dict, prefix removed, unused
    modules dropped."""
    out = {}
    for key, value in state.items():
        if not key.startswith(PREFIX):
            continue
        name = key[len(PREFIX):]
        if not name.startswith(UNUSED):
            out[name] = value
    if not out:
        raise ValueError(f"no '{PREFIX}*' entries in the checkpoint: not a released GAVE model")
    return out


def load_released_encoder(path_or_checkpoint, backend="auto"):
    """A GAVEEncoder (released defaults) with the weights of a released checkpoint; a
    missing or misshapen weight is an error naming it."""
    ckpt = read_checkpoint(path_or_checkpoint) if isinstance(path_or_checkpoint, str) else path_or_checkpoint
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise ValueError("a released GAVE checkpoint is a dict with a 'model' state dict")
    encoder = GAVEEncoder(backend=backend)
    state = encoder_state_dict(ckpt["model"])
    missing, unexpected = encoder.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"checkpoint does not fit the GAVE encoder: missing {missing}, "
                         f"unexpected {unexpected}")
    return encoder
